"""What the synth commands read and write: shape specs, cases files and rendered images as PNG.

    shape = shape_from_spec("PLA@3")            # the PLA impact 3 ms after contact
    cases = load_cases(Path("cases.yaml"))      # checked sequence list for DatasetConfig.cases
    write_png(render(shape, optics), optics, Path("pla.png"))
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ..errors import LabkitError

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off", ".glb")


def shape_from_spec(spec: str):
    """sphere[:R] | spheroid[:a,b] | cap[:theta] | CASE@T_MS (flat|PLA|PDMS) | a mesh file. Lengths in mm."""
    from . import impact, shapes

    name, _, arg = spec.partition(":")
    if name == "sphere":
        r = float(arg or 1.05)
        return shapes.Sphere(r, (0.0, 0.0, r + 0.4))
    if name == "spheroid":
        a, b = (float(v) for v in (arg or "1.1,0.95").split(","))
        return shapes.Spheroid(a, b, (0.0, 0.0, b + 0.4))
    if name == "cap":
        return shapes.truncated_sphere(4.85, float(arg or 60.0))
    if "@" in spec:
        case, _, t = spec.partition("@")
        return impact.sequence_for(case).shape_at(float(t) * 1e-3)
    if Path(spec).suffix.lower() in MESH_SUFFIXES:
        return shapes.load_mesh(spec)
    raise LabkitError(f"shape {spec!r}: expected sphere[:R], spheroid[:a,b], cap[:theta_deg], "
                      "CASE@T_MS (flat|PLA|PDMS, time in ms after contact) or a mesh file")


def counts_to_uint8(counts: np.ndarray, bits: int) -> np.ndarray:
    """Camera counts (any shape) of a `bits`-bit sensor scaled to 0..255 uint8 (full scale -> 255)."""
    return (counts.astype(np.float32) / (2 ** bits - 1) * 255).clip(0, 255).astype(np.uint8)


def write_png(counts: np.ndarray, bits: int, path: Path) -> Path:
    """Write RGB camera counts (H, W, 3) of a `bits`-bit sensor as an 8-bit image file (PNG by its suffix)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(counts_to_uint8(counts, bits), cv2.COLOR_RGB2BGR)):
        raise LabkitError(f"{path}: cannot write the image (extension?)")
    return path


def load_cases(path: Path) -> list[dict]:
    """The checked list of sequences of a cases YAML file (a list, or a mapping with `cases:`)."""
    from .dataset import check_cases

    try:
        listed = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise LabkitError(f"{path}: not valid YAML: {e}") from None
    if isinstance(listed, dict) and "cases" in listed:
        listed = listed["cases"]
    if not isinstance(listed, list):
        raise LabkitError(f"{path}: expected a list of cases (or a mapping with 'cases:')")
    try:
        return check_cases(listed)
    except LabkitError as e:
        raise LabkitError(f"{path}: {e}") from None
