"""Gating a frame: whether the network can be trusted on it, and if not, why (named thresholds).

    mask, reason = gate_frame(blue, sat, prepared)     # reason '' when the frame may be reconstructed

A frame is not reconstructed when there is no drop in the view, when the drop touches the view's
border or leaves the camera frame (the network would see a cut silhouette and invent the rest),
or when too much of it is saturated (clipped glare points carry no shape).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .preprocess import shadow_mask

#: the view's background level is this percentile of its backlight signal: the background fills
#: most of a view (the drop at most about half of it), so the 95th percentile is background
#: even with bright glare points in the drop
BACKGROUND_PERCENTILE = 95.0
#: a channel counts as clipped at this fraction of its full scale (interpolation in the crop can
#: lower a clipped pixel by a fraction of a count)
SATURATION_MARGIN = 0.999
#: most of the drop that may be clipped: above this the glare points that give depth are lost
MAX_SATURATED_FRACTION = 0.05


def background_of(blue: np.ndarray) -> float:
    """Backlight level (counts) of a view's backlight signal (S, S)."""
    return float(np.percentile(blue, BACKGROUND_PERCENTILE))


def gate_frame(blue: np.ndarray, saturated: np.ndarray, inside_frame: np.ndarray,
               substrate_row: float | None) -> tuple[np.ndarray, float, str]:
    """(drop mask (S, S) bool, background counts, reason) for one cropped frame.

    `blue`: (S, S) backlight signal of the view, dark subtracted; `saturated`: (S, S) bool, a
    clipped channel; `inside_frame`: (S, S) bool, view pixels inside the camera frame;
    `substrate_row`: the view's row of z = 0. `reason` is '' when the frame may be reconstructed.
    """
    bg = background_of(blue)
    mask = shadow_mask(blue, bg, substrate_row=substrate_row)
    if not mask.any():
        return mask, bg, "no drop in the view"
    if mask[0].any() or mask[:, 0].any() or mask[:, -1].any():
        return mask, bg, "drop touches the border of the view"
    if (mask & ~ndimage.binary_erosion(inside_frame, iterations=1)).any():
        return mask, bg, "drop leaves the camera frame"
    clipped = (saturated & mask).sum()
    if clipped > MAX_SATURATED_FRACTION * mask.sum():
        return mask, bg, f"{100 * clipped / mask.sum():.0f} % of the drop is saturated"
    return mask, bg, ""
