"""Quantities of the reconstructed 3D drop surface: the wetted footprint, spreading, apex height,
contact angles around the whole contact line, rebound and break-up; per recording their series.

    s = frame_surface(mesh, D0_mm=2.1, voxel_mm=fov_mm / resolution, alpha_deg=45.0)
    s.row()                       # the per-frame columns of FRAME_QUANTITIES
    rec = recording_surface(t_ms, rows, sigma_r_mm=voxel_mm / 2)   # RECORDING_QUANTITIES

Frame and units: a frame's mesh is in world mm, the substrate is the plane z = 0, z up, x to the
right in the image, y along the camera axis (away from the camera); the mesh is closed with
outward normals (an inward-wound mesh is turned). Times are ms after contact (t = 0 at the
contact frame, labkit.plotting.time_after_contact_ms).

How the footprint is found. The lowest point of the mesh is its base z_b. A reconstruction is
carved to nothing at and below z = 0, so marching cubes puts a wetted drop's base between half a
grid cell and one cell h above the substrate (h = view side / grid resolution); a drop whose base
lies more than CONTACT_CELLS = 2 cells above z = 0 does not touch it (detached). The footprint
is the mesh's section at z_f = z_b + FOOTPRINT_CELLS * h (a quarter cell: above the flat base,
whose own plane gives no clean section, and low enough that the section's radius differs from the
base's by 0.25 h |cot theta|, under 0.45 h for theta >= 30 deg). Its area, centroid and extents
come from the oriented section segments (shoelace sums; holes subtract).

How the contact angles are found. Faces that cross the planes z_b + (0.5 ... 2.5) h near the
contact line are taken with their outward normals n: the local angle between the substrate and
the liquid surface, measured through the liquid, is arccos(n_z) (0 for a film, 90 deg for a
vertical wall, 180 for a sphere resting on its bottom). Per azimuth bin about the footprint's
centroid, the angles are fitted linearly in height and read at z_b: the contact line itself,
without the bias of reading them one or two cells up (d theta / dz = -1 / (R sin theta) on a
spherical cap). The lowest half cell is left out: there marching cubes rounds the corner
between the wall and the flat base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import LabkitError

#: a drop whose lowest point lies more than this many grid cells above z = 0 does not touch it
CONTACT_CELLS = 2.0
#: the footprint section's height above the mesh's base, in grid cells
FOOTPRINT_CELLS = 0.25
#: the band of heights above the base whose faces give the contact angles, in grid cells
ANGLE_BAND_CELLS = (0.5, 2.5)
#: azimuth bins around the contact line
ANGLE_BINS = 36
#: components holding less than this fraction of the mesh's volume are marching-cubes specks
MIN_COMPONENT_FRACTION = 1e-3

from ..quantities import FRAME_QUANTITIES, QUANTITIES, RECORDING_QUANTITIES  # noqa: F401 (re-exported)


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float vertices and (F, 3) int faces of a trimesh (or anything with those attributes)."""
    try:
        v = np.asarray(mesh.vertices, float).reshape(-1, 3)
        f = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    except (AttributeError, ValueError) as exc:
        raise LabkitError(f"surface: expected a triangle mesh with vertices (V, 3) and faces (F, 3): {exc}") from None
    return v, f


def _signed_volumes(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) signed volume of each face's tetrahedron with the origin, mm^3 (sums to a closed body's volume)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return (a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1]) + a[:, 1] * (b[:, 2] * c[:, 0] - b[:, 0] * c[:, 2])
            + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])) / 6.0


def voxel_size_mm(mesh) -> float:
    """A mesh's resolution when the grid's is not known: the median edge length, mm."""
    v, f = _mesh_arrays(mesh)
    if not len(f):
        return float("nan")
    e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2)
    return float(np.median(e))


def components(mesh, min_fraction: float = MIN_COMPONENT_FRACTION) -> list[np.ndarray]:
    """The mesh's connected bodies (faces sharing vertices) holding at least `min_fraction` of its
    volume, largest first, as arrays of face indices."""
    v, f = _mesh_arrays(mesh)
    return _components(v, f, _signed_volumes(v, f), min_fraction) if len(f) else []


