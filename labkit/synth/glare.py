"""Glare points in a rendered (or recorded) channel: detection and matching between two images.

Used to compare the renderer with a physically based one (benchmarks/bench_mitsuba.py) and by
the renderer's tests. A glare point is a connected region of a channel above a share of the
channel's peak (10 % by default); its position is the intensity-weighted centroid (col, row) in
pixels (pixel centres at integers), its energy the sum over the region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass
class GlarePoint:
    """One glare point: centroid (col, row) px, peak and energy (channel units), area px."""

    col: float
    row: float
    peak: float
    energy: float
    area: int


def glare_points(channel: np.ndarray, region: np.ndarray | None = None, rel: float = 0.1,
                 smooth_px: float = 0.0, min_area: int = 2, peak: float | None = None) -> list[GlarePoint]:
    """Glare points of one (H, W) channel, brightest first.

    region : (H, W) bool, optional
        Only pixels inside it count (e.g. the drop's silhouette for the backlight channel, whose
        background is bright).
    rel : float
        Threshold as a share of the peak (`peak`, or the channel's maximum inside `region`).
    smooth_px : float
        Gaussian smoothing (sigma, px) before thresholding, for noisy (Monte Carlo) images.
    """
    c = np.asarray(channel, np.float64)
    if smooth_px > 0:
        c = ndimage.gaussian_filter(c, smooth_px)
    if region is not None:
        c = np.where(region, c, 0.0)
    top = float(c.max()) if peak is None else float(peak)
    if top <= 0:
        return []
    lab, n = ndimage.label(c > rel * top)
    if n == 0:
        return []
    idx = np.arange(1, n + 1)
    energy = ndimage.sum(c, lab, idx)
    area = ndimage.sum(np.ones_like(c), lab, idx)
    peaks = ndimage.maximum(c, lab, idx)
    rows, cols = np.mgrid[0:c.shape[0], 0:c.shape[1]]
    cr = ndimage.sum(c * rows, lab, idx) / np.maximum(energy, 1e-30)
    cc = ndimage.sum(c * cols, lab, idx) / np.maximum(energy, 1e-30)
    pts = [GlarePoint(float(cc[i]), float(cr[i]), float(peaks[i]), float(energy[i]), int(area[i]))
           for i in range(n) if area[i] >= min_area]
    return sorted(pts, key=lambda p: -p.peak)


def match(ours: list[GlarePoint], theirs: list[GlarePoint], max_px: float = 8.0) -> list[dict]:
    """Pair each of `theirs` with the nearest of `ours` (within `max_px`), brightest first.

    Returns one dict per point of `theirs`: its position and peak, the partner's position and the
    distance in px (None where no point of `ours` lies within `max_px`).
    """
    out = []
    for p in theirs:
        best, dist = None, None
        for q in ours:
            d = float(np.hypot(p.col - q.col, p.row - q.row))
            if d <= max_px and (dist is None or d < dist):
                best, dist = q, d
        out.append({"ref_col": p.col, "ref_row": p.row, "ref_peak": p.peak, "ref_energy": p.energy,
                    "col": best.col if best else None, "row": best.row if best else None,
                    "energy": best.energy if best else None, "distance_px": dist})
    return out
