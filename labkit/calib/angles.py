"""Contact angles of sessile drops: tangent, circle, ellipse and Young-Laplace fits to the profile.

One frame goes through these steps (`measure_angles`):

1. the baseline: the substrate line (`labkit.calib.substrate`: dark band, grey edge or mirror),
   with its tilt; a drop standing on a mirror touches its reflection, so the mirror line of a
   single sessile image is the line the silhouette is symmetric about (`fit_sessile_mirror`);
2. the profile: the subpixel contour of the drop (marching squares at the level midway between
   the drop's dark level and the background, glare points filled), with everything on or below
   the baseline set to background; it is expressed in the baseline frame (u along the baseline
   to the right, h the height above it, both px) and the points lower than `exclude_px` above
   the baseline are left out: there the blurred substrate edge or reflection merges with the
   drop and the contour runs into the wedge between them. By default `exclude_px` is 2.5 times
   the edge blur measured on the drop's upper half (`edge_blur_px`), at least 1.5 px;
3. the angle of each method, left and right, in degrees measured inside the liquid from the
   baseline (0..180).

Methods and what they assume (`ASSUMPTIONS`):

- "tangent": a polynomial (degree 2) fitted to the profile points within a window of arc length
  from each contact point, in a frame aligned with the points' own direction, extrapolated to
  the baseline. Assumes a smooth profile, of nearly constant curvature near the contact line,
  and nothing about the rest of the drop; the window is stated in px
  and in drop radii (half the drop's widest extent); default 0.35 drop radii, shrunk to 0.35 of
  the local radius of curvature where the profile is curved more tightly. Left and right are
  measured separately (a tilted or pinned drop shows different ones). The polynomial bridges
  the left-out zone by extrapolation: above about 120 deg on drops flattened by gravity (Bond
  number 0.3 and more), where the profile turns sharply right at the contact line, it reads a
  few degrees low; use "young-laplace" there.
- "circle": a circle fitted (geometric least squares) to the whole profile: a spherical cap, i.e.
  gravity negligible (Bond number well below 1). One angle, left = right.
- "ellipse": an ellipse with its axes along and normal to the baseline, fitted to the whole
  profile: a symmetric drop flattened (or elongated) by gravity; an approximation, not a law of
  physics. One angle, left = right.
- "young-laplace": the axisymmetric sessile-drop profile (the Young-Laplace equation with
  hydrostatic pressure, integrated in arc length from the apex), fitted for apex position, apex
  radius b (px) and Bond number beta = rho g b^2 / sigma: any Bond number (0..10 accepted), but
  the drop must be axisymmetric and static. One angle, left = right.

A drop of 90 deg on a mirror and its reflection make a full circle, symmetric about any line
through its centre: there the mirror line's tilt is not determined by the image (the fits still
read 90 deg; the tangent takes the tilt found). Accuracy on drawn drops of known angle, per
method, angle, Bond number and condition: benchmarks/bench_angles.py.

Pixel coordinates are (col, row) with rows downwards and pixel centres at integer values (as
`skimage.measure.find_contours` gives them). Angles are degrees; lengths px.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage, optimize
from scipy.integrate import odeint
from scipy.spatial import cKDTree

from ..errors import CalibrationError
from .drop import fill_holes
from .substrate import GREY_EDGE_MAX, SubstrateLine, band_level, detect_substrate_line, robust_line_fit

METHODS = ("tangent", "circle", "ellipse", "young-laplace")
ASSUMPTIONS = {
    "tangent": "smooth profile of nearly constant curvature near each contact point; polynomial of degree 2 "
               "over the window, extrapolated over the left-out zone to the baseline; left and right measured "
               "separately; under-reads where gravity bends the profile sharply near the contact line "
               "(flattened drops above about 120 deg)",
    "circle": "spherical cap (gravity negligible, Bond number << 1); one circle for the whole profile",
    "ellipse": "symmetric drop, ellipse with axes along and normal to the baseline; approximation for "
               "moderately flattened drops",
    "young-laplace": "axisymmetric static sessile drop (Young-Laplace with hydrostatic pressure); fits apex, "
                     "apex radius and Bond number (0..10)",
}
#: default tangent window: arc length from each contact point, in drop radii
DEFAULT_WINDOW_RADII = 0.35
#: profile points lower than EXCLUDE_BLURS x the edge blur above the baseline are not used (at least MIN_EXCLUDE_PX)
EXCLUDE_BLURS = 2.5
MIN_EXCLUDE_PX = 1.5
#: a sessile drop's mirror line is looked for within this tilt of horizontal (deg)
MAX_MIRROR_TILT_DEG = 20.0


@dataclass
class Profile:
    """A drop's profile in the baseline frame.

    Attributes
    ----------
    points : (k, 2) float
        (u, h) px of the contour above `exclude_px`, ordered along the contour from the left
        contact point over the apex to the right one; u along the baseline (to the right), h the
        height above it.
    origin : (2,) float
        (col, row) of u = h = 0 in the image (on the baseline, below the drop's middle).
    tilt_deg : float
        The baseline's tilt (positive: the line's row grows to the right).
    radius_px : float
        Drop radius: half the largest extent of the profile along u.
    height_px : float
        Largest h of the profile.
    exclude_px : float
        Points lower than this above the baseline were left out.
    blur_px : float
        Edge blur measured on the drop's upper half (the sigma of a Gaussian edge, px).
    """

    points: np.ndarray
    origin: np.ndarray
    tilt_deg: float
    radius_px: float
    height_px: float
    exclude_px: float
    blur_px: float = float("nan")

    def to_image(self, uh) -> np.ndarray:
        """(col, row) image coordinates of (..., 2) baseline-frame (u, h) points."""
        uh = np.asarray(uh, float)
        t = math.radians(self.tilt_deg)
        eu = np.array([math.cos(t), math.sin(t)])
        eh = np.array([math.sin(t), -math.cos(t)])
        return self.origin + uh[..., :1] * eu + uh[..., 1:2] * eh


@dataclass
class MethodResult:
    """One method's answer: angles (deg) and contact points (u px along the baseline) left and right."""

    left_deg: float
    right_deg: float
    left_u_px: float = float("nan")
    right_u_px: float = float("nan")
    rms_px: float = float("nan")  # RMS distance of the fitted profile points from the model
    extra: dict = field(default_factory=dict)  # method's own parameters (window, radius, Bond number)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(d.pop("extra"))
        return d


