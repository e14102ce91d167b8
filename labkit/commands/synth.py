"""`labkit synth render|dataset`: synthetic images with the rig's optics, training datasets."""

from __future__ import annotations

from pathlib import Path

import click

from .. import jsonutil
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
@click.option("--spp", type=click.Choice(["1", "4", "16", "64"]), default="16", show_default=True,
              help="Samples per pixel (stratified; 16 is the training images' setting).")
@click.option("--aperture", type=click.Choice(["traced", "overlap"]), default="traced", show_default=True,
              help="Camera model: thin-lens rays through the lens's cone (traced, the training images'), or one "
                   "ray per sample with the cone's overlap of each source (overlap: faster, misplaces the glare "
                   "points of thin lamellae).")
@click.option("--scattering", default=95.6, show_default=True, help="Scattering angle of the LEDs, deg.")
@click.option("--elevation", default=45.0, show_default=True, help="Elevation of the LEDs, deg.")
@click.option("--substrate", "material", default=None,
              help="Substrate material (labkit.synth.substrates: SiOx, PLA, PDMS, glass, black) "
                   "[default: a CASE@T_MS shape's own, else black].")
@click.option("--json", "as_json", is_flag=True, help="Write a sidecar OUT.json with the camera and lights.")
def synth_render(shape, size, fov, out, no_lateral, spp, aperture, scattering, elevation, material, as_json):
    """Render one image of SHAPE (sphere, spheroid, cap, CASE@T_MS or a mesh file)."""
    from ..errors import LabkitError
    from ..synth.files import shape_from_spec, write_png
    from ..synth.optics import Camera, RigOptics
    from ..synth.render import render
    from ..synth.substrates import MATERIALS, material_name_for

    sh = shape_from_spec(shape)
    if material is None:
        material = material_name_for(shape.split("@", 1)[0]) if "@" in shape else "black"
    if material not in MATERIALS:
        raise LabkitError(f"--substrate {material!r}: unknown; known: {', '.join(sorted(MATERIALS))}")
    optics = RigOptics.paper(camera=Camera.square(size, fov), lateral=not no_lateral,
                             scattering_deg=scattering, elevation_deg=elevation, substrate_material=material)
    r = render(sh, optics, spp=int(spp), aperture=aperture)
    write_png(r.counts, optics.sensor.bits, out)
    if as_json:
        side = out.with_suffix(".json")
        side.write_text(jsonutil.dumps({"shape": shape, "volume_mm3": sh.volume_mm3, **optics.describe()}, indent=1))
    console.print(f"wrote {plain(out)} ({size}x{size}, volume {sh.volume_mm3:.4f} uL)")


class Range(click.ParamType):
    """LOW:HIGH (or one value for both), floats."""

    name = "LOW:HIGH"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            parts = [float(v) for v in str(value).split(":")]
        except ValueError:
            self.fail(f"{value!r}: expected LOW:HIGH (numbers), e.g. 0.5:2", param, ctx)
        if len(parts) == 1:
            parts *= 2
        if len(parts) != 2:
            self.fail(f"{value!r}: expected LOW:HIGH", param, ctx)
        return tuple(parts)


RANGE = Range()


def _augmentation(preset_or_file: str, overrides: dict) -> dict:
    """The dataset's augmentation: a preset name or a YAML file, then the command-line overrides."""
    from ..errors import LabkitError
    from ..synth.augment import PRESETS, Augment

    if preset_or_file in PRESETS:
        base = PRESETS[preset_or_file].to_dict()
        where = f"--augment {preset_or_file}"
    else:
        import yaml

        path = Path(preset_or_file)
        if not path.is_file():
            raise LabkitError(f"--augment {preset_or_file!r}: neither a preset ({', '.join(PRESETS)}) nor a file")
        try:
            base = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise LabkitError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
        if not isinstance(base, dict):
            raise LabkitError(f"{path}: expected a mapping of augmentation options, got {type(base).__name__}")
        where = str(path)
    base.update({k: v for k, v in overrides.items() if v is not None})
    return Augment.from_dict(base, where).to_dict()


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
                   "optionally aspect_eq / aspect_spread (footprint length along/across the grooves) and D0_mm.")
