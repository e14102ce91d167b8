"""`labkit demo`: the main job on the embedded default (simulated rig, bundled model).

`labkit demo --quick` runs the same steps on fewer frames and a coarser grid (QUICK), into its
own folder so that it never continues a full demo's recording.
"""

from __future__ import annotations

import time
from pathlib import Path

import click

from ._common import console, plain, progress_bar
from .measure import measure_table
from .params import RESOLUTION, ModelFamily
from .reconstruct import recon_table

# the full demo: 50 frames in flight, 60 of the impact (8 ms at 7500 fps), a 128^3 grid
FULL = {"frames": 110, "pre_trigger_frames": 50, "resolution": 128}
# --quick: the same steps in under a minute on 2 cores: 12 frames in flight (the measurement
# averages the last 11 complete ones), 18 of the impact (2.4 ms: most of the spreading), a 64^3
# grid (about a third of the network queries of 128^3)
QUICK = {"frames": 30, "pre_trigger_frames": 12, "resolution": 64}
# measuring the impact needs some frames after contact
MIN_AFTER_CONTACT = 10
MIN_FRAMES = FULL["pre_trigger_frames"] + MIN_AFTER_CONTACT


@click.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output folder  [default: labkit_demo, labkit_demo_quick with --quick]")
@click.option("--quick", is_flag=True, help=f"A first run in under a minute: {QUICK['frames']} frames "
              f"({QUICK['pre_trigger_frames']} before contact) on a {QUICK['resolution']}^3 grid, the same steps; "
              "--frames/--resolution still override.")
@click.option("--case", type=click.Choice(["flat", "PLA", "PDMS"]), default="flat", show_default=True,
              help="Substrate: flat SiOx, grooved PLA or grooved PDMS.")
@click.option("--alpha", default=0.0, show_default=True, help="Orientation angle alpha of the grooves, deg.")
@click.option("--frames", type=int, default=None,
              help=f"Frames to record: {FULL['pre_trigger_frames']} before contact and the rest after (at least "
              f"{MIN_FRAMES}; with --quick {QUICK['pre_trigger_frames']} before, at least "
              f"{QUICK['pre_trigger_frames'] + MIN_AFTER_CONTACT})  [default: {FULL['frames']}, {QUICK['frames']} with "
              "--quick]")
@click.option("--resolution", type=RESOLUTION, default=None,
              help="Reconstruction grid: 32 x a power of two (32 ... 1024)  "
              f"[default: {FULL['resolution']}, {QUICK['resolution']} with --quick]")
@click.option("--variant", type=ModelFamily(), default="C", show_default=True)
@click.option("--model", help="Model file instead of the bundled one.")
def demo_cmd(out, quick, case, alpha, frames, resolution, variant, model):
    """The main job on the embedded default: simulated rig, bundled model, no hardware."""
    from ..demo import run_demo
    from ..recon.device import roomy_malloc

    roomy_malloc()  # this process reconstructs: keep freed memory for the next frame

    t0 = time.perf_counter()
    settings = QUICK if quick else FULL
    pre = settings["pre_trigger_frames"]
    if frames is None:
        frames = settings["frames"]
    elif frames < pre + MIN_AFTER_CONTACT:
        raise click.BadParameter(f"{frames} is not in the range x>={pre + MIN_AFTER_CONTACT}: {pre} frames come before "
                                 f"contact and measuring the impact needs {MIN_AFTER_CONTACT} after it",
                                 param_hint="'--frames'")
    resolution = resolution or settings["resolution"]
    out = out or Path("labkit_demo_quick" if quick else "labkit_demo")
    with progress_bar() as bar:
        tasks = {}

        def progress(name, k, n):
            if name not in tasks:
                tasks[name] = bar.add_task(name, total=n)
            bar.update(tasks[name], completed=k, total=n)

        summ = run_demo(out, case, alpha, frames, resolution, variant, model,
                        log=lambda m: bar.console.print(plain(m), highlight=False), progress=progress,
                        pre_trigger_frames=pre)
    console.print(measure_table("measurement", summ["measurement"]))
    console.print(recon_table(summ["recording"], summ))
    console.print(f"session: {summ['session']}\nplot:    {summ['plot']}\n"
                  f"meshes:  {Path(summ['session']).parent / 'meshes'}", markup=False)
    took = time.perf_counter() - t0
    console.print(f"{'quick demo' if quick else 'demo'} done in {took:.0f} s ({frames} frames at {resolution}^3)",
                  markup=False, highlight=False)
    if quick:
        console.print(f"the full demo ({FULL['frames']} frames at {FULL['resolution']}^3, about a minute on 2 cores): "
                      "labkit demo", markup=False, highlight=False)