def _nan_result(why: str) -> MethodResult:
    return MethodResult(float("nan"), float("nan"), extra={"error": why})


# ---------------------------------------------------------------------------- the profile

def _gray(frame) -> np.ndarray:
    g = np.asarray(frame, np.float64)
    if g.ndim == 3:
        g = g.mean(axis=2)
    if g.ndim != 2:
        raise CalibrationError(f"a frame must be (H, W) or (H, W, 3), got shape {np.shape(frame)}")
    return g


def _below(line: SubstrateLine, shape) -> np.ndarray:
    """(H, W) bool: pixel centres on or below the line."""
    H, W = shape
    rows = np.arange(H)[:, None]
    return rows >= line.row_at(np.arange(W))[None, :]


def _levels(g: np.ndarray, above: np.ndarray | None = None) -> tuple[float, float]:
    """(background, dark level) of the pixels `above` (all if None): the 90th percentile, and the
    darkest 3 x 3 mean (a drop of any size; single noisy pixels do not count)."""
    if above is not None and not above.any():
        raise CalibrationError("the baseline leaves no pixels above it")
    sm = ndimage.uniform_filter(g, 3, mode="nearest")
    if above is None:
        return float(np.percentile(g, 90)), float(sm.min())
    return float(np.percentile(g[above], 90)), float(sm[above].min())