def _components(v: np.ndarray, f: np.ndarray, vol: np.ndarray, min_fraction: float) -> list[np.ndarray]:
    """`components` of the mesh (v, f) with its faces' signed volumes `vol` (F,)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(v)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    face_label = label[f[:, 0]]
    total = abs(vol.sum())
    order = np.argsort(face_label, kind="stable")
    labels, start = np.unique(face_label[order], return_index=True)
    groups = np.split(order, start[1:])
    parts = sorted(((abs(vol[idx].sum()), idx) for idx in groups), key=lambda p: -p[0])
    return [idx for vk, idx in parts if total == 0 or vk >= min_fraction * total]


def section(v: np.ndarray, f: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The section of a closed, outward-wound mesh by the plane at height z (mm).

    Returns ((k, 2, 2) segments: start and end (x, y) mm, oriented counter-clockwise about the
    region inside the mesh seen from +z, so shoelace sums give its area), (k,) indices of the faces
    cut. A vertex exactly on the plane counts as below it, so every face is cut at most once.
    """
    if not len(f):
        return np.zeros((0, 2, 2)), np.zeros(0, np.int64)
    above = v[:, 2] > z
    fa = above[f]
    cut = np.flatnonzero(fa.any(axis=1) & ~fa.all(axis=1))
    if not len(cut):
        return np.zeros((0, 2, 2)), cut
    tri = v[f[cut]]                      # (k, 3, 3)
    ab = fa[cut]                         # (k, 3)
    pts = np.zeros((len(cut), 2, 3))
    count = np.zeros(len(cut), int)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        cross = ab[:, i] != ab[:, j]
        pa, pb = tri[cross, i], tri[cross, j]
        da, db = pa[:, 2] - z, pb[:, 2] - z
        p = pa + (pb - pa) * (da / (da - db))[:, None]
        rows = np.flatnonzero(cross)
        pts[rows, count[rows]] = p
        count[rows] += 1
    seg = pts[:, :, :2]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    d = seg[:, 1] - seg[:, 0]
    # counter-clockwise about the inside: the outward normal's horizontal part lies to the right
    flip = (-n[:, 1] * d[:, 0] + n[:, 0] * d[:, 1]) < 0
    seg[flip] = seg[flip][:, ::-1]
    return seg, cut


def _area_centroid(seg: np.ndarray) -> tuple[float, np.ndarray]:
    """Area (mm^2) and centroid ((2,) mm) of the region bounded by oriented segments (k, 2, 2)."""
    if not len(seg):
        return 0.0, np.full(2, np.nan)
    x1, y1, x2, y2 = seg[:, 0, 0], seg[:, 0, 1], seg[:, 1, 0], seg[:, 1, 1]
    cr = x1 * y2 - x2 * y1
    A = 0.5 * cr.sum()
    if A <= 0:
        return 0.0, np.full(2, np.nan)
    return float(A), np.array([((x1 + x2) * cr).sum(), ((y1 + y2) * cr).sum()]) / (6 * A)


def _extent(points: np.ndarray, direction: np.ndarray) -> float:
    s = points @ direction
    return float(s.max() - s.min()) if len(s) else 0.0


