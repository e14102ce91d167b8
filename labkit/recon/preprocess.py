"""Turn camera frames into network input: unmix, mask, crop, resize.

The same functions prepare synthetic training images and real frames, so the network sees the
same kind of input in training and in use.

Network input channels (float32, (C, S, S)), as the model's family builds them
(labkit.recon.families; the family is the model file's `variant`):
- "C" (glare-points): unmixed red, green, blue, each multiplied by the mask, then the mask;
- "E" (silhouette: shadowgraph only), as the model's `e_input` says:
  "silhouette" (the paper's DFS2023E, trained on images "only featuring the shadowgraph contour"):
  the mask alone, so no glare point of any kind, the backlight's p=1 point included, reaches it;
  "backlight" (older labkit E models, and files that do not say): masked blue, then the mask.
  The backlight seen through the drop is refracted by its far side, so a "backlight" E still reads
  depth from it (87 % turn accuracy on the test views); a "silhouette" E cannot.

A C model may ask for its glare channels (red, green) to be made salient: each glare point, about
a dozen pixels at a third of full scale in our 128 px views, is grown by a grey dilation of
`glare_dilate_px` and scaled by `glare_gain`. The options live in the model file's preprocessing
meta, so real frames are prepared exactly as the model's training images were.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..calib.drop import fill_holes
from ..errors import CalibrationError, ModelError
from . import families
from .families import E_INPUTS  # noqa: F401 (part of this module's API)


def channel_names(variant: str, e_input: str = "backlight") -> list[str]:
    """What each channel of `network_input`'s output holds (the family's channel names)."""
    return families.get(variant).channel_names({"e_input": e_input})


def unmix(image: np.ndarray, crosstalk: np.ndarray, dark: float | np.ndarray = 0.0,
          saturation: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Undo channel crosstalk with a fixed gain.

    Parameters
    ----------
    image : (H, W, 3) float or uint
        Camera RGB in counts.
    crosstalk : (3, 3)
        Column k = the camera's RGB response to light k (red LED, green LED, blue backlight).
    dark : float or (3,)
        Dark level in counts, subtracted first.
    saturation : float, optional
        Count at which a channel clips; pixels with any clipped channel are flagged.

    Returns
    -------
    lights : (H, W, 3) float32
        Per-light signal, in the units of T's columns (counts per unit light).
    saturated : (H, W) bool
        Pixels whose unmixed values are invalid because a channel clipped.
    """
    img = np.asarray(image, np.float64) - dark
    Tinv = np.linalg.inv(np.asarray(crosstalk, np.float64))
    lights = img @ Tinv.T
    sat = np.zeros(img.shape[:2], bool) if saturation is None else (np.asarray(image) >= saturation).any(-1)
    return lights.astype(np.float32), sat


def shadow_mask(blue: np.ndarray, background: float, substrate_row: float | None = None,
                level: float = 0.5, min_area_px: int = 20) -> np.ndarray:
    """Binary mask of the drop from the backlight channel.

    Pixels darker than `level` x `background` are liquid; glare points inside are filled (holes
    closed, also against the substrate); rows at and below `substrate_row` (image rows grow
    downwards) are removed; specks smaller than `min_area_px` are dropped; several bodies are kept.
    """
    dark = np.asarray(blue, np.float32) < level * background
    filled = fill_holes(dark)
    if substrate_row is not None:
        filled[int(np.ceil(substrate_row)):] = False
    lab, n = ndimage.label(filled)
    if n:
        sizes = ndimage.sum(filled, lab, index=np.arange(1, n + 1))
        keep = np.flatnonzero(sizes >= min_area_px) + 1
        filled = np.isin(lab, keep)
    return filled


INPUT_KEYS = ("glare_gain", "glare_dilate_px", "e_input")


def input_options(preprocess: dict | None) -> dict:
    """The input options stored in a model's preprocessing meta, as keywords of `network_input`
    (none: plain glare channels, and a "backlight" E for files that predate `e_input`)."""
    pre = preprocess or {}
    return {k: pre[k] for k in INPUT_KEYS if k in pre}


def network_input(lights: np.ndarray, mask: np.ndarray, variant: str, gain: float,
                  glare_gain: float = 1.0, glare_dilate_px: int = 0, e_input: str = "backlight") -> np.ndarray:
    """Stack the network input (C, H, W) float32 from unmixed light signals (H, W, 3) and the mask (H, W).

    `gain` scales light signals to about [0, 1] (fixed per rig, never per frame). For variant C,
    the red and green (glare) channels are then dilated by a disk of radius `glare_dilate_px`
    pixels, multiplied by `glare_gain`, clipped to 1.5 and masked again. For variant E, `e_input`
    picks the channels (module docstring): "silhouette" gives (1, H, W), "backlight" (2, H, W).
    """
    try:
        fam = families.get(variant)
    except ModelError as exc:
        raise CalibrationError(str(exc)) from None
    if e_input not in E_INPUTS:
        raise CalibrationError(f"e_input {e_input!r} is not one of {', '.join(E_INPUTS)}")
    if glare_gain <= 0 or int(glare_dilate_px) != glare_dilate_px or glare_dilate_px < 0:
        raise CalibrationError(f"glare_gain must be > 0 and glare_dilate_px a whole number >= 0, "
                               f"got {glare_gain} and {glare_dilate_px}")
    m = mask.astype(np.float32)
    norm = np.clip(lights / gain, 0.0, 1.5) * m[..., None]
    chans = fam.build_input(norm, m, {"glare_gain": glare_gain, "glare_dilate_px": int(glare_dilate_px),
                                      "e_input": e_input})
    return np.stack(chans, 0).astype(np.float32)


#: what `blank_glare_points` removes from a C input, by name
BLANKS = {"lateral": 2, "all": 3}


def blank_glare_points(x, which: str = "lateral"):
    """Remove glare points from C network inputs (..., 4, H, W), in place; returns `x`.

    "lateral": zero red and green, the two lateral LEDs' p=0 glare points (the backlight stays).
    "all": zero blue too, so the backlight's p=1 glare point and every refraction pattern behind
    the drop go; what is left is the silhouette, the paper's E input. Works on numpy and torch.
    """
    if which not in BLANKS:
        raise ValueError(f"blank {which!r} is not one of {', '.join(BLANKS)}")
    x[..., :BLANKS[which], :, :] = 0
    return x