def edge_blur_px(gray: np.ndarray, contour: np.ndarray, dark: float, bg: float) -> float:
    """Blur (px, the sigma of a Gaussian edge, pixel size included) of the edge along `contour`.

    `contour` (k, 2) (col, row) points on the edge at the midway level; the image is sampled
    along each point's normal (+-5 px), the profiles averaged, and sigma taken from the distance
    between the 25 % and 75 % crossings (1.349 sigma for a Gaussian edge). NaN when too few
    points.
    """
    c = np.asarray(contour, float)
    if len(c) < 8:
        return float("nan")
    tang = np.gradient(c, axis=0)
    tang /= np.maximum(np.hypot(tang[:, 0], tang[:, 1]), 1e-9)[:, None]
    nrm = np.stack([-tang[:, 1], tang[:, 0]], 1)
    off = np.arange(-5.0, 5.01, 0.25)
    pts = c[:, None, :] + off[None, :, None] * nrm[:, None, :]
    vals = ndimage.map_coordinates(gray, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest")
    prof = (vals.reshape(len(c), len(off)) - dark) / max(bg - dark, 1e-9)
    # orient every profile dark -> bright
    flip = prof[:, -1] < prof[:, 0]
    prof[flip] = prof[flip, ::-1]
    m = np.median(prof, axis=0)
    m = np.maximum.accumulate(m)
    if not (m[0] < 0.25 and m[-1] > 0.75):
        return float("nan")
    x25, x75 = np.interp(0.25, m, off), np.interp(0.75, m, off)
    return float((x75 - x25) / 1.349)


def drop_profile(frame, line: SubstrateLine, exclude_px: float | None = None) -> Profile:
    """The profile of the sessile drop standing on `line` in `frame` ((H, W) or (H, W, 3)).

    The drop is the largest dark body above the line that reaches the line; raises
    CalibrationError when there is none, when it touches the frame's top or sides, or when too
    little of its profile lies above `exclude_px` (px; None: EXCLUDE_BLURS x the edge blur, at
    least MIN_EXCLUDE_PX).
    """
    from skimage import measure

    g = _gray(frame)
    H, W = g.shape
    below = _below(line, g.shape)
    bg, dark = _levels(g, ~below)
    if bg - dark < 0.1 * max(bg, 1e-9):
        raise CalibrationError(f"no drop: the frame above the baseline has no contrast (levels {dark:.0f}..{bg:.0f})")
    thr = 0.5 * (bg + dark)
    work = g.copy()
    work[below] = bg
    sil = fill_holes(work < thr)
    lab, n = ndimage.label(sil)
    if n == 0:
        raise CalibrationError("no drop above the baseline (nothing darker than midway to the background)")
    # bodies that reach the baseline: dark pixels within 2 rows above the line
    near = (~below) & np.roll(below, -2, axis=0)
    near[-2:] = False
    touching = np.unique(lab[near & sil])
    touching = touching[touching > 0]
    if not len(touching):
        raise CalibrationError("no drop stands on the baseline (no dark body reaches it)")
    sizes = ndimage.sum(sil, lab, touching)
    body = lab == int(touching[int(np.argmax(sizes))])
    if body[0].any() or body[:, 0].any() or body[:, -1].any():
        raise CalibrationError("the drop touches the frame's border; its profile is incomplete")
    filled = work.copy()
    filled[ndimage.binary_erosion(body, iterations=2)] = dark
    # other dark bodies are not the drop
    filled[sil & ~ndimage.binary_dilation(body, iterations=2)] = bg
    cs = measure.find_contours(filled, thr)
    if not cs:
        raise CalibrationError("no drop contour at the midway level")
    c = max(cs, key=len)
    col, row = c[:, 1], c[:, 0]
    t = math.atan(line.slope)
    c0 = 0.5 * (col.min() + col.max())
    origin = np.array([c0, float(line.row_at(c0))])
    d = np.stack([col - origin[0], row - origin[1]], 1)
    u = d[:, 0] * math.cos(t) + d[:, 1] * math.sin(t)
    h = d[:, 0] * math.sin(t) - d[:, 1] * math.cos(t)
    upper = h > 0.5 * h.max()
    blur = edge_blur_px(filled, c[upper][:, ::-1], dark, bg)
    if exclude_px is None:
        exclude_px = max(MIN_EXCLUDE_PX, EXCLUDE_BLURS * blur) if np.isfinite(blur) else 3.0
    keep = h > exclude_px
    if keep.sum() < 12:
        raise CalibrationError(f"the drop's profile has only {int(keep.sum())} points more than {exclude_px:g} px "
                               "above the baseline")
    # the closed contour: roll it so that the left-out part along the baseline is at the ends
    if not keep.all():
        first_out = int(np.flatnonzero(~keep)[0])
        order = np.roll(np.arange(len(u)), -first_out)
        u, h, keep = u[order], h[order], keep[order]
    runs = np.flatnonzero(np.diff(np.r_[0, keep.astype(int), 0]))
    starts, ends = runs[::2], runs[1::2]
    longest = int(np.argmax(ends - starts))
    sl = slice(starts[longest], ends[longest])
    pts = np.stack([u[sl], h[sl]], 1)
    if pts[0, 0] > pts[-1, 0]:
        pts = pts[::-1]
    return Profile(pts, origin, float(math.degrees(t)), float(0.5 * np.ptp(u)), float(h.max()), float(exclude_px),
                   blur)


# ---------------------------------------------------------------------------- tangent

def _angle(du: float, dh: float, side: int) -> float:
    """Angle (deg) inside the liquid between the baseline and a tangent (du, dh) pointing up the profile."""
    if dh < 0:
        du, dh = -du, -dh
    return math.degrees(math.atan2(dh, du if side < 0 else -du))


def _tangent_side(pts: np.ndarray, arc: np.ndarray, win: float, side: int, degree: int):
    """(angle deg, contact u px, rms px, curvature 1/px at the contact, why not) of one side.

    Where the side cannot be measured the first four are NaN and the last says why ("" otherwise).
    """
    nan = (float("nan"),) * 4
    sel = pts[arc <= win]
    if len(sel) < degree + 3:
        return (*nan, f"{len(sel)} profile points in the {win:.1f} px window (need {degree + 3})")
    m = sel.mean(0)
    # principal direction of the window's points: the fit is w(t), t along it, w normal to it
    _, _, vt = np.linalg.svd(sel - m, full_matrices=False)
    d, nrm = vt[0], np.array([-vt[0][1], vt[0][0]])
    tt, ww = (sel - m) @ d, (sel - m) @ nrm
    scale = max(np.abs(tt).max(), 1e-9)
    p = np.polyfit(tt / scale, ww, degree)
    rms = float(np.sqrt(np.mean((np.polyval(p, tt / scale) - ww) ** 2)))
    # the baseline h = 0: m_h + t d_h + w(t) n_h = 0, a root of a polynomial in t
    hp = p * nrm[1]
    hp[-1] += m[1]
    hp[-2] += d[1] * scale
    roots = np.roots(hp)
    roots = roots[np.abs(roots.imag) < 1e-9].real
    if not len(roots):
        return (*nan, "the fitted curve does not reach the baseline")
    lowest = (sel[np.argmin(sel[:, 1])] - m) @ d / scale
    r = roots[np.argmin(np.abs(roots - lowest))]
    w1 = np.polyval(np.polyder(p), r) / scale  # dw/dt
    w2 = np.polyval(np.polyder(p, 2), r) / scale ** 2
    tang = d + w1 * nrm
    u = float(m[0] + r * scale * d[0] + np.polyval(p, r) * nrm[0])
    return _angle(float(tang[0]), float(tang[1]), side), u, rms, float(abs(w2) / (1 + w1 * w1) ** 1.5), ""


def tangent_angles(profile: Profile, window_radii: float | None = DEFAULT_WINDOW_RADII,
                   window_px: float | None = None, degree: int = 2) -> MethodResult:
    """Left and right angles (deg) from a polynomial fitted near each contact point.

    The window is the arc length (px) of profile from each end of the profile (the lowest
    points used): `window_px`, or `window_radii` x the drop radius (half its widest extent).
    Where the profile near the contact point is curved more tightly than the drop radius (a drop
    flattened by gravity into a puddle), the window shrinks to `window_radii` x that local radius
    of curvature (found by a first fit), so that it stays local. The points are fitted as w(t) (t
    along their principal direction, w normal to it) and the curve extrapolated to the baseline.
    """
    R = profile.radius_px
    pts = profile.points
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    out, wins = [], []
    for side, a in ((-1, arc), (1, arc[-1] - arc)):
        win = float(window_px) if window_px is not None else float(window_radii) * R
        if not win > 0:
            raise CalibrationError(f"tangent window must be positive, got {win} px")
        got = _tangent_side(pts, a, win, side, degree)
        if window_px is None and np.isfinite(got[3]) and got[3] * R > 1.0:
            win = float(window_radii) / got[3]
            got = _tangent_side(pts, a, win, side, degree)
        out.append(got)
        wins.append(win)
    rms = [g[2] for g in out if np.isfinite(g[2])]
    extra = {"window_px": wins, "window_radii": [w / R for w in wins], "degree": degree}
    why = "; ".join(f"{side}: {g[4]}" for side, g in zip(("left", "right"), out) if g[4])
    if why:
        extra["error"] = why
    return MethodResult(out[0][0], out[1][0], out[0][1], out[1][1],
                        float(np.sqrt(np.mean(np.square(rms)))) if rms else float("nan"), extra)


# ---------------------------------------------------------------------------- circle, ellipse

def fit_circle(points: np.ndarray) -> tuple[float, float, float, float]:
    """(uc, hc, R, rms) px: geometric least-squares circle through (k, 2) points (Kasa fit to start)."""
    x, y = points[:, 0], points[:, 1]
    A = np.stack([x, y, np.ones_like(x)], 1)
    sol, *_ = np.linalg.lstsq(A, x ** 2 + y ** 2, rcond=None)
    xc, yc = sol[0] / 2, sol[1] / 2
    r0 = math.sqrt(max(sol[2] + xc ** 2 + yc ** 2, 1e-9))

    def res(q):
        return np.hypot(x - q[0], y - q[1]) - q[2]

    q = optimize.least_squares(res, [xc, yc, r0], method="lm").x
    return float(q[0]), float(q[1]), float(abs(q[2])), float(np.sqrt(np.mean(res(q) ** 2)))


def circle_angles(profile: Profile) -> MethodResult:
    """The angle (deg) of the circle fitted to the whole profile, where it crosses the baseline."""
    uc, hc, R, rms = fit_circle(profile.points)
    if abs(hc) >= R:
        return _nan_result("the fitted circle does not reach the baseline")
    th = math.degrees(math.acos(-hc / R))
    half = math.sqrt(R * R - hc * hc)
    return MethodResult(th, th, uc - half, uc + half, rms, {"radius_px": R, "centre_h_px": hc})


def ellipse_angles(profile: Profile) -> MethodResult:
    """The angle (deg) of an ellipse (axes along and normal to the baseline) fitted to the profile.

    (u - uc)^2 / a^2 + (h - hc)^2 / b^2 = 1, fitted by least squares on the approximate
    geometric distance (algebraic residual over its gradient), from the circle fit.
    """
    pts = profile.points
    x, y = pts[:, 0], pts[:, 1]
    uc, hc, R, _ = fit_circle(pts)

    def res(q):
        xc, yc, a, b = q
        dx, dy = (x - xc) / a, (y - yc) / b
        f = dx * dx + dy * dy - 1.0
        gx, gy = 2 * dx / a, 2 * dy / b
        return f / np.maximum(np.hypot(gx, gy), 1e-12)

    lo = [-np.inf, -np.inf, 1e-3 * R, 1e-3 * R]
    q = optimize.least_squares(res, [uc, hc, R, R], bounds=(lo, np.inf), method="trf", x_scale="jac").x
    xc, yc, a, b = (float(v) for v in q)
    rms = float(np.sqrt(np.mean(res(q) ** 2)))
    if abs(yc) >= b:
        return _nan_result("the fitted ellipse does not reach the baseline")
    # crossing h = 0 at u = xc +- a sqrt(1 - yc^2/b^2); tangent slope there
    k = math.sqrt(1 - yc * yc / (b * b))
    du_right = a * k
    # at the right crossing, the implicit gradient is (2 du/a^2, 2 (0 - yc)/b^2); the tangent is normal to it
    gx, gy = du_right / a ** 2, -yc / b ** 2
    th = _angle(-gy, gx, 1)
    return MethodResult(th, th, xc - du_right, xc + du_right, rms, {"a_px": a, "b_px": b, "centre_h_px": yc})


# ---------------------------------------------------------------------------- Young-Laplace

def young_laplace_profile(bond: float, n: int = 800) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, z, phi) of the axisymmetric sessile-drop profile, dimensionless by the apex radius b.

    x is the distance from the axis, z the depth below the apex, phi the angle of the tangent
    (rad); arc length s from the apex: dx/ds = cos phi, dz/ds = sin phi,
    dphi/ds = 2 + bond z - sin(phi) / x, with bond = rho g b^2 / sigma >= 0. Integrated (LSODA,
    scipy's odeint) on n points of s from the apex to s = 3.1 and cut where phi reaches pi (the
    profile turns back over itself; with bond >= 0 that happens before s = pi, where a sphere's
    does).
    """
    s0 = 1e-5  # start just off the apex on its series expansion (x = s, z = s^2 / 2, phi = s)
    s = np.linspace(s0, 3.1, n)

    def f(y, _s):
        x, z, phi = y
        return [math.cos(phi), math.sin(phi), 2.0 + bond * z - math.sin(phi) / x]

    y = odeint(f, [s0, 0.5 * s0 * s0, s0], s, rtol=1e-9, atol=1e-11)
    over = np.flatnonzero(y[:, 2] >= math.pi)
    if len(over):
        y = y[: max(over[0], 2)]
    x, z, phi = y[:, 0].copy(), y[:, 1].copy(), y[:, 2].copy()
    x[0], z[0], phi[0] = 0.0, 0.0, 0.0
    return x, z, phi


def _segment_distance(pts: np.ndarray, curve: np.ndarray, tree: cKDTree) -> np.ndarray:
    """Distance of each of (k, 2) points to the polyline (n, 2), via its nearest vertex's two segments."""
    _, i = tree.query(pts)
    best = np.full(len(pts), np.inf)
    for j0 in (i - 1, i):
        j0 = np.clip(j0, 0, len(curve) - 2)
        a, b = curve[j0], curve[j0 + 1]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", pts - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
        d = np.hypot(*(pts - (a + t[:, None] * ab)).T)
        best = np.minimum(best, d)
    return best


