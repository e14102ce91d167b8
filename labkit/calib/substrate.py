"""Substrate line from a backlit sequence: subpixel position, tilt, the kind of substrate, a confidence.

Kinds of substrate (`SubstrateLine.kind`):
- "dark": an opaque substrate seen as a dark band at the bottom of a backlit frame; the line is
  the top edge of that band (per column: the crossing midway between background and band, found
  with linear interpolation), from a frame before the drop enters;
- "grooved": a dark band whose edge shows the groove profile (seen along the grooves); the line
  is the ridge tops, and the groove depth is reported;
- "grey": a plain grey substrate (its level between about 35 % and 85 % of the background): the
  line is the edge midway between the background and the substrate's own level;
- "mirror": a mirror-like substrate that shows the drop's reflection below the contact line and no
  band; the line lies midway between the drop's lower edge and its reflection's upper edge, column
  by column, in the frames where the falling drop and its reflection are both in view and apart.

`detect_substrate_line(frames)` tells these apart by itself and says which it found; a kind given
by the user that the frames contradict (a dark band asked for over a mirror, say) is fitted but
its confidence is capped (`CONTRADICTED_CONFIDENCE`) and the contradiction named in `note`.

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
    kind: str = "dark"  # dark | grooved | grey | mirror | manual
    profile: np.ndarray | None = None  # per-column edge rows (NaN where not found): grooves show here
    groove_depth_px: float = 0.0  # grooved: depth of the groove profile below the ridge line
    note: str = ""  # how the line was found (and any contradiction between the kind and the frames)
    confidence_cap: float = 1.0

    def row_at(self, col) -> np.ndarray:
        return self.intercept + self.slope * np.asarray(col, float)

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arctan(self.slope)))

    @property
    def confidence(self) -> float:
        """0..1: share of agreeing columns, lowered by residuals beyond 0.5 px."""
        return float(min(self.confidence_cap, self.inlier_fraction * np.exp(-max(self.residual_px - 0.5, 0.0))))

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("profile")
        d.pop("confidence_cap")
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



def robust_line_fit(cols: np.ndarray, rows: np.ndarray, ok: np.ndarray, rounds: int = 4):
    """Fit row = a + b col to the columns `ok`, dropping outliers (beyond 3 robust sigmas, at least
    0.3 px) for up to `rounds` refits. Returns (a, b, residuals (all columns, px), inliers)."""
    inl = ok.copy()
    for _ in range(rounds):
        b, a = np.polyfit(cols[inl], rows[inl], 1)
        res = rows - (a + b * cols)
        mad = np.nanmedian(np.abs(res[inl])) + 1e-6
        new = ok & (np.abs(res) < max(3 * 1.4826 * mad, 0.3))
        if new.sum() < 10 or np.array_equal(new, inl):
            break
        inl = new
    return float(a), float(b), res, inl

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
    a, b, res, inl = robust_line_fit(cols, rows, ok, rounds=4)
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


KINDS = ("auto", "dark", "grey", "mirror")
#: the highest confidence a line may claim when the frames contradict the kind it was fitted as
CONTRADICTED_CONFIDENCE = 0.3
DARK_BAND_MAX = 0.35  # band level / background below which a band is "dark"
GREY_EDGE_MAX = 0.85  # ... and below which (above DARK_BAND_MAX) it is a grey edge; above: no band


def _background(g: np.ndarray) -> float:
    return float(np.percentile(g, 90))


def band_level(gray: np.ndarray, background: float | None = None) -> tuple[float, float]:
    """(level of the bottom rows / background, background): how dark the bottom of a frame is.

    The bottom 4 % of the rows (at least 2) stand for the substrate; their median is compared with
    the background (90th percentile of the frame).
    """
    g = np.asarray(gray, np.float64)
    bg = _background(g) if background is None else float(background)
    n = max(2, int(round(0.04 * g.shape[0])))
    lvl = float(np.median(g[-n:]))
    return (lvl / bg if bg > 0 else 1.0), bg


def fit_band_or_edge(gray: np.ndarray, **kw) -> SubstrateLine | None:
    """The line of a dark band or grey edge at the bottom of a drop-free frame, or None if neither shows.

    The edge is taken midway between background and the band's own level, so a grey substrate's
    edge sits where a dark band's would. Raises CalibrationError when a band shows but its edge
    cannot be trusted (see `fit_substrate_line`).
    """
    g = np.asarray(gray, np.float64)
    rel, bg = band_level(g)
    if rel >= GREY_EDGE_MAX:
        return None
    level = 0.5 * (1.0 + max(rel, 0.0))
    line = fit_substrate_line(g, background=bg, level=level, **kw)
    if rel >= DARK_BAND_MAX and line.kind == "dark":
        line.kind = "grey"
    line.note = f"{line.kind} band/edge at {100 * rel:.0f} % of the background, edge at {100 * level:.0f} %"
    return line


def _column_edges(dark: np.ndarray, g: np.ndarray, thr: float, cols: np.ndarray, lower: bool) -> np.ndarray:
    """Per column of a body's mask: the subpixel row of its lower (or upper) edge at level thr."""
    H = g.shape[0]
    out = np.full(len(cols), np.nan)
    for k, c in enumerate(cols):
        rr = np.flatnonzero(dark[:, c])
        if not len(rr):
            continue
        if lower:
            r = rr.max()
            if r + 1 >= H:
                continue
            v0, v1 = g[r, c], g[r + 1, c]  # dark, then bright below
            out[k] = r + (thr - v0) / (v1 - v0) if v1 != v0 else r + 0.5
        else:
            r = rr.min()
            if r == 0:
                continue
            v0, v1 = g[r - 1, c], g[r, c]  # bright above, then dark
            out[k] = r - 1 + (v0 - thr) / (v0 - v1) if v1 != v0 else r - 0.5
    return out


