"""`labkit synth render|dataset`: synthetic images with the rig's optics, training datasets."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ._common import console, plain, progress_bar
from .params import PART


@click.group()
def synth():
    """Synthetic droplets: render images with the rig's optics, build training datasets."""


@synth.command("render")
@click.argument("shape")
@click.option("--size", default=512, show_default=True, help="Image size in pixels (square).")
@click.option("--fov", default=4.8, show_default=True, help="Field of view in mm.")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Output PNG.")
@click.option("--no-lateral", is_flag=True, help="Shadowgraph only (no red/green glare-point LEDs).")
@click.option("--spp", type=click.Choice(["1", "4"]), default="4", show_default=True, help="Samples per pixel.")
@click.option("--scattering", default=95.6, show_default=True, help="Scattering angle of the LEDs, deg.")
@click.option("--elevation", default=45.0, show_default=True, help="Elevation of the LEDs, deg.")
@click.option("--json", "as_json", is_flag=True, help="Write a sidecar OUT.json with the camera and lights.")
def synth_render(shape, size, fov, out, no_lateral, spp, scattering, elevation, as_json):
    """Render one image of SHAPE (sphere, spheroid, cap, CASE@T_MS or a mesh file)."""
    from ..synth.files import shape_from_spec, write_png
    from ..synth.optics import Camera, RigOptics
    from ..synth.render import render

    sh = shape_from_spec(shape)
    optics = RigOptics.paper(camera=Camera.square(size, fov), lateral=not no_lateral,
                             scattering_deg=scattering, elevation_deg=elevation)
    r = render(sh, optics, spp=int(spp))
    write_png(r.counts, optics.sensor.bits, out)
    if as_json:
        side = out.with_suffix(".json")
        side.write_text(json.dumps({"shape": shape, "volume_mm3": sh.volume_mm3, **optics.describe()}, indent=1))
    console.print(f"wrote {plain(out)} ({size}x{size}, volume {sh.volume_mm3:.4f} uL)")


@synth.command("dataset")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--size", default=128, show_default=True, help="Image size (px).")
@click.option("--time-steps", default=40, show_default=True, help="Time steps per sequence.")
@click.option("--rotations", default=36, show_default=True, help="Views per time step on grooved substrates.")
@click.option("--points", default=4096, show_default=True, help="Occupancy samples per image.")
@click.option("--seed", default=0, show_default=True)
@click.option("--workers", type=int, help="Processes (default: all cores).")
@click.option("--quick", is_flag=True, help="A tiny dataset for trying things out (2 cases, 10 steps, 64 px).")
@click.option("--part", type=PART, help="Build only shards K, K+N, K+2N, ... (machine K of N sharing OUT).")
@click.option("--cases", "cases_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML list of sequences: case (flat|PLA|PDMS), U0_m_s, alpha_deg, and for grooved substrates "
                   "optionally aspect_eq / aspect_spread (footprint length along/across the grooves).")
def synth_dataset(out, size, time_steps, rotations, points, seed, workers, quick, part, cases_file):
    """Render a labelled training dataset into folder OUT (resumable: run again to continue)."""
    from ..synth.dataset import DatasetConfig, build_dataset
    from ..synth.files import load_cases

    cfg = DatasetConfig(size_px=size, time_steps=time_steps, rotations=rotations, points=points, seed=seed)
    if cases_file is not None:
        cfg.cases = load_cases(cases_file)
    if quick:
        cfg = DatasetConfig(cases=cfg.cases[:2], time_steps=10, rotations=4, size_px=64, points=1024, grid=32,
                            seed=seed)
    with progress_bar() as bar:
        task = bar.add_task("render", total=None)
        build_dataset(out, cfg, workers, progress=lambda d, n: bar.update(task, completed=d, total=n), part=part)
    console.print(f"dataset ready in {plain(out)}")
