"""Substrate line from a frame before the drop enters: subpixel position, tilt and a confidence.

Two kinds of substrate are handled:
- "dark": an opaque substrate seen as a dark band at the bottom of a backlit frame; the line is
  the top edge of that band (per column: the 50 % crossing between background and band, found
  with linear interpolation).
- "grooved": a dark band whose edge shows the groove profile (seen along the grooves); the line
  is the ridge tops, and the groove depth is reported;
- "reflective": a mirror-like substrate that shows the drop's mirror image below it; the line is
  the symmetry line between drop and mirror image (estimated from a frame with the drop near it,
  by maximising the correlation of the profile with its own reflection).

Image rows grow downwards; `row_at(col)` gives the continuous row of the line at a column. The
fit is robust (outlier columns rejected) and reports the RMS residual (px) and the share of
columns that agree; `fit_substrate_line` refuses (CalibrationError) rather than return a line it
cannot trust.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import CalibrationError


@dataclass
class SubstrateLine:
    """row = intercept + slope * col (continuous pixel coordinates, rows downwards)."""

    intercept: float
    slope: float
    residual_px: float
    inlier_fraction: float
    kind: str = "dark"  # dark | grooved | reflective
    profile: np.ndarray | None = None  # per-column edge rows (NaN where not found): grooves show here
    groove_depth_px: float = 0.0  # grooved: depth of the groove profile below the ridge line

    def row_at(self, col) -> np.ndarray:
        return self.intercept + self.slope * np.asarray(col, float)

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arctan(self.slope)))

    @property
    def confidence(self) -> float:
        """0..1: share of agreeing columns, lowered by residuals beyond 0.5 px."""
        return float(self.inlier_fraction * np.exp(-max(self.residual_px - 0.5, 0.0)))

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("profile")
        d.update(tilt_deg=self.tilt_deg, confidence=self.confidence)
        return d


def _edge_rows(gray: np.ndarray, background: float, level: float) -> np.ndarray:
    """Per column, the subpixel row where the bottom dark band begins (NaN if none)."""
    H, W = gray.shape
    thr = level * background
    dark = gray < thr
    # the band: rows from the last bright pixel (scanning up from the bottom) downwards
    rows = np.full(W, np.nan)
    bright_from_bottom = ~dark[::-1]
    has_bright = bright_from_bottom.any(0)
    first_bright = np.argmax(bright_from_bottom, 0)  # distance from bottom to the first bright pixel
    for c in np.flatnonzero(has_bright & (first_bright > 0)):
        r_dark = H - first_bright[c]  # first dark row of the band
        r_bright = r_dark - 1
        v0, v1 = gray[r_bright, c], gray[r_dark, c]
        if v0 == v1:
            continue
        # pixel centres at integer rows; the edge is where the profile crosses thr
        rows[c] = r_bright + (v0 - thr) / (v0 - v1)
    return rows


def fit_substrate_line(gray: np.ndarray, background: float | None = None, level: float = 0.5,
                       max_residual_px: float = 1.0, min_inliers: float = 0.6) -> SubstrateLine:
    """Fit the line of a dark substrate band in a drop-free frame `gray` (H, W) float.

    The returned rows mark the 50 % level between background and band, so rows >= `row_at(col)`
    are substrate. Raises CalibrationError when fewer than `min_inliers` of the columns agree or
    the residual exceeds `max_residual_px` (e.g. the drop is already in the frame, or there is no
    band).
    """
    g = np.asarray(gray, np.float64)
    if g.ndim != 2:
        raise CalibrationError(f"substrate line needs a 2-D frame, got shape {g.shape}")
    bg = float(np.percentile(g, 90)) if background is None else float(background)
    rows = _edge_rows(g, bg, level)
    cols = np.arange(g.shape[1], dtype=float)
    ok = np.isfinite(rows)
    if ok.sum() < max(10, 0.2 * len(cols)):
        raise CalibrationError(f"no substrate band found: only {int(ok.sum())} of {len(cols)} columns show a "
                               "dark band at the bottom of the frame")
    inl = ok.copy()
    for _ in range(4):
        b, a = np.polyfit(cols[inl], rows[inl], 1)
        res = rows - (a + b * cols)
        mad = np.nanmedian(np.abs(res[inl])) + 1e-6
        new = ok & (np.abs(res) < max(3 * 1.4826 * mad, 0.3))
        if new.sum() < 10 or np.array_equal(new, inl):
            break
        inl = new
    resid = float(np.sqrt(np.mean(res[inl] ** 2)))
    frac = float(inl.sum() / len(cols))
    line = SubstrateLine(float(a), float(b), resid, frac, "dark", rows)
    if resid > max_residual_px:
        grooved = _fit_ridges(cols, rows, ok, a, b, max_residual_px)
        if grooved is not None:
            return grooved
    if frac < min_inliers or resid > max_residual_px:
        raise CalibrationError(
            f"substrate line not trusted: {100 * frac:.0f} % of columns agree (need {100 * min_inliers:.0f} %), "
            f"residual {resid:.2f} px (limit {max_residual_px} px); use a frame before the drop enters")
    return line


def _fit_ridges(cols, rows, ok, a, b, max_residual_px):
    """A grooved substrate seen along its grooves shows a two-level edge (ridges and grooves).

    If the columns split into two levels that each fit a line, the line is the upper one (the
    ridge tops the drop stands on) and the groove depth is the distance between them.
    """
    res = rows - (a + b * cols)
    r = res[ok]
    lo, hi = np.percentile(r, [5, 95])
    if hi - lo < 2 * max_residual_px:
        return None
    thr = 0.5 * (lo + hi)
    for _ in range(5):  # two-level split (1-D k-means)
        thr = 0.5 * (r[r < thr].mean() + r[r >= thr].mean())
    is_upper = res < thr
    n = ok.sum()
    if (ok & is_upper).sum() < 0.15 * n or (ok & ~is_upper).sum() < 0.15 * n:
        return None
    # grooves are plateaus several columns wide; levels alternating column by column are noise
    seq = is_upper[ok]
    if len(seq) / (1 + np.count_nonzero(np.diff(seq.astype(int)))) < 2.0:
        return None
    # fit each level on its plateau columns (outer quartiles), leaving out those on the groove walls
    q1, q3 = np.percentile(r, [25, 75])
    upper, lower = ok & (res <= q1), ok & (res >= q3)
    fits = []
    for sel in (upper, lower):
        bb, aa = np.polyfit(cols[sel], rows[sel], 1)
        r = rows[sel] - (aa + bb * cols[sel])
        keep = np.abs(r) < 3 * max(np.median(np.abs(r)) * 1.4826, 0.1)
        bb, aa = np.polyfit(cols[sel][keep], rows[sel][keep], 1)
        r = rows[sel][keep] - (aa + bb * cols[sel][keep])
        fits.append((aa, bb, float(np.sqrt(np.mean(r ** 2))), keep.sum()))
    (au, bu, ru, nu), (al, bl, rl, nl) = fits
    if max(ru, rl) > max_residual_px or abs(bu - bl) > 0.01:
        return None
    line = SubstrateLine(float(au), float(bu), ru, float((nu + nl) / len(cols)), "grooved", rows)
    line.groove_depth_px = float(np.mean((al + bl * cols) - (au + bu * cols)))
    return line


def fit_mirror_line(gray: np.ndarray, rows: tuple[int, int] | None = None) -> SubstrateLine:
    """Symmetry line between a drop and its mirror image on a reflective substrate.

    Searches the row r (subpixel, parabolic peak) that best matches the dark-pixel row profile
    above r with its reflection below; the line is taken horizontal (tilt from a dark band fit
    is preferred where a band exists).
    """
    g = np.asarray(gray, np.float64)
    prof = (g < 0.5 * np.percentile(g, 90)).sum(1).astype(float)
    H = len(prof)
    lo, hi = rows or (H // 8, H - H // 8)
    # correlation of the profile above r with its reflection below r: largest at the mirror line
    # (a drop alone is also symmetric about its own centre, but correlates only with itself there)
    cand = np.arange(lo, hi)
    scores = np.array([float(np.dot(prof[max(0, 2 * r - H):r][::-1], prof[r:min(H, 2 * r)])) for r in cand])
    k = int(np.argmax(scores))
    if prof.max() == 0 or scores[k] <= 0:
        raise CalibrationError("no drop and mirror image found for a mirror-line fit")
    off = 0.0
    if 0 < k < len(scores) - 1:
        y0, y1, y2 = scores[k - 1:k + 2]
        den = y0 - 2 * y1 + y2
        off = 0.5 * (y0 - y2) / den if den else 0.0
    r = cand[k] + off
    n = min(int(r), H - int(r))
    up, down = prof[int(r) - n:int(r)][::-1], prof[int(r):int(r) + n]
    rel = float(np.sqrt(np.mean((up - down) ** 2)) / (prof.max() + 1e-9))
    return SubstrateLine(float(r) - 0.5, 0.0, rel * 10, float(max(0.0, 1 - rel)), "reflective")