def young_laplace_angles(profile: Profile, max_bond: float = 10.0) -> MethodResult:
    """The angle (deg) of the axisymmetric Young-Laplace profile fitted to the drop's profile.

    Fitted: apex (u, h) px, apex radius b px, Bond number beta = rho g b^2 / sigma (0..max_bond);
    the residuals are the distances (px) of the profile points from the model curve. The angle
    is phi where the model profile reaches the baseline.
    """
    pts = profile.points
    uc, hc, R, _ = fit_circle(pts)
    apex_h = float(pts[:, 1].max())
    cache: dict[float, tuple] = {}

    def curve(beta):
        key = float(beta)
        if key not in cache:
            x, z, phi = young_laplace_profile(max(key, 0.0))
            c = np.concatenate([np.stack([-x[:0:-1], z[:0:-1]], 1), np.stack([x, z], 1)])
            cache[key] = (c, cKDTree(c), x, z, phi)
            if len(cache) > 64:
                cache.pop(next(iter(cache)))
        return cache[key]

    def res(q):
        u0, h0, b, beta = q
        c, tree, *_ = curve(beta)
        p = np.stack([(pts[:, 0] - u0) / b, (h0 - pts[:, 1]) / b], 1)
        return _segment_distance(p, c, tree) * b

    q0 = [uc, apex_h, R, 0.1]
    lo = [-np.inf, -np.inf, 0.05 * R, 0.0]
    hi = [np.inf, np.inf, 20 * R, max_bond]
    fit = optimize.least_squares(res, q0, bounds=(lo, hi), method="trf", x_scale=[1.0, 1.0, R * 0.1, 0.1],
                                 diff_step=1e-6)
    u0, h0, b, beta = (float(v) for v in fit.x)
    rms = float(np.sqrt(np.mean(res(fit.x) ** 2)))
    _, _, x, z, phi = curve(beta)
    zb = h0 / b  # the baseline's depth below the apex
    if not z[-1] >= zb:
        return MethodResult(float("nan"), float("nan"), rms_px=rms,
                            extra={"error": "the fitted profile turns over before reaching the baseline",
                                   "bond": beta, "apex_radius_px": b})
    th = math.degrees(float(np.interp(zb, z, phi)))
    xb = float(np.interp(zb, z, x)) * b
    return MethodResult(th, th, u0 - xb, u0 + xb, rms, {"bond": beta, "apex_radius_px": b, "apex_h_px": h0})