@click.option("--augment", "augment", default="none", show_default=True,
              help="Augmentation: a preset (none: plain renders; real: what real rigs vary) or a YAML file of "
                   "labkit.synth.augment.Augment options; the options below override it.")
@click.option("--backlight-level", type=RANGE, help="Factor on the backlight, LOW:HIGH.")
@click.option("--backlight-profile", type=float, help="Largest fall-off of the backlight across the view (0..0.9).")
@click.option("--blur-px", type=RANGE, help="Extra Gaussian blur sigma in px, LOW:HIGH.")
@click.option("--noise", type=RANGE, help="Factor on read and shot noise, LOW:HIGH.")
@click.option("--bits", help="Bit depths to draw from, e.g. 8,10,12,16 (each with its own dark level).")
@click.option("--diffuse-fraction", type=float, help="Share of images with a diffuse backlight (dark drop).")
@click.option("--substrate-index", type=RANGE,
              help="Refractive index of dielectric substrates, LOW:HIGH, in place of the material's "
                   "(labkit.synth.substrates; wafers keep theirs).")
@click.option("--substrate-reflectance", type=RANGE,
              help="A constant substrate reflectance, LOW:HIGH, in place of Fresnel's (0:0 Fresnel).")
@click.option("--spp", type=click.Choice(["1", "4", "16"]), default=None,
              help="Samples per pixel of the renders [default: labkit.synth.dataset.TRAIN_SPP, 16].")
@click.option("--aperture", type=click.Choice(["traced", "overlap"]), default=None,
              help="Camera model of the renders (see `labkit synth render --help`) "
                   "[default: labkit.synth.dataset.TRAIN_APERTURE, traced].")
@click.option("--D0-range", "d0_range", type=RANGE,
              help="Drop diameters in mm, LOW:HIGH (log-uniform); the view follows the drop.")
@click.option("--mono-fraction", type=float, help="Share of images from a mono camera.")
def synth_dataset(out, size, time_steps, rotations, points, seed, workers, quick, part, cases_file, augment,
                  backlight_level, backlight_profile, blur_px, noise, bits, diffuse_fraction, substrate_index,
                  substrate_reflectance, spp, aperture, d0_range, mono_fraction):
    """Render a labelled training dataset into folder OUT (resumable: run again to continue)."""
    from ..errors import LabkitError
    from ..synth.dataset import DatasetConfig, build_dataset
    from ..synth.files import load_cases

    if bits is not None:
        try:
            bits = tuple(int(b) for b in bits.split(","))
        except ValueError:
            raise LabkitError(f"--bits {bits!r}: expected comma-separated bit depths, e.g. 8,12") from None
    aug = _augmentation(augment, {
        "backlight_level": backlight_level, "backlight_profile": backlight_profile, "blur_px": blur_px,
        "noise": noise, "bits": bits, "diffuse_fraction": diffuse_fraction,
        "substrate_index": substrate_index, "substrate_reflectance": substrate_reflectance, "D0_mm": d0_range,
        "mono_fraction": mono_fraction})
    cfg = DatasetConfig(size_px=size, time_steps=time_steps, rotations=rotations, points=points, seed=seed,
                        augment=aug)
    if cases_file is not None:
        cfg.cases = load_cases(cases_file)
    if quick:
        cfg = DatasetConfig(cases=cfg.cases[:2], time_steps=10, rotations=4, size_px=64, points=1024, grid=32,
                            seed=seed, augment=aug)
    if spp is not None:
        cfg.spp = int(spp)
    if aperture is not None:
        cfg.aperture = aperture
    with progress_bar() as bar:
        task = bar.add_task("render", total=None)
        build_dataset(out, cfg, workers, progress=lambda d, n: bar.update(task, completed=d, total=n), part=part)
    console.print(f"dataset ready in {plain(out)}")