def mirror_pairs(gray: np.ndarray, background: float | None = None, below_row: float | None = None,
                 min_area_px: int = 20) -> list[tuple[np.ndarray, np.ndarray]]:
    """(columns, midpoint rows) of every drop/reflection pair in one frame.

    A pair is a dark body and a second dark body straight below it, apart from it, of the same
    width within 15 % and overlapping it over at least 80 % of the narrower one's columns: what a
    mirror shows of a drop above it. Bodies touching the frame's bottom or sides, or spanning most
    of its width (a band), are not drops. `below_row`: the lower body must lie below this row.
    """
    from scipy import ndimage

    from .drop import fill_holes

    g = np.asarray(gray, np.float64)
    H, W = g.shape
    bg = _background(g) if background is None else float(background)
    thr = 0.5 * bg
    dark = fill_holes(g < thr)
    lab, n = ndimage.label(dark)
    bodies = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        m = lab[sl] == k
        if m.sum() < min_area_px:
            continue
        r0, r1, c0, c1 = sl[0].start, sl[0].stop, sl[1].start, sl[1].stop
        if c0 == 0 or c1 >= W or (c1 - c0) > 0.8 * W:
            continue
        bodies.append((k, r0, r1, c0, c1))
    out = []
    for ka, a0, a1, ac0, ac1 in bodies:
        if a1 >= H:
            continue  # the drop itself must be whole; its reflection may run out of the frame
        for kb, b0, b1, bc0, bc1 in bodies:
            if kb == ka or b0 <= a1 or (below_row is not None and b1 < below_row):
                continue
            wa, wb = ac1 - ac0, bc1 - bc0
            ov = min(ac1, bc1) - max(ac0, bc0)
            cut = b1 >= H  # a reflection cut by the frame's bottom may be narrower, never wider
            if (wb > 1.15 * wa or (not cut and wb < 0.85 * wa) or ov < 0.8 * min(wa, wb)
                    or (cut and ov < 0.3 * wa)):
                continue
            cols = np.arange(max(ac0, bc0), min(ac1, bc1))
            low = _column_edges(lab == ka, g, thr, cols, lower=True)
            up = _column_edges(lab == kb, g, thr, cols, lower=False)
            ok = np.isfinite(low) & np.isfinite(up)
            if ok.sum() >= 3:
                out.append((cols[ok].astype(float), 0.5 * (low[ok] + up[ok])))
    return out


def fit_mirror_sequence(frames, background: float | None = None, max_residual_px: float = 1.0
                        ) -> SubstrateLine:
    """The mirror line from every frame that shows a drop and its reflection apart (see module docstring).

    Raises CalibrationError when no frame shows such a pair (no drop, no reflection, or a dark band
    that hides the reflection) or when the pairs disagree.
    """
    cols, mids, used = [], [], 0
    for g in frames:
        pairs = mirror_pairs(g, background)
        if pairs:
            used += 1
            # several pairs (satellites): the drop over its own reflection gives the most uniform midpoints
            c, m = pairs[0] if len(pairs) == 1 else min(pairs, key=lambda p: float(np.ptp(p[1])))
            cols.append(c)
            mids.append(m)
    if not used:
        raise CalibrationError("no mirror line: no frame shows a drop above its own reflection "
                               "(a dark body mirrored, apart from it, straight below)")
    c, m = np.concatenate(cols), np.concatenate(mids)
    inl = np.ones(len(c), bool)
    b, a = 0.0, float(np.median(m))
    for _ in range(4):
        if np.ptp(c[inl]) > 10:
            b, a = np.polyfit(c[inl], m[inl], 1)
        else:
            b, a = 0.0, float(np.median(m[inl]))
        res = m - (a + b * c)
        mad = np.median(np.abs(res[inl])) + 1e-6
        new = np.abs(res) < max(3 * 1.4826 * mad, 0.3)
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    resid = float(np.sqrt(np.mean(res[inl] ** 2)))
    line = SubstrateLine(float(a), float(b), resid, float(inl.mean()), "mirror", None,
                         note=f"midway between drop and reflection, {int(inl.sum())} columns in {used} frame(s)")
    if resid > max_residual_px or inl.mean() < 0.6:
        raise CalibrationError(f"mirror line not trusted: {100 * inl.mean():.0f} % of the drop/reflection columns "
                               f"agree, residual {resid:.2f} px")
    return line