# ---------------------------------------------------------------------------- baseline

def fit_sessile_mirror(frame, rows: tuple[float, float] | None = None) -> SubstrateLine:
    """Mirror line of a frame showing a drop standing on a mirror (drop and reflection touching).

    The silhouette of drop and reflection is symmetric about the mirror line: the line (row =
    a + b col) is fitted so that the contour reflected about it lies on the contour (robust least
    squares on the distances, px), within MAX_MIRROR_TILT_DEG of horizontal (the silhouette is also
    symmetric about the drop's own axis). A hemisphere (90 deg) and its reflection make a full
    circle, symmetric about any line through its centre: there the tilt is not determined.
    `rows` (lo, hi) optionally limits where the line may lie.
    Raises CalibrationError when no such body shows or the symmetry is poor.
    """
    from skimage import measure

    g = _gray(frame)
    H, W = g.shape
    bg, dark = _levels(g)
    if bg - dark < 0.1 * max(bg, 1e-9):
        raise CalibrationError("no mirror line: the frame has no contrast")
    thr = 0.5 * (bg + dark)
    sil = fill_holes(g < thr)
    lab, n = ndimage.label(sil)
    best, size = None, 0
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        if sl[1].start == 0 or sl[1].stop >= W or sl[0].start == 0 or (sl[1].stop - sl[1].start) > 0.8 * W:
            continue
        m = int((lab[sl] == k).sum())
        if m > size:
            best, size = k, m
    if best is None or size < 40:
        raise CalibrationError("no mirror line: no dark body (drop and reflection) apart from the frame's edges")
    body = lab == best
    filled = g.copy()
    filled[ndimage.binary_erosion(body, iterations=2)] = dark
    filled[sil & ~ndimage.binary_dilation(body, iterations=2)] = bg
    cs = measure.find_contours(filled, thr)
    if not cs:
        raise CalibrationError("no mirror line: no contour of the drop and its reflection")
    c = max(cs, key=len)
    pts = np.stack([c[:, 1], c[:, 0]], 1)
    tree = cKDTree(pts)
    # where to start: the row of the widest part (a drop below 90 deg meets its reflection there),
    # the narrowest row between two wider ones (the neck of a drop above 90 deg) and the middle
    rr = np.flatnonzero(body.any(1))
    width = body.sum(1).astype(float)
    starts = {0.5 * (rr.min() + rr.max())}
    seg = width[rr.min():rr.max() + 1]
    starts.add(rr.min() + float(np.argmax(seg)))
    run_max = np.maximum.accumulate(seg)
    run_max_back = np.maximum.accumulate(seg[::-1])[::-1]
    neck = np.minimum(run_max, run_max_back) - seg
    if neck.max() > 2:
        starts.add(rr.min() + float(np.argmax(neck)))

    cm = float(pts[:, 0].mean())

    def reflect(q):
        a, b = q
        # reflection of (x, y) about the line y = a + b (x - cm)
        dd = (pts[:, 1] - a - b * (pts[:, 0] - cm)) / (1 + b * b)
        return np.stack([pts[:, 0] + 2 * b * dd, pts[:, 1] - 2 * dd], 1)

    def res(q):
        r = reflect(q)
        inside = (r[:, 1] >= 0) & (r[:, 1] <= H - 1)
        d = _segment_distance(r, pts, tree)
        return np.where(inside, d, 0.0), inside

    max_slope = math.tan(math.radians(MAX_MIRROR_TILT_DEG))
    best_q, best_n = None, -1
    for start in sorted(starts):
        if rows is not None and not rows[0] <= start <= rows[1]:
            continue
        # within MAX_MIRROR_TILT_DEG of horizontal: the silhouette is also symmetric about the drop's own axis
        f = optimize.least_squares(lambda q: res(q)[0], [start, 0.0], loss="soft_l1", f_scale=1.0,
                                   diff_step=1e-4, bounds=([-np.inf, -max_slope], [np.inf, max_slope]))
        d, inside = res(f.x)
        n_match = int((inside & (d < 1.0)).sum())  # the line the most contour points agree with
        if n_match > best_n:
            best_q, best_n = f.x, n_match
    if best_q is None:
        raise CalibrationError("no mirror line within the rows given")
    d, inside = res(best_q)
    b = float(best_q[1])
    a = float(best_q[0]) - b * cm
    inl = inside & (d < 1.0)
    resid = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    frac = float(inl.sum() / max(inside.sum(), 1))
    if frac < 0.6 or inside.sum() < 0.5 * len(pts):
        raise CalibrationError(f"no mirror line: the drop's silhouette is not mirror-symmetric "
                               f"({100 * frac:.0f} % of its contour matches its reflection)")
    return SubstrateLine(a, b, resid, frac, "mirror", None,
                         note="symmetry line of a sessile drop and its reflection")


