"""`labkit demo`: the main job on the embedded default (simulated rig, bundled model)."""

from __future__ import annotations

from pathlib import Path

import click

from ._common import console, plain, progress_bar
from .measure import measure_table
from .params import RESOLUTION
from .reconstruct import recon_table

# the simulated camera records 50 frames before contact; measuring the impact needs some after it
MIN_FRAMES = 60


@click.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=Path("labkit_demo"), show_default=True)
@click.option("--case", type=click.Choice(["flat", "PLA", "PDMS"]), default="flat", show_default=True,
              help="Substrate: flat SiOx, grooved PLA or grooved PDMS.")
@click.option("--alpha", default=0.0, show_default=True, help="Orientation angle alpha of the grooves, deg.")
@click.option("--frames", type=click.IntRange(min=MIN_FRAMES), default=110, show_default=True,
              help=f"Frames to record: 50 before contact and the rest after (at least {MIN_FRAMES}).")
@click.option("--resolution", type=RESOLUTION, default=128, show_default=True,
              help="Reconstruction grid: 32 x a power of two (32 ... 1024).")
@click.option("--variant", type=click.Choice(["C", "E"]), default="C", show_default=True)
@click.option("--model", help="Model file instead of the bundled one.")
def demo_cmd(out, case, alpha, frames, resolution, variant, model):
    """The main job on the embedded default: simulated rig, bundled model, no hardware."""
    from ..demo import run_demo

    with progress_bar() as bar:
        tasks = {}

        def progress(name, k, n):
            if name not in tasks:
                tasks[name] = bar.add_task(name, total=n)
            bar.update(tasks[name], completed=k, total=n)

        summ = run_demo(out, case, alpha, frames, resolution, variant, model,
                        log=lambda m: bar.console.print(plain(m), highlight=False), progress=progress)
    console.print(measure_table("measurement", summ["measurement"]))
    console.print(recon_table(summ["recording"], summ))
    console.print(f"session: {summ['session']}\nplot:    {summ['plot']}\nmeshes:  {Path(out) / 'meshes'}", markup=False)