def fit_mirror_line(gray: np.ndarray, rows: tuple[int, int] | None = None) -> SubstrateLine:
    """Mirror line from one frame showing a drop above its reflection (see `fit_mirror_sequence`).

    `rows` (lo, hi) restricts the search to that band of rows. A frame without a drop and its
    mirror image raises CalibrationError (it used to return a row at high confidence).
    """
    g = np.asarray(gray, np.float64)
    if rows is not None:
        bg = _background(g)
        g = g.copy()
        g[: rows[0]] = bg
        g[rows[1]:] = bg
    return fit_mirror_sequence([g])


def _pick_frames(frames, k: int = 48) -> list:
    n = len(frames)
    idx = np.unique(np.linspace(0, n - 1, min(n, k)).astype(int))
    return [np.asarray(frames[i], np.float64) for i in idx]


def detect_substrate_line(frames, kind: str = "auto", line_row: float | None = None) -> SubstrateLine:
    """Find the substrate line of a backlit sequence and say what kind of substrate shows it.

    Parameters
    ----------
    frames : sequence of (H, W) float
        Backlight channel (dark level subtracted), in time order; frame 0 must not show the drop
        on the substrate (it normally shows no drop at all).
    kind : "auto", "dark", "grey" or "mirror"
        "auto" decides from the frames: a band at the bottom of frame 0 darker than 35 % of the
        background is "dark" (or "grooved"), one of 35-85 % "grey"; a drop mirrored below itself in
        later frames makes it "mirror" whatever the band. A kind given that the frames contradict is
        fitted as asked, its confidence capped at CONTRADICTED_CONFIDENCE and the reason in `note`.
    line_row : float, optional
        The line's row, given (horizontal): no fit; kind "manual" unless a kind is given.
    """
    if kind not in KINDS:
        raise CalibrationError(f"substrate kind {kind!r} is not one of {', '.join(KINDS)}")
    if line_row is not None:
        H = np.asarray(frames[0]).shape[0]
        if not 0 < float(line_row) < H:
            raise CalibrationError(f"line row {line_row} is outside the frame's {H} rows")
        return SubstrateLine(float(line_row), 0.0, 0.0, 1.0, "manual" if kind == "auto" else kind, None,
                             note="line row given by the user")
    g0 = np.asarray(frames[0], np.float64)
    rel, _ = band_level(g0)
    band_err = None
    try:
        band = fit_band_or_edge(g0)
    except CalibrationError as exc:
        band, band_err = None, exc
    try:
        mirror = fit_mirror_sequence(_pick_frames(frames))
    except CalibrationError:
        mirror = None
    found = "mirror" if mirror is not None else (band.kind if band is not None else None)
    if kind == "auto":
        if mirror is not None:
            if band is not None:
                mirror.note += (f"; a {band.kind} edge at row {band.row_at(g0.shape[1] / 2):.2f} "
                                "shows too (the mirror line is used)")
            return mirror
        if band is not None:
            return band
        if band_err is not None:
            raise band_err
        raise CalibrationError("no substrate line found: frame 0 shows no dark band or grey edge at the bottom "
                               f"(its bottom rows are at {100 * rel:.0f} % of the background) and no frame shows "
                               "the drop's reflection; give the line's row (--line-row)")
    if kind == "mirror":
        line = mirror
        if line is None:
            raise CalibrationError("substrate kind 'mirror': no frame shows the drop above its own reflection")
    else:
        line = band
        if line is None:
            if band_err is not None:
                raise band_err
            raise CalibrationError(f"substrate kind {kind!r}: frame 0 shows no band at its bottom "
                                   f"(bottom rows at {100 * rel:.0f} % of the background)")
        if kind != line.kind and not (kind == "dark" and line.kind == "grooved"):
            line.note += f"; asked for {kind!r}"
            line.kind = kind
    if found is not None and found != line.kind and not (line.kind == "dark" and found == "grooved"):
        line.confidence_cap = CONTRADICTED_CONFIDENCE
        line.note += f"; the frames look like a {found!r} substrate, not {line.kind!r}: confidence capped"
    return line