def _band_drop_columns(g: np.ndarray) -> tuple[np.ndarray, float] | None:
    """((W,) bool, slope): the columns where a sessile drop stands on a dark band or grey edge, and
    the band's rough slope (rows per column), or None (no band).

    Per column, the top of the dark run that starts at the frame's bottom: on the band's own
    columns that is the band's edge, on the drop's columns the drop's top. The band's columns
    are those on the line most columns agree with (RANSAC, 1.5 px), the rest (widened by 3
    columns for the blur) are the drop's.
    """
    H, W = g.shape
    rel, bg = band_level(g)
    if rel >= GREY_EDGE_MAX:
        return None
    dark = g < bg * 0.5 * (1.0 + max(rel, 0.0))
    bright_up = ~dark[::-1]
    top = (H - np.argmax(bright_up, 0)).astype(float)
    top[~bright_up.any(0)] = np.nan
    cols = np.arange(W, dtype=float)
    ok = np.flatnonzero(np.isfinite(top))
    if len(ok) < 10:
        return None
    rng = np.random.default_rng(0)
    best = None
    for _ in range(300):
        i, j = rng.choice(ok, 2, replace=False)
        b = (top[j] - top[i]) / (j - i)
        res = top - (top[i] + b * (cols - i))
        inl = np.abs(res) < 1.5
        if np.count_nonzero(res > 3.0) > 0.05 * len(ok):
            continue  # the band lies below everything else: a line with columns below it is the drop's top
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < max(10, 0.1 * W):
        return None  # no straight band edge beside the drop: leave it to the detector to say so
    bb, _ = np.polyfit(cols[best], top[best], 1)
    return ndimage.binary_dilation(~best, iterations=3), float(bb)