def groove_axes(alpha_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit (x, y) vectors along and across the grooves for a groove azimuth alpha (deg, the angle
    between the grooves and the camera axis y: 0 = grooves along y, 90 = along x)."""
    a = math.radians(alpha_deg)
    return np.array([math.sin(a), math.cos(a)]), np.array([math.cos(a), -math.sin(a)])


@dataclass
class FrameSurface:
    """One frame's surface quantities (FRAME_QUANTITIES) and the footprint's geometry.

    `footprint`: (k, 2, 2) oriented section segments (x, y) mm; `azimuth_deg`, `theta_deg`:
    (ANGLE_BINS,) bin centres (deg, from +x towards +y about the footprint's centroid) and the
    contact angle there (deg, NaN where a bin has no face).
    """

    values: dict
    footprint: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    centroid: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    azimuth_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    theta_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def row(self) -> dict:
        """The per-frame columns, in FRAME_QUANTITIES' order."""
        return {k: self.values[k] for k in FRAME_QUANTITIES}

    def tables(self) -> dict[str, np.ndarray]:
        """The footprint as (2k, 2) segment end points (x_mm, y_mm; rows 2i, 2i+1 form segment i) and
        the contact angle per azimuth bin (ANGLE_BINS, 2) (azimuth_deg, theta_deg)."""
        return {"footprint_xy": self.footprint.reshape(-1, 2).astype(np.float32),
                "contact_angle_azimuth": np.stack([self.azimuth_deg, self.theta_deg], 1).astype(np.float32)
                if len(self.azimuth_deg) else np.zeros((0, 2), np.float32)}


def empty_row() -> dict:
    """The per-frame columns of a frame without a surface (flagged frames): NaN, False, 0."""
    row = {k: float("nan") for k in FRAME_QUANTITIES}
    row.update(detached=False, components=0, airborne=0)
    return row


def contact_angles(v: np.ndarray, f: np.ndarray, z_base: float, centroid: np.ndarray, voxel_mm: float,
                   bins: int = ANGLE_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Contact angle (deg) per azimuth bin about `centroid` ((2,) mm), read at height z_base (mm)
    from the outward normals of the faces cut by planes in ANGLE_BAND_CELLS above it (see the
    module docstring). Returns ((bins,) bin centres deg, (bins,) angles deg, NaN where empty)."""
    lo, hi = ANGLE_BAND_CELLS
    planes = z_base + np.arange(lo, hi + 1e-9, 0.5) * voxel_mm
    # the faces `section` cuts at any of the planes: a vertex above a plane and one at or below it
    fz = v[:, 2][f]
    zmin, zmax = fz.min(axis=1), fz.max(axis=1)
    idx = np.flatnonzero(((zmin[:, None] <= planes) & (planes < zmax[:, None])).any(axis=1))
    centres = (np.arange(bins) + 0.5) * 360.0 / bins - 180.0
    out = np.full(bins, np.nan)
    if not len(idx) or not np.all(np.isfinite(centroid)):
        return centres, out
    tri = v[f[idx]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    w = np.linalg.norm(n, axis=1)
    good = w > 0
    tri, n, w = tri[good], n[good] / w[good, None], w[good]
    theta = np.degrees(np.arccos(np.clip(n[:, 2], -1.0, 1.0)))
    c = tri.mean(axis=1)
    dz = c[:, 2] - z_base
    phi = np.degrees(np.arctan2(c[:, 1] - centroid[1], c[:, 0] - centroid[0]))
    k = np.clip(((phi + 180.0) / (360.0 / bins)).astype(int), 0, bins - 1)
    # per bin, weighted by face area: mean height and angle, the heights' variance, their covariance
    W = np.bincount(k, w, bins)
    has = W > 0
    Wd = np.where(has, W, 1.0)
    zm = np.bincount(k, w * dz, bins) / Wd
    tm = np.bincount(k, w * theta, bins) / Wd
    ez, et = dz - zm[k], theta - tm[k]
    var = np.bincount(k, w * ez * ez, bins) / Wd
    cov = np.bincount(k, w * ez * et, bins) / Wd
    sloped = var > (0.05 * voxel_mm) ** 2  # heights spread enough for a slope: read the fit at z_base
    fit = tm - np.divide(cov, var, out=np.zeros(bins), where=sloped) * zm
    out[has] = np.where(sloped, fit, tm)[has]
    return centres, np.clip(out, 0.0, 180.0)


def frame_surface(mesh, D0_mm: float, voxel_mm: float | None = None, alpha_deg: float | None = None,
                  bins: int = ANGLE_BINS) -> FrameSurface:
    """The surface quantities of one frame's mesh (world mm, substrate z = 0; module docstring).

    `D0_mm`: the drop's diameter the spreading ratios are taken over; `voxel_mm`: the grid cell h
    of the reconstruction (view side / resolution, mm; None: the mesh's median edge length);
    `alpha_deg`: the grooves' azimuth (deg from the camera axis y), None on a flat substrate.
    """
    if not (D0_mm and math.isfinite(D0_mm) and D0_mm > 0):
        raise LabkitError(f"surface: D0 must be a positive length in mm, got {D0_mm!r}")
    v, f = _mesh_arrays(mesh)
    if not len(f):
        raise LabkitError("surface: the mesh has no faces")
    h = float(voxel_mm) if voxel_mm else voxel_size_mm(mesh)
    if not (math.isfinite(h) and h > 0):
        raise LabkitError(f"surface: the grid cell must be a positive length in mm, got {voxel_mm!r}")
    vol = _signed_volumes(v, f)
    if vol.sum() < 0:  # outward normals throughout
        f, vol = f[:, ::-1], -vol
    parts = _components(v, f, vol, MIN_COMPONENT_FRACTION)
    face_zmin = v[:, 2][f].min(axis=1)
    touching = [p for p in parts if face_zmin[p].min() <= CONTACT_CELLS * h]
    values = empty_row()
    values.update(apex_height_mm=float(v[:, 2].max()), components=len(parts),
                  airborne=len(parts) - len(touching), detached=not touching)
    zero = dict(footprint_area_mm2=0.0, footprint_radius_mm=0.0, footprint_x_mm=0.0, footprint_y_mm=0.0,
                beta_x=0.0, beta_y=0.0, beta_A=0.0)
    if not touching:
        values.update(zero)
        if alpha_deg is not None:
            values.update(footprint_along_mm=0.0, footprint_across_mm=0.0)
        return FrameSurface(values)
    fw = f[np.concatenate(touching)]
    z_base = float(face_zmin[np.concatenate(touching)].min())
    z_f = z_base + FOOTPRINT_CELLS * h
    seg, _ = section(v, fw, z_f)
    A, cen = _area_centroid(seg)
    pts = seg.reshape(-1, 2)
    ex, ey = _extent(pts, np.array([1.0, 0.0])), _extent(pts, np.array([0.0, 1.0]))
    r = math.sqrt(A / math.pi)
    values.update(footprint_area_mm2=A, footprint_radius_mm=r, footprint_x_mm=ex, footprint_y_mm=ey,
                  footprint_z_mm=z_f, beta_x=ex / D0_mm, beta_y=ey / D0_mm, beta_A=2 * r / D0_mm)
    if alpha_deg is not None and math.isfinite(alpha_deg):
        along, across = groove_axes(alpha_deg)
        values.update(footprint_along_mm=_extent(pts, along), footprint_across_mm=_extent(pts, across))
    az, th = contact_angles(v, fw, z_base, cen, h, bins)
    if np.isfinite(th).any():
        t = th[np.isfinite(th)]
        values.update(theta_mean_deg=float(t.mean()), theta_min_deg=float(t.min()), theta_max_deg=float(t.max()),
                      theta_std_deg=float(t.std()))
    return FrameSurface(values, seg, cen, az, th)


def contact_line_speed(t_ms, r_mm, sigma_r_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Contact-line speed dr/dt (mm/s) of the footprint radius r (mm) at times t (ms), and its
    uncertainty (mm/s).

    Central differences inside, one-sided at the ends (np.gradient on the uneven times). The
    uncertainty adds in quadrature the radius noise `sigma_r_mm` carried through the difference
    (sqrt(2) sigma_r over the span it is taken on) and the finite-difference error, bounded by half
    the disagreement of the forward and backward differences (about r'' dt, the curvature the
    central difference does not see).
    """
    t = np.asarray(t_ms, float) * 1e-3
    r = np.asarray(r_mm, float)
    n = len(t)
    if n < 2:
        return np.full(n, np.nan), np.full(n, np.nan)
    if np.any(np.diff(t) <= 0):
        raise LabkitError("surface: the frame times must increase strictly")
    u = np.gradient(r, t)
    dt = np.diff(t)
    d = np.diff(r) / dt
    span = np.empty(n)
    span[1:-1] = t[2:] - t[:-2]
    span[0], span[-1] = dt[0], dt[-1]
    trunc = np.zeros(n)
    trunc[1:-1] = 0.5 * np.abs(d[1:] - d[:-1])
    if n > 2:
        trunc[0], trunc[-1] = trunc[1], trunc[-2]
    sig = np.sqrt((math.sqrt(2) * sigma_r_mm / span) ** 2 + trunc ** 2)
    return u, sig


def _summary(x: np.ndarray) -> tuple[float | None, float | None, float | None]:
    x = x[np.isfinite(x)]
    return (float(x.mean()), float(x.min()), float(x.max())) if len(x) else (None, None, None)


def _runs_of(mask: np.ndarray, length: int) -> bool:
    """True when `mask` holds `length` consecutive True values."""
    k = 0
    for m in mask:
        k = k + 1 if m else 0
        if k >= length:
            return True
    return False


def recording_surface(t_ms, rows: dict, sigma_r_mm: float, rest_tol_mm: float | None = None,
                      min_frames: int = 2) -> dict:
    """The per-recording quantities (RECORDING_QUANTITIES) from a run's per-frame series.

    `t_ms`: (n,) frame times, ms after contact; `rows`: {column: (n,) array} with the
    FRAME_QUANTITIES columns and 'ok' (frames not ok are left out); `sigma_r_mm`: the footprint
    radius' uncertainty (half a grid cell); `rest_tol_mm`: how close to its final value the
    radius must stay to be at rest (None: 2 sigma_r); `min_frames`: consecutive frames needed to
    call a rebound or partial rebound (one stray frame is not one).
    Returns {name: value or None} and 'series' (t_ms, footprint_radius_mm, U_cl_mm_s,
    sigma_U_cl_mm_s of the frames in contact).
    """
    t = np.asarray(t_ms, float)
    n = len(t)
    ok = np.asarray(rows.get("ok", np.ones(n, bool)), bool)

    def col(name, fill=np.nan):
        return np.asarray(rows.get(name, np.full(n, fill)), float)

    detached = np.asarray(rows.get("detached", np.zeros(n, bool)), bool)
    airborne = col("airborne", 0.0)
    area = col("footprint_area_mm2")
    order = np.argsort(t, kind="stable")
    t, ok, detached, airborne, area = t[order], ok[order], detached[order], airborne[order], area[order]
    beta_A, beta_x, beta_y = col("beta_A")[order], col("beta_x")[order], col("beta_y")[order]
    theta, r = col("theta_mean_deg")[order], col("footprint_radius_mm")[order]
    out: dict = {k: None for k in RECORDING_QUANTITIES}
    out["series"] = {"t_ms": [], "footprint_radius_mm": [], "U_cl_mm_s": [], "sigma_U_cl_mm_s": []}
    contact = ok & ~detached & np.isfinite(area) & (area > 0)
    if not contact.any():
        out["outcome"] = "no_contact"
        return out
    first = int(np.flatnonzero(contact)[0])
    out["t_contact_ms"] = float(t[first])
    i = int(np.flatnonzero(contact)[np.nanargmax(beta_A[contact])])
    out["beta_max"], out["t_max_ms"] = float(beta_A[i]), float(t[i])
    out["beta_x_max"] = float(np.nanmax(beta_x[contact]))
    out["beta_y_max"] = float(np.nanmax(beta_y[contact]))
    after = ok & (np.arange(n) > first)
    if _runs_of(detached[after], min_frames):
        out["outcome"] = "rebound"
    elif _runs_of((airborne[after] > 0) & ~detached[after], min_frames):
        out["outcome"] = "partial_rebound"
    else:
        out["outcome"] = "deposition"
    tc, rc, thc = t[contact], r[contact], theta[contact]
    if len(tc) >= 2:
        u, su = contact_line_speed(tc, rc, sigma_r_mm)
        out["series"] = {"t_ms": tc.tolist(), "footprint_radius_mm": rc.tolist(), "U_cl_mm_s": u.tolist(),
                         "sigma_U_cl_mm_s": su.tolist()}
        j, k = int(np.argmax(u)), int(np.argmin(u))
        if u[j] > 0:
            out["U_cl_max_mm_s"], out["sigma_U_cl_max_mm_s"] = float(u[j]), float(su[j])
        if u[k] < 0:
            out["U_cl_min_mm_s"], out["sigma_U_cl_min_mm_s"] = float(u[k]), float(su[k])
        adv, rec = u > 2 * su, u < -2 * su
        out["theta_adv_deg"], out["theta_adv_min_deg"], out["theta_adv_max_deg"] = _summary(thc[adv])
        out["theta_rec_deg"], out["theta_rec_min_deg"], out["theta_rec_max_deg"] = _summary(thc[rec])
        tol = rest_tol_mm if rest_tol_mm is not None else 2 * sigma_r_mm
        if out["outcome"] == "deposition":
            still = np.abs(rc - rc[-1]) <= tol
            k0 = len(still)
            while k0 > 0 and still[k0 - 1]:
                k0 -= 1
            # at rest only when it stays so for min_frames + 1 frames after the peak
            if len(still) - k0 >= min_frames + 1 and tc[k0] >= out["t_max_ms"]:
                out["t_rest_ms"] = float(tc[k0])
    return out
