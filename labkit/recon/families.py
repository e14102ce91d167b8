"""Model families: what a reconstruction model reads from a frame, registered by name.

A family is what the network input of its models is made of (the channels built from a
frame's unmixed light signals and its silhouette mask), whether it needs colour frames, and
how its channels behave when the view is mirrored. A model file names its family in `variant`
(the paper's codes, kept so that files stay readable); commands take the code or the name:

    glare-points  (C): colour frames; the red and green LED glare points and the backlight,
                       unmixed and masked, then the mask (DFS2023C).
    silhouette    (E): the shadowgraph alone: the mask, or the masked backlight and the mask
                       for files whose `e_input` is "backlight" (DFS2023E); mono frames do.

    fam = families.get("glare-points")       # or families.get("C")
    fam.channel_names({"e_input": ...})      # what each input channel holds
    fam.build_input(norm, mask, meta)        # (C, H, W) float32 from masked, scaled lights

A new family is one module that defines its `build_input` and calls `register(Family(...))`
(imported from `FAMILY_MODULES` or by the package that adds it), its test, and the model it
trains (`labkit train --variant CODE`): the pipeline, the model files' checks, the turn
classifier's channel sets and the CLI's choices all come from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import ModelError

#: how the "silhouette" family's older files feed the network (their preprocessing meta)
E_INPUTS = ("silhouette", "backlight")


@dataclass(frozen=True)
class Family:
    """One model family (see the module docstring).

    Attributes
    ----------
    code : str
        The name model files store in `variant` (the paper's letter: "C", "E").
    name : str
        What it reads, for the CLI and messages ("glare-points", "silhouette").
    reads : str
        One line on what it reads from a frame.
    needs_colour : bool
        True when mono (one-plane) recordings cannot feed it.
    channel_names : callable(meta) -> list of str
        The input channels, given the model file's preprocessing meta.
    build_input : callable(norm (H, W, 3), mask (H, W), meta) -> list of (H, W) arrays
        The channels from the masked light signals scaled to about [0, 1] and the mask.
    channel_sets : dict
        Named channel selections for the turn classifier (indices), besides "all".
    mirror_swap : dict
        Input channels that trade places when the view is mirrored left-right.
    """

    code: str
    name: str
    reads: str
    needs_colour: bool
    channel_names: Callable[[dict], list[str]]
    build_input: Callable[[np.ndarray, np.ndarray, dict], list[np.ndarray]]
    channel_sets: dict = field(default_factory=dict)
    mirror_swap: dict = field(default_factory=dict)


_FAMILIES: dict[str, Family] = {}


def register(family: Family) -> Family:
    """Add a family (by its code; one of the same code is replaced); returns it."""
    _FAMILIES[family.code] = family
    return family


def families() -> dict[str, Family]:
    """Every registered family by code, in registration order."""
    return dict(_FAMILIES)


def get(name: str) -> Family:
    """The family of a code or name (case-insensitive); ModelError naming the known ones."""
    key = str(name).strip()
    for f in _FAMILIES.values():
        if key.upper() == f.code.upper() or key.lower() == f.name.lower():
            return f
    known = ", ".join(f"{f.name} ({f.code})" for f in _FAMILIES.values())
    raise ModelError(f"model family {name!r} is not one labkit knows (known: {known})")


def codes() -> tuple[str, ...]:
    return tuple(_FAMILIES)


def choices() -> list[str]:
    """What the CLI's --variant takes: every code and every name."""
    return [c for f in _FAMILIES.values() for c in (f.code, f.name)]


def default_for(colour: bool) -> str:
    """The code of the family a recording is reconstructed with when none is named: the first
    registered family that needs colour for a colour recording, else the first that does not."""
    for f in _FAMILIES.values():
        if f.needs_colour == colour:
            return f.code
    return next(iter(_FAMILIES))


# ---------------------------------------------------------------- labkit's two families

def _disk(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius * radius


def _glare_input(norm: np.ndarray, m: np.ndarray, meta: dict) -> list[np.ndarray]:
    """Red and green glare points (optionally grown by a grey dilation of `glare_dilate_px` and
    scaled by `glare_gain`, clipped to 1.5 and masked again), the blue backlight, the mask."""
    from scipy import ndimage

    gain, dilate = float(meta.get("glare_gain", 1.0)), int(meta.get("glare_dilate_px", 0))
    glare = [norm[..., 0], norm[..., 1]]
    if dilate:
        glare = [ndimage.grey_dilation(g, footprint=_disk(dilate)) for g in glare]
    if dilate or gain != 1.0:
        glare = [np.clip(g * gain, 0.0, 1.5) * m for g in glare]
    return [glare[0], glare[1], norm[..., 2], m]


def _silhouette_names(meta: dict) -> list[str]:
    return ["mask"] if meta.get("e_input", "backlight") == "silhouette" else ["blue", "mask"]


def _silhouette_input(norm: np.ndarray, m: np.ndarray, meta: dict) -> list[np.ndarray]:
    return [m] if meta.get("e_input", "backlight") == "silhouette" else [norm[..., 2], m]


GLARE_POINTS = register(Family(
    code="C", name="glare-points",
    reads="colour frames: the red and green LED glare points and the backlight, unmixed and masked, and the mask",
    needs_colour=True, channel_names=lambda meta: ["red", "green", "blue", "mask"], build_input=_glare_input,
    channel_sets={"glare": [0, 1, 3]},
    # the red and green LEDs light the drop from mirror-image directions (RigOptics.paper: azimuth +-)
    mirror_swap={0: 1, 1: 0}))

SILHOUETTE = register(Family(
    code="E", name="silhouette",
    reads="the shadowgraph alone: the silhouette mask (older files: the masked backlight and the mask)",
    needs_colour=False, channel_names=_silhouette_names, build_input=_silhouette_input))