def _patched(g: np.ndarray, bad: np.ndarray, slope: float) -> np.ndarray:
    """`g` with the columns `bad` replaced by the nearest good column, shifted along the band's slope."""
    good = np.flatnonzero(~bad)
    out = g.copy()
    if not len(good):
        return out
    rows = np.arange(g.shape[0], dtype=float)
    for c in np.flatnonzero(bad):
        src = good[np.argmin(np.abs(good - c))]
        out[:, c] = np.interp(rows - slope * (c - src), rows, g[:, src])
    return out


def _refit(line: SubstrateLine, bad: np.ndarray) -> SubstrateLine:
    """Refit a band line on its own columns only (the drop's `bad` columns left out)."""
    rows = line.profile
    cols = np.arange(len(rows), dtype=float)
    ok = np.isfinite(rows) & ~bad
    if ok.sum() < 10:
        raise CalibrationError(f"the substrate shows beside the drop in only {int(ok.sum())} columns; "
                               "give the line's row (--line-row)")
    a, b, res, inl = robust_line_fit(cols, rows, ok, rounds=5)
    line.intercept, line.slope = float(a), float(b)
    line.residual_px = float(np.sqrt(np.mean(res[inl] ** 2)))
    line.inlier_fraction = float(inl.sum() / max(ok.sum(), 1))
    line.note += f"; fitted beside the drop ({int(bad.sum())} columns under it left out)"
    if line.residual_px > 1.0 or line.inlier_fraction < 0.6:
        raise CalibrationError(f"substrate line beside the drop not trusted: {100 * line.inlier_fraction:.0f} % of "
                               f"its columns agree, residual {line.residual_px:.2f} px")
    return line


