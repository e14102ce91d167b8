"""Pixel scale from a reference in the frame: the cannula's outer diameter.

The cannula hangs into the top of the frame as a dark vertical bar. In each of the rows given,
its width is the integrated darkness across the bar, sum((bg - I) / bg) over the bar and two
pixels either side: exact for a pixel-integrated (and for a blurred) edge, where the 50 %
crossing between pixel centres is biased by up to a few tenths of a pixel. The median width in
pixels and the known outer diameter give mm/px.
"""

from __future__ import annotations

import numpy as np

from ..errors import CalibrationError


def cannula_width_px(gray: np.ndarray, rows: slice | None = None, background: float | None = None) -> tuple[float, float]:
    """Median width (px) of the dark bar in `rows`, and its spread (std, px)."""
    g = np.asarray(gray, np.float64)
    rows = rows or slice(0, max(3, g.shape[0] // 10))
    bg = float(np.percentile(g, 90)) if background is None else background
    thr = 0.5 * bg
    widths = []
    for r in range(*rows.indices(g.shape[0])):
        line = g[r]
        dark = np.flatnonzero(line < thr)
        if len(dark) < 2 or dark[0] == 0 or dark[-1] == len(line) - 1:
            continue
        if np.any(np.diff(dark) > 1):
            continue  # more than one dark run: not a clean cannula row
        a, b = max(0, dark[0] - 2), min(len(line), dark[-1] + 3)
        widths.append(float(np.clip((bg - line[a:b]) / bg, 0.0, 1.0).sum()))
    if len(widths) < 3:
        raise CalibrationError(f"no cannula found in rows {rows.start}..{rows.stop}: need a single dark bar "
                               "that does not touch the frame's sides")
    w = np.asarray(widths)
    return float(np.median(w)), float(w.std())


def scale_from_cannula(gray: np.ndarray, outer_diameter_mm: float, rows: slice | None = None) -> dict:
    """mm per pixel from the cannula; refuses a measurement whose rows disagree by more than 2 %."""
    if outer_diameter_mm <= 0:
        raise CalibrationError(f"cannula outer diameter must be positive, got {outer_diameter_mm} mm")
    width, spread = cannula_width_px(gray, rows)
    if spread > 0.02 * width:
        raise CalibrationError(f"cannula width varies by {spread:.2f} px over the rows ({width:.2f} px): "
                               "out of focus or tilted; choose rows where its edges are sharp")
    return {"mm_per_px": outer_diameter_mm / width, "width_px": width, "spread_px": spread,
            "source": f"cannula outer diameter {outer_diameter_mm} mm"}