def find_baseline(frames, kind: str = "auto", line_row: float | None = None) -> SubstrateLine:
    """The baseline for sessile-drop frames, with its kind, tilt and confidence (`SubstrateLine`).

    `frames`: a sequence of (H, W) or (H, W, 3) frames (one is enough). `kind`: "auto", "dark",
    "grey" or "mirror" (see `labkit.calib.substrate.detect_substrate_line`); `line_row` (px)
    gives a horizontal line instead. A dark band or grey edge is found in the first frame by
    `detect_substrate_line` with the columns the drop stands on bridged, then refitted on the
    band's own columns; a mirror from frames where the drop and its reflection are apart, else
    from the first frame's symmetry (`fit_sessile_mirror`).
    """
    gs = [_gray(f) for f in frames]
    if not gs:
        raise CalibrationError("no frames to find the baseline in")
    found = None if (line_row is not None or kind == "mirror") else _band_drop_columns(gs[0])
    bad = found[0] if found is not None else None
    first = _patched(gs[0], *found) if found is not None else gs[0]
    try:
        line = detect_substrate_line([first] + gs[1:], kind=kind, line_row=line_row)
    except CalibrationError as exc:
        if kind not in ("auto", "mirror") or line_row is not None:
            raise
        fits, why = [], None
        for g in gs[:8]:
            try:
                fits.append(fit_sessile_mirror(g))
            except CalibrationError as exc2:
                why = why or exc2
        if not fits:
            raise CalibrationError(f"{exc}; {why}") from None
        return max(fits, key=lambda ln: ln.confidence)
    if bad is not None and line.kind != "mirror" and line.profile is not None and bad.any():
        line = _refit(line, bad)
    return line


# ---------------------------------------------------------------------------- all together

def method_names(methods) -> tuple[str, ...]:
    """The methods named by `methods` ("all", one name or a list of names), in METHODS order of asking."""
    if methods is None or methods == "all":
        return METHODS
    if isinstance(methods, str):
        methods = [methods]
    out = []
    for m in methods:
        if m == "all":
            return METHODS
        if m not in METHODS:
            raise CalibrationError(f"contact-angle method {m!r} is not one of {', '.join(METHODS)} or all")
        out.append(m)
    return tuple(dict.fromkeys(out))


def measure_angles(frame, line: SubstrateLine, methods="all", window_radii: float | None = DEFAULT_WINDOW_RADII,
                   window_px: float | None = None, exclude_px: float | None = None) -> dict:
    """Contact angles (deg) of the sessile drop in one frame on the baseline `line`.

    Parameters
    ----------
    frame : (H, W) or (H, W, 3) array
        A backlit frame: dark drop on a bright background.
    line : SubstrateLine
        The baseline (e.g. from `find_baseline`).
    methods : "all", a method name or a list of them (see METHODS).
    window_radii, window_px : float
        Tangent window: arc length from each contact point in drop radii, or in px (wins).
    exclude_px : float or None
        Profile points lower than this above the baseline are not used (px); None: from the
        measured edge blur (see `drop_profile`).

    Returns
    -------
    dict with "radius_px", "height_px", "tilt_deg", "exclude_px", "blur_px", "contact_px" (the image
    (col, row) of the left and right contact points of the first method that gave them) and
    "methods": {name: MethodResult.to_dict()} (left_deg, right_deg, left_u_px, right_u_px,
    rms_px and each method's parameters; a method that could not fit has NaN angles and "error").
    """
    names = method_names(methods)
    prof = drop_profile(frame, line, exclude_px=exclude_px)
    fns = {"tangent": lambda p: tangent_angles(p, window_radii, window_px),
           "circle": circle_angles, "ellipse": ellipse_angles, "young-laplace": young_laplace_angles}
    res, contact = {}, None
    for name in names:
        try:
            r = fns[name](prof)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            r = _nan_result(f"fit failed: {exc}")
        res[name] = r.to_dict()
        if contact is None and np.isfinite(r.left_u_px) and np.isfinite(r.right_u_px):
            contact = {"left": prof.to_image([r.left_u_px, 0.0]).tolist(),
                       "right": prof.to_image([r.right_u_px, 0.0]).tolist()}
    return {"radius_px": prof.radius_px, "height_px": prof.height_px, "tilt_deg": prof.tilt_deg,
            "exclude_px": prof.exclude_px, "blur_px": prof.blur_px, "contact_px": contact, "methods": res}
