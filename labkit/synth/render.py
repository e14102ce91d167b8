"""Deterministic geometric-optics renderer of the rig (trimesh + embreex ray casting).

For each camera ray (orthographic, along +y; light paths are traced backwards from the camera):
- blue backlight (p=1 and higher orders): the reflection at the first surface, and the refracted
  ray inside the drop, split by Fresnel at every further hit into a ray that leaves the drop and
  one reflected back in (total internal reflection keeps all of it), for a bounded number of
  internal hits. At the wetted base (the liquid-substrate interface) the ray is reflected by
  Fresnel's equations for the liquid over the substrate's complex index (labkit.synth.substrates)
  and the rest is absorbed; a ray leaving the drop downwards meets the dry substrate top, which
  reflects by Fresnel for air over the substrate. A leaving ray collects the light of every
  source it points at: the backlight is a disc about the camera axis, each LED a disc in its
  direction (`Light.angular_radius_deg`), and the lens accepts a cone (`Camera.acceptance_deg`),
  so a source is seen with the share of the lens's cone that overlaps its disc (`disc_overlap`).
  A ray that misses the drop sees the backlight, unless the substrate is in the way.
- lateral LEDs (p=0): the LED's light reflected at the first surface point (Fresnel reflectance),
  seen with the same overlap of the lens's cone and the LED's disc.
Then the camera: defocus by depth (pentagon aperture), crosstalk between channels, shot and read
noise, bit depth and saturation. Shading normals are interpolated from per-corner normals that are
smooth across the free surface (so glare points do not jump between facets) but creased at the
contact line: the wetted base keeps its exact normal -z (`crease_normals`).

Aperture models (`render(aperture=...)`): "overlap" (this function's default, above) traces one orthographic
ray per sample and weights each source by the overlap of the lens's cone with its disc, then blurs
the image by depth (the small-aperture limit: every ray of the cone is assumed to be bent like the
chief ray). "traced" makes each sample a thin-lens ray instead: through a point of the focal plane
y = `Camera.focus_y_mm` (the pixel's jittered sample) in a direction drawn uniformly over the disc
of half-angle `Camera.acceptance_deg` about +y (stratified with the pixel's samples), traced
backwards through the scene (`_trace`): the drop (Fresnel split at every hit, the wetted base), the
substrate's dry top (z = 0 for |y| <= substrate_half_length_mm, Fresnel of air over the material,
before or after the drop: the mirror images below z = 0), its front face (y = -half length, which
hides rays of the cone that come from below its top edge); a ray that leaves sees each source as a
plain disc (`_disc_sources`). Defocus, the glare points' shift by the rays of the cone that the drop
bends differently, and the substrate's mirror images come out of the tracing; no depth blur is
added on top.

Pixels are sampled on a jittered k x k grid (`render(spp=k*k)`); the training datasets use
labkit.synth.dataset.TRAIN_SPP samples through the traced aperture (TRAIN_APERTURE) so that glare
points thinner than a pixel (at the contact line) are counted by their area rather than as
single-pixel spikes, and thin lamellae's glare points sit where a path tracer puts them.

Measured cost: benchmarks/bench_synth.py, figures in BENCHMARKS.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from .optics import TO_CAMERA, RigOptics

try:  # embreex is the fast path; trimesh falls back to its pure-Python intersector without it
    from trimesh.ray.ray_pyembree import RayMeshIntersector
except ImportError:  # pragma: no cover
    from trimesh.ray.ray_triangle import RayMeshIntersector

#: Stratified sub-pixel cells: the centres of a k x k grid for spp = k^2 (1, 4, 16, 64, 256). For spp > 1
#: each pixel's sample is jittered within its cell (`render`), so that a feature thinner than a
#: cell is hit in proportion to its area instead of all or nothing.
_SPP = {k * k: [(((i + 0.5) / k - 0.5), ((j + 0.5) / k - 0.5)) for j in range(k) for i in range(k)]
        for k in (1, 2, 4, 8, 16)}


@dataclass
class Render:
    """What `render()` returns.

    radiance : (H, W, 3) float32
        Light per source before the sensor: [red LED, green LED, blue backlight], about [0, 1].
    counts : (H, W, 3) uint16
        Camera counts after crosstalk, noise, bit depth and saturation (RGB).
    image : (H, W, 3) float32
        counts / (2^bits - 1), the float image in [0, 1].
    mask : (H, W) bool
        Pixels whose centre ray hits the drop (the silhouette).
    depth_mm : (H, W) float32
        y of the first hit, NaN where the ray misses.
    """

    radiance: np.ndarray
    counts: np.ndarray
    image: np.ndarray
    mask: np.ndarray
    depth_mm: np.ndarray


def _fresnel_unpolarised(cos_i: np.ndarray, n1: float, n2: float) -> tuple[np.ndarray, np.ndarray]:
    """Reflectance R and the cosine of the refracted angle (NaN under total internal reflection)."""
    cos_i = np.clip(cos_i, 0.0, 1.0)
    sin_t2 = (n1 / n2) ** 2 * (1.0 - cos_i ** 2)
    tir = sin_t2 >= 1.0
    cos_t = np.sqrt(np.clip(1.0 - sin_t2, 0.0, 1.0))
    rs = ((n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t + 1e-12)) ** 2
    rp = ((n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i + 1e-12)) ** 2
    R = np.where(tir, 1.0, 0.5 * (rs + rp))
    return R, np.where(tir, np.nan, cos_t)


def fresnel_reflectance(cos_i: np.ndarray, n1: float, n2: complex) -> np.ndarray:
    """Unpolarised Fresnel reflectance of light in a medium of real index n1 meeting one of
    complex index n2 = n + ik (a dielectric, k = 0, or an absorbing solid) at incidence cosine
    `cos_i` (n,). Total internal reflection (real n2 < n1 beyond the critical angle) gives 1."""
    c = np.clip(np.asarray(cos_i, np.float64), 0.0, 1.0).astype(np.complex128)
    n2 = complex(n2)
    cos_t = np.sqrt(1.0 - (n1 / n2) ** 2 * (1.0 - c ** 2))
    rs = (n1 * c - n2 * cos_t) / (n1 * c + n2 * cos_t + 1e-300)
    rp = (n2 * c - n1 * cos_t) / (n2 * c + n1 * cos_t + 1e-300)
    return np.clip(0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2), 0.0, 1.0)


def disc_overlap(d_deg: np.ndarray, r1_deg: float, r2_deg: float) -> np.ndarray:
    """Area (deg^2) where two discs of radii r1, r2 overlap, their centres `d_deg` apart.

    Used on the sphere of directions at small angles (a few deg, where it is flat to < 0.1 %):
    the lens's acceptance cone against a source's disc.
    """
    d = np.abs(np.asarray(d_deg, np.float64))
    r1, r2 = float(r1_deg), float(r2_deg)
    out = np.zeros_like(d)
    inside = d <= abs(r1 - r2)
    out[inside] = math.pi * min(r1, r2) ** 2
    part = ~inside & (d < r1 + r2)
    if part.any():
        dp = d[part]
        a1 = np.arccos(np.clip((dp ** 2 + r1 ** 2 - r2 ** 2) / (2 * dp * r1), -1.0, 1.0))
        a2 = np.arccos(np.clip((dp ** 2 + r2 ** 2 - r1 ** 2) / (2 * dp * r2), -1.0, 1.0))
        k = (-dp + r1 + r2) * (dp + r1 - r2) * (dp - r1 + r2) * (dp + r1 + r2)
        out[part] = r1 ** 2 * a1 + r2 ** 2 * a2 - 0.5 * np.sqrt(np.clip(k, 0.0, None))
    return out


#: Reflected energy (radiance x deg^2 of direction) of an LED of intensity 1: the rig's empirical
#: brightness, at which a p=0 glare point (Fresnel R ~ 0.05) clips the sensor as in the rig's images.
LED_ENERGY = 480.0 * math.pi


def led_radiance(ang_deg: np.ndarray, light, acceptance_deg: float) -> np.ndarray:
    """(n,) radiance from an LED seen along rays `ang_deg` (deg) from the direction to its
    centre: its radiance times the share of the lens's cone that overlaps its disc."""
    a = max(light.angular_radius_deg, 1e-3)
    acc = max(acceptance_deg, 1e-3)
    L = light.intensity * LED_ENERGY / (math.pi * a * a)
    return L * disc_overlap(ang_deg, acc, a) / (math.pi * acc * acc)


def backlight_radiance(ang_deg: np.ndarray, optics: RigOptics) -> np.ndarray:
    """(n,) backlight seen along rays `ang_deg` from the camera axis: `optics.backlight` on the
    axis (the background), falling off as the lens's cone leaves the backlight's disc."""
    acc = max(optics.camera.acceptance_deg, 1e-3)
    b = max(optics.backlight_radius_deg, 1e-3)
    return optics.backlight * disc_overlap(ang_deg, acc, b) / disc_overlap(np.zeros(1), acc, b)[0]


def _substrate_R(optics: RigOptics, cos_i: np.ndarray, n_outside: float) -> np.ndarray:
    """(n,) specular reflectance of the substrate top met from a medium of index `n_outside`."""
    if optics.substrate_reflectance is not None:
        return np.full(np.shape(cos_i), float(optics.substrate_reflectance))
    return fresnel_reflectance(cos_i, n_outside, optics.substrate_n)


def _refract(d: np.ndarray, n: np.ndarray, eta: float, cos_t: np.ndarray) -> np.ndarray:
    """Refract unit directions d at unit normals n (facing against d), eta = n1/n2."""
    cos_i = -(d * n).sum(1, keepdims=True)
    return eta * d + (eta * cos_i - cos_t[:, None]) * n


#: Vertical tolerance (mm) for a face to count as lying on the substrate plane z = 0.
_WET_TOL_MM = 1e-6
_DOWN = np.array([0.0, 0.0, -1.0])


def crease_normals(mesh: trimesh.Trimesh, crease_deg: float = 180.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner shading normals with creases; and which faces are the wetted base.

    A face whose three vertices lie on the substrate plane (|z| <= 1e-6 mm) and whose normal
    points down is part of the wetted base: its corners get its exact face normal (-z), and no
    other face averages it in, so the contact line is a crease. Every other corner gets the
    angle-weighted mean of the normals of the faces around its vertex that are not wetted and turn
    less than `crease_deg` from its own face (sharp edges of imported meshes stay sharp too).

    Returns
    -------
    normals : (F, 3, 3) float64
        Unit normal at each face's corners, in the order of `mesh.faces`.
    wetted : (F,) bool
        Faces of the wetted base.
    """
    faces = mesh.faces
    fn = mesh.face_normals
    F = len(faces)
    z = mesh.vertices[:, 2][faces]
    wetted = (np.abs(z) <= _WET_TOL_MM).all(1) & (fn[:, 2] < -0.999)
    corner_v = faces.ravel()
    corner_f = np.repeat(np.arange(F), 3)
    weight = (_corner_angles(mesh.vertices[faces]) * ~wetted[:, None]).ravel()
    if crease_deg >= 180.0:  # no crease but the contact line: one normal per vertex of the free surface
        vn = np.stack([np.bincount(corner_v, weight * fn[corner_f, c], minlength=len(mesh.vertices))
                       for c in range(3)], 1)
        norm = np.linalg.norm(vn, axis=1, keepdims=True)
        vn /= np.where(norm > 1e-12, norm, 1.0)
        acc = vn[faces]
        acc[wetted] = _DOWN  # the substrate plane's normal, exactly
        bad = np.linalg.norm(acc, axis=2) < 0.5  # a vertex of degenerate faces only
        if bad.any():
            acc[bad] = np.broadcast_to(fn[:, None, :], acc.shape)[bad]
        return acc, wetted
    order = np.argsort(corner_v, kind="stable")
    counts = np.bincount(corner_v, minlength=len(mesh.vertices))
    starts = np.cumsum(counts) - counts
    # every (corner, neighbouring corner at the same vertex) pair, for the corners to smooth
    mine = np.flatnonzero(~wetted[corner_f])
    k = counts[corner_v[mine]]
    owner = np.repeat(mine, k)
    within = np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k)
    other = order[np.repeat(starts[corner_v[mine]], k) + within]
    fa, fb = corner_f[owner], corner_f[other]
    keep = ((fn[fa] * fn[fb]).sum(1) > math.cos(math.radians(crease_deg))) & (weight[other] > 0)
    owner, fb = owner[keep], fb[keep]
    w = weight[other[keep]]
    acc = np.zeros((3 * F, 3))
    for c in range(3):
        acc[:, c] = np.bincount(owner, w * fn[fb, c], minlength=3 * F)
    acc = acc.reshape(F, 3, 3)
    acc[wetted] = _DOWN  # the substrate plane's normal, exactly
    return _unit_or_face(acc, fn), wetted


def _corner_angles(tri: np.ndarray) -> np.ndarray:
    """(F, 3) interior angle (rad) at each corner of triangles (F, 3, 3)."""
    e = [tri[:, (k + 1) % 3] - tri[:, k] for k in range(3)]  # edge k runs from corner k to k+1
    e = [v / (np.linalg.norm(v, axis=1, keepdims=True) + 1e-300) for v in e]
    # at corner k: between edge k (outgoing) and the reversed edge k-1 (incoming)
    return np.stack([np.arccos(np.clip(-(e[k] * e[k - 1]).sum(1), -1.0, 1.0)) for k in range(3)], 1)


def _unit_or_face(acc: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """Normalise (F, 3, 3) corner normals; degenerate ones fall back to their face's normal."""
    norm = np.linalg.norm(acc, axis=2, keepdims=True)
    bad = norm[..., 0] < 1e-12
    acc[bad] = np.broadcast_to(fn[:, None, :], acc.shape)[bad]
    norm[bad] = 1.0
    return acc / norm


class _Scene:
    """A mesh ready for ray queries, with creased shading normals (see `crease_normals`)."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.mesh = mesh
        self.rt = RayMeshIntersector(mesh)
        # a caller that turns one mesh many times may hand its normals along (see `turned_mesh`)
        cached = mesh.metadata.get("labkit_crease_normals")
        self.cn, self.wetted = cached if cached is not None else crease_normals(mesh)

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray):
        """(ray index, location, shading normal, face index) of each ray's first hit."""
        tri, ray, loc = self.rt.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
        if len(tri) == 0:
            return ray, loc, np.zeros((0, 3)), tri
        bary = trimesh.triangles.points_to_barycentric(self.mesh.triangles[tri], loc)
        n = (self.cn[tri] * bary[:, :, None]).sum(1)
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        return ray, loc, n, tri

    def blocked(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """(n,) bool: the ray from each origin hits the mesh again."""
        if len(origins) == 0:
            return np.zeros(0, bool)
        return self.rt.intersects_any(origins, dirs)


def turned_mesh(mesh: trimesh.Trimesh, yaw_deg: float, normals=None) -> tuple[trimesh.Trimesh, tuple]:
    """`mesh` turned by `yaw_deg` about the world z axis, its crease normals turned along.

    For rendering many views of one drop: the turn keeps the wetted base on z = 0, so the normals
    need no recomputation. `normals`: `crease_normals(mesh)` if already known. Returns the turned
    mesh (its normals in `metadata`) and the normals of `mesh` for the next call.
    """
    normals = normals if normals is not None else crease_normals(mesh)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = trimesh.Trimesh(mesh.vertices @ R.T, mesh.faces, process=False)
    out.metadata["labkit_crease_normals"] = (normals[0] @ R.T, normals[1])
    return out, normals


def pentagon_kernel(radius_px: float) -> np.ndarray:
    """Normalised blur kernel of a regular pentagon aperture with circumradius `radius_px`."""
    r = max(radius_px, 0.5)
    size = int(math.ceil(r)) * 2 + 1
    k = np.zeros((size, size), np.float32)
    c = size // 2
    pts = np.array([[c + r * math.sin(2 * math.pi * i / 5), c - r * math.cos(2 * math.pi * i / 5)]
                    for i in range(5)], np.float32)
    cv2.fillConvexPoly(k, np.round(pts * 16).astype(np.int32), 1.0, lineType=cv2.LINE_AA, shift=4)
    if k.sum() == 0:
        k[c, c] = 1.0
    return k / k.sum()


def _substrate_blocks(optics: RigOptics, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """True where the substrate hides the backlight: below z = 0, or in its groove profile."""
    if not optics.substrate:
        return np.zeros_like(x, bool)
    top = np.zeros_like(x)
    if optics.groove_pitch_mm > 0 and abs(math.sin(math.radians(optics.alpha_deg))) < 0.035:
        # looking along the grooves (alpha ~ 0): the edge shows the square profile
        phase = np.mod(x / optics.groove_pitch_mm, 1.0)
        top = np.where(phase < 0.5, 0.0, -optics.groove_depth_mm)
    return z < top


def _reflect(d: np.ndarray, n: np.ndarray) -> np.ndarray:
    return d - 2.0 * (d * n).sum(1, keepdims=True) * n


def _collect(optics: RigOptics, p: np.ndarray, d: np.ndarray, leds: bool = True) -> np.ndarray:
    """(n, 3) light [red LED, green LED, backlight] that a ray leaving the drop at p (mm) in
    direction d collects (traced backwards: d points towards where the light comes from).

    The backlight is a disc about +y far away, each LED a disc about the direction to its source;
    each is seen with the share of the lens's cone that overlaps it (`backlight_radiance`,
    `led_radiance`). A ray heading down meets the dry substrate top (z = 0, over
    |y| <= substrate_half_length_mm) first: it collects, times the top's Fresnel reflectance for
    air over the substrate, what its mirror image (z flipped) collects. `leds=False` leaves out
    the LEDs seen directly (the mirrored ones stay).
    """
    out = np.zeros((len(d), 3))
    down = np.zeros(len(d), bool)
    if optics.substrate:
        t = np.where(d[:, 2] < 0, np.clip(p[:, 2], 0.0, None) / np.maximum(-d[:, 2], 1e-12), np.inf)
        down = (d[:, 2] < 0) & (np.abs(p[:, 1] + t * d[:, 1]) <= optics.substrate_half_length_mm)
    ang = np.degrees(np.arccos(np.clip(d[:, 1], -1.0, 1.0)))  # the same for the mirror image
    out[:, 2] = backlight_radiance(ang, optics)
    if optics.lights and (leds or down.any()):
        dm = d.copy()
        dm[down, 2] *= -1.0
        for k, light in enumerate(optics.lights[:2]):
            src = -np.asarray(light.direction, float)
            ang = np.degrees(np.arccos(np.clip(dm @ src, -1.0, 1.0)))
            out[:, k] = led_radiance(ang, light, optics.camera.acceptance_deg)
            if not leds:
                out[~down, k] = 0.0
    if down.any():
        out[down] *= _substrate_R(optics, -d[down, 2], 1.0)[:, None]
    return out


def _through_drop(scene: "_Scene", loc: np.ndarray, n: np.ndarray, d: np.ndarray,
                  optics: RigOptics) -> np.ndarray:
    """(n_hits, 3) light seen along each camera ray that hits the drop, but for the LEDs' p=0.

    Traced backwards from the camera: the reflection at the first surface (of the backlight, and
    of the LEDs' mirror images in the substrate); the
    refracted ray inside the drop, which at every further hit splits by Fresnel into a ray leaving
    the drop (collecting backlight and LEDs, `_collect`) and one reflected back in (all of it under
    total internal reflection), for at most `optics.max_bounces` internal hits. At the wetted base
    (the water-substrate interface) the ray is reflected and the rest absorbed. Paths that carry less than 1e-3 of the ray, or leave towards the drop again, end.
    (The wetted base reflects by Fresnel for the liquid over the substrate, `_substrate_R`.)
    """
    m = optics.refractive_index
    out = np.zeros((len(loc), 3))
    if len(loc) == 0:
        return out
    cos1 = -(d * n).sum(1)
    R1, cos_t1 = _fresnel_unpolarised(cos1, 1.0, m)
    # the first surface's reflection of the backlight (at grazing incidence near the silhouette)
    r = _reflect(d, n)
    got = R1[:, None] * _collect(optics, loc, r, leds=False)  # the LEDs' direct p=0: in render()
    out += got * ~_leaves_into_drop(scene, loc, r, got.max(1))[:, None]
    ok = ~np.isnan(cos_t1)
    idx = np.flatnonzero(ok)
    dirs = _refract(d[ok], n[ok], 1.0 / m, cos_t1[ok])
    pos = loc[ok]
    weight = 1.0 - R1[ok]
    for _ in range(max(int(optics.max_bounces), 1)):
        if len(idx) == 0:
            break
        hit, p2, n2, tri = scene.first_hit(pos + dirs * 1e-5, dirs)
        idx, dv, weight = idx[hit], dirs[hit], weight[hit]
        wet = scene.wetted[tri] & optics.substrate
        n_in = -n2
        cos2 = -(dv * n_in).sum(1)
        R2, cos_t2 = _fresnel_unpolarised(cos2, m, 1.0)
        leave = ~np.isnan(cos_t2) & ~wet
        if leave.any():
            d_out = _refract(dv[leave], n_in[leave], m, cos_t2[leave])
            got = (weight[leave] * (1.0 - R2[leave]))[:, None] * _collect(optics, p2[leave], d_out)
            got *= ~_leaves_into_drop(scene, p2[leave], d_out, got.max(1))[:, None]
            np.add.at(out, idx[leave], got)
        # what stays inside: Fresnel (or total) reflection, or the substrate's at the wetted base
        R_wet = _substrate_R(optics, cos2, m) if wet.any() else 0.0
        keep_w = np.where(wet, weight * R_wet, weight * R2)
        n_ref = np.where(wet[:, None], np.array([0.0, 0.0, 1.0]), n_in)
        dirs = _reflect(dv, n_ref)
        alive = keep_w > 1e-3
        idx, pos, dirs, weight = idx[alive], p2[alive], dirs[alive], keep_w[alive]
    return out


def _leaves_into_drop(scene: "_Scene", p: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n,) bool: the ray meets the drop again (only checked where it would carry light)."""
    res = np.zeros(len(p), bool)
    sel = np.flatnonzero(w > 1e-4)
    if len(sel):
        res[sel] = scene.blocked(p[sel] + d[sel] * 1e-5, d[sel])
    return res


def _shade(scene: "_Scene", optics: RigOptics, x: np.ndarray, z: np.ndarray, y0: float):
    """(n, 3) light [red, green, blue] of camera rays through world points (x, z) (n,), mm.

    Also returns the indices of the rays that hit the drop and their first-hit points.
    """
    cam = optics.camera
    m = optics.refractive_index
    origins = np.stack([x, np.full_like(x, y0), z], 1)
    dirs = np.tile([0.0, 1.0, 0.0], (len(x), 1))
    sample = np.zeros((len(x), 3))
    ray, loc, n, _ = scene.first_hit(origins, dirs)
    # --- p=0 glare points of the lateral lights
    for k, light in enumerate(optics.lights[:2]):
        L = np.asarray(light.direction, float)
        cos_i = -(n @ L)
        lit = cos_i > 0
        R, _ = _fresnel_unpolarised(cos_i, 1.0, m)
        refl = L[None, :] - 2 * (n @ L)[:, None] * n
        ang = np.degrees(np.arccos(np.clip(refl @ TO_CAMERA, -1.0, 1.0)))
        got = np.where(lit, R * led_radiance(ang, light, cam.acceptance_deg), 0.0)
        # the LED must reach the point: not through the drop itself (e.g. a rim's shadow)
        got *= ~_leaves_into_drop(scene, loc, np.broadcast_to(-L, loc.shape), got)
        sample[ray, k] += got
    # --- p=1 of the backlight, and every light's internally reflected paths
    through = _through_drop(scene, loc, n, dirs[ray], optics)
    blocked = _substrate_blocks(optics, x, z)
    sample[:, 2] = np.where(blocked, 0.0, optics.backlight)
    sample[ray, :2] += through[:, :2]
    sample[ray, 2] = np.where(blocked[ray], 0.0, through[:, 2] * optics.backlight_through)
    return sample, ray, loc


#: Camera models of `render(aperture=...)` (see the module docstring).
APERTURES = ("overlap", "traced")


def _cone_directions(u: np.ndarray, v: np.ndarray, half_angle_deg: float) -> np.ndarray:
    """(n, 3) unit directions about +y, uniform over the disc of half-angle `half_angle_deg`.

    (u, v) (n,) in [0, 1)^2 map onto the unit disc by Shirley's concentric map (strata of the
    square stay compact on the disc), the disc onto the plane y = 1 scaled by tan(half angle): a
    thin lens's uniform aperture seen from a point of its focal plane.
    """
    a, b = 2.0 * u - 1.0, 2.0 * v - 1.0
    first = np.abs(a) > np.abs(b)
    r = np.where(first, a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(first, 0.25 * math.pi * b / a, 0.5 * math.pi - 0.25 * math.pi * a / b)
    phi = np.where(r == 0, 0.0, phi)
    t = math.tan(math.radians(half_angle_deg))
    d = np.stack([t * r * np.cos(phi), np.ones_like(r), t * r * np.sin(phi)], 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _disc_sources(optics: RigOptics, d: np.ndarray) -> np.ndarray:
    """(n, 3) light [red LED, green LED, backlight] seen along rays leaving the scene in unit
    directions d (n, 3): each source a plain disc, no overlap with the lens's cone (the traced
    aperture samples the cone itself). The backlight: `optics.backlight` within
    `backlight_radius_deg` of +y; an LED: its radiance (`led_radiance`'s, LED_ENERGY spread over
    its disc) within its angular radius of the direction to it."""
    out = np.zeros((len(d), 3))
    out[:, 2] = np.where(d[:, 1] >= math.cos(math.radians(max(optics.backlight_radius_deg, 1e-3))),
                         optics.backlight, 0.0)
    for k, light in enumerate(optics.lights[:2]):
        a = max(light.angular_radius_deg, 1e-3)
        src = -np.asarray(light.direction, float)
        src = src / np.linalg.norm(src)
        L = light.intensity * LED_ENERGY / (math.pi * a * a)
        out[:, k] = np.where(d @ src >= math.cos(math.radians(a)), L, 0.0)
    return out


def _trace(scene: "_Scene", optics: RigOptics, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(n, 3) light [red, green, blue] seen along rays from origins o (n, 3) mm in unit directions
    d (n, 3), traced backwards through drop and substrate (the traced aperture).

    Every ray is followed to its next event: the drop (outside: Fresnel's reflected and refracted
    parts both followed; inside: the part leaving and the part reflected back in, all of it under
    total internal reflection, the wetted base reflecting by `_substrate_R` for the liquid and
    absorbing the rest), the substrate's dry top (a ray heading down meets z = 0 over
    |y| <= substrate_half_length_mm and goes on mirrored, times `_substrate_R` for air), or
    nothing: then it collects the sources it points at (`_disc_sources`; the backlight seen after
    the drop times `backlight_through`). Paths end below 1e-3 of their ray's weight, after
    `optics.max_bounces` internal hits, or on escaping from inside (a leak of an open mesh).
    """
    m = optics.refractive_index
    half = optics.substrate_half_length_mm
    out = np.zeros((len(o), 3))
    idx = np.arange(len(o))
    w = np.ones(len(o))
    inside = np.zeros(len(o), bool)
    touched = np.zeros(len(o), bool)  # has met the drop (for backlight_through)
    bounces = np.zeros(len(o), np.int64)
    fn = scene.mesh.face_normals
    up = np.array([0.0, 0.0, 1.0])
    for _ in range(2 * max(int(optics.max_bounces), 1) + 8):
        if len(idx) == 0:
            break
        hit, loc, nrm, tri = scene.first_hit(o, d)
        t_mesh = np.full(len(o), np.inf)
        t_mesh[hit] = ((loc - o[hit]) * d[hit]).sum(1)
        t_plane = np.full(len(o), np.inf)
        if optics.substrate:
            down = ~inside & (d[:, 2] < 0)
            tp = np.clip(o[:, 2], 0.0, None) / np.maximum(-d[:, 2], 1e-12)
            ok = down & (np.abs(o[:, 1] + tp * d[:, 1]) <= half)
            t_plane[ok] = tp[ok]
        row = np.full(len(o), -1)
        row[hit] = np.arange(len(hit))
        on_plane = t_plane < t_mesh
        on_mesh = (row >= 0) & ~on_plane
        esc = ~on_plane & ~on_mesh & ~inside
        if esc.any():
            got = w[esc, None] * _disc_sources(optics, d[esc])
            got[:, 2] *= np.where(touched[esc], optics.backlight_through, 1.0)
            np.add.at(out, idx[esc], got)
        new = []  # (idx, origin, direction, weight, inside, touched, bounces)
        sel = np.flatnonzero(on_plane)
        if len(sel):
            p = o[sel] + t_plane[sel, None] * d[sel]
            p[:, 2] = 0.0
            dm = d[sel] * np.array([1.0, 1.0, -1.0])
            new.append((idx[sel], p, dm, w[sel] * _substrate_R(optics, -d[sel, 2], 1.0),
                        inside[sel], touched[sel], bounces[sel]))
        # drop from outside: reflected and refracted parts
        sel = np.flatnonzero(on_mesh & ~inside)
        if len(sel):
            r = row[sel]
            n = nrm[r]
            dv = d[sel]
            bad = (dv * n).sum(1) >= 0  # a shading normal turned away from the ray: the face's
            n[bad] = fn[tri[r][bad]]
            cos1 = -(dv * n).sum(1)
            R1, cos_t1 = _fresnel_unpolarised(cos1, 1.0, m)
            p = loc[r]
            t_in = np.ones(len(sel), bool)
            new.append((idx[sel], p, _reflect(dv, n), w[sel] * R1, ~t_in, t_in, bounces[sel]))
            ok = ~np.isnan(cos_t1)
            if ok.any():
                new.append((idx[sel][ok], p[ok], _refract(dv[ok], n[ok], 1.0 / m, cos_t1[ok]),
                            w[sel][ok] * (1.0 - R1[ok]), t_in[ok], t_in[ok], bounces[sel][ok]))
        # drop from inside: the part leaving and the part kept in (or the wetted base's reflection)
        sel = np.flatnonzero(on_mesh & inside & (bounces < max(int(optics.max_bounces), 1)))
        if len(sel):
            r = row[sel]
            n_in = -nrm[r]
            dv = d[sel]
            bad = (dv * n_in).sum(1) >= 0
            n_in[bad] = -fn[tri[r][bad]]
            wet = scene.wetted[tri[r]] & optics.substrate
            cos2 = -(dv * n_in).sum(1)
            R2, cos_t2 = _fresnel_unpolarised(cos2, m, 1.0)
            p = loc[r]
            b = bounces[sel] + 1
            leave = ~np.isnan(cos_t2) & ~wet
            t_in = np.ones(len(sel), bool)
            if leave.any():
                new.append((idx[sel][leave], p[leave], _refract(dv[leave], n_in[leave], m, cos_t2[leave]),
                            w[sel][leave] * (1.0 - R2[leave]), ~t_in[leave], t_in[leave], b[leave]))
            R_wet = _substrate_R(optics, cos2, m) if wet.any() else 0.0
            keep = np.where(wet, R_wet, R2)
            n_ref = np.where(wet[:, None], up, n_in)
            new.append((idx[sel], p, _reflect(dv, n_ref), w[sel] * keep, t_in, t_in, b))
        if not new:
            break
        idx, o, d, w, inside, touched, bounces = (np.concatenate(c) for c in zip(*new))
        alive = w > 1e-3
        idx, o, d, w, inside, touched, bounces = (a[alive] for a in (idx, o, d, w, inside, touched, bounces))
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        o = o + d * 1e-5
    return out


def _shade_traced(scene: "_Scene", optics: RigOptics, x: np.ndarray, z: np.ndarray, u: np.ndarray,
                  v: np.ndarray, y0: float) -> np.ndarray:
    """(n, 3) light [red, green, blue] of thin-lens camera rays (the traced aperture).

    Each ray passes through the focal-plane point (x, camera.focus_y_mm, z) (n,) mm in the
    direction `_cone_directions(u, v)` (u, v (n,) in [0, 1)); it starts on the plane y = y0 (in
    front of the drop and of the substrate). A ray that crosses the substrate's front face
    (y = -substrate_half_length_mm) below its top (`_substrate_blocks`) is stopped there: black.
    """
    cam = optics.camera
    d = _cone_directions(u, v, cam.acceptance_deg)
    fy = float(cam.focus_y_mm)
    o = np.stack([x, np.full_like(x, fy), z], 1) + ((y0 - fy) / d[:, 1])[:, None] * d
    sample = np.zeros((len(x), 3))
    live = np.ones(len(x), bool)
    if optics.substrate:
        t = (-optics.substrate_half_length_mm - fy) / d[:, 1]
        live = ~_substrate_blocks(optics, x + t * d[:, 0], z + t * d[:, 2])
    sample[live] = _trace(scene, optics, o[live], d[live])
    return sample


def _direction_strata(rng: np.random.Generator, n_pix: int, k: int) -> np.ndarray:
    """(n_pix, k*k) int: for each pixel a random permutation of the k x k direction strata, so that
    a pixel's i-th position sample gets the pixel's i-th direction stratum (both stratified)."""
    return rng.permuted(np.tile(np.arange(k * k), (n_pix, 1)), axis=1)


def _stratum_uv(rng: np.random.Generator, cell: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) uniform within the direction strata `cell` (n,) of a k x k grid over [0, 1)^2."""
    return (cell % k + rng.random(len(cell))) / k, (cell // k + rng.random(len(cell))) / k


#: Adaptive refinement (spp > 1): a pixel whose samples differ by more than `REFINE_SPREAD` in any
#: channel (radiance units; the backlight is ~0.85), and its 8 neighbours, are sampled again on a
#: jittered `REFINE_K` x `REFINE_K` grid, which replaces their value. Thin bright slivers at the
#: contact line (a path LED -> drop -> substrate -> camera over ~1 % of a pixel) are then counted by
#: their area instead of by how many of the few samples happened to land on them.
REFINE_SPREAD = 0.2
REFINE_K = 8
#: The contact-line band: pixels of the drop (dilated by 2 px) whose centre lies less than this many
#: pixels above the substrate plane are always refined (the slivers there are thinner than the base
#: grid's cells and may be missed by all of its samples).
CONTACT_BAND_PX = 4.0


def render(shape_or_mesh, optics: RigOptics, spp: int = 1, noise: bool = True, seed: int = 0,
           counts: bool = True, refine: bool = True, aperture: str = "overlap") -> Render:
    """Render one frame of a droplet shape (or trimesh) with the rig's optics.

    Parameters
    ----------
    shape_or_mesh : Shape or trimesh.Trimesh
        The drop in world mm (see labkit.synth.shapes).
    optics : RigOptics
        Camera, lights, sensor and substrate.
    spp : {1, 4, 16, 64, 256}
        Samples per pixel. 1: the pixel centre (the simulated camera). More: one sample in each
        cell of a k x k grid, jittered within its cell per pixel (seeded by `seed`, so
        deterministic), then adaptive refinement (`refine`). Jitter matters at the contact line: a
        path there (LED -> drop -> wetted base -> back surface -> camera) lights a sliver about
        0.5-2 % of a pixel's area; on a fixed grid the cells' centres either miss it or count it
        with a whole cell's weight.
    noise : bool
        Add shot and read noise (seeded by `seed`).
    counts : bool
        Also run the sensor (counts, image); False leaves them None (for callers with their own).
    refine : bool
        With spp > 1: pixels whose samples disagree (`REFINE_SPREAD`), and their neighbours, are
        sampled again with REFINE_K^2 jittered samples ("overlap": they replace the pixel's value;
        "traced": they are added to its samples).
    aperture : {"overlap", "traced"}
        The camera model (module docstring). "overlap" (default here and in the simulated camera:
        the fastest, and good at spp 1): one orthographic ray per sample, sources weighted by the
        overlap of the lens's cone with their discs, then the depth blur (`Camera.blur_px_per_mm`).
        "traced" (the training images', labkit.synth.dataset.TRAIN_APERTURE, and `labkit synth
        render`'s): thin-lens rays through the focal plane y = `Camera.focus_y_mm` in directions
        stratified over the cone of half-angle `Camera.acceptance_deg`, sources as plain discs, the
        substrate's mirror images and front face; no depth blur on top (defocus is traced). Noisier
        per sample: the LEDs' glare points are lit by the share of the cone that meets the LED's
        disc (about (1 deg / 2.2 deg)^2 of the samples), so it wants 16 samples or more.
    """
    mesh = shape_or_mesh if isinstance(shape_or_mesh, trimesh.Trimesh) else shape_or_mesh.mesh()
    cam = optics.camera
    H, W = cam.height, cam.width
    if spp not in _SPP:
        raise ValueError(f"spp must be one of {sorted(_SPP)}, got {spp}")
    if aperture not in APERTURES:
        raise ValueError(f"aperture must be one of {', '.join(APERTURES)}, got {aperture!r}")
    traced = aperture == "traced"
    scene = _Scene(mesh)
    radiance = np.zeros((H * W, 3), np.float64)
    lo = np.full((H * W, 3), np.inf)
    hi = np.full((H * W, 3), -np.inf)
    depth = np.full(H * W, np.nan)
    mask = np.zeros(H * W, bool)
    hit = np.zeros(H * W, bool)
    rows, cols = np.mgrid[0:H, 0:W]
    cols, rows = cols.ravel(), rows.ravel()
    y0 = float(mesh.bounds[0, 1]) - 1.0
    jitter = np.random.default_rng([seed, 0x5EED])
    half = 0.5 / math.isqrt(spp)
    if traced:  # directions: their own stream, so the positions' jitter is the default mode's
        dir_rng = np.random.default_rng([seed, 0xA9E7])
        y_start = min(y0, -optics.substrate_half_length_mm - 1.0) if optics.substrate else y0
        strata = _direction_strata(dir_rng, H * W, math.isqrt(spp))
        x, z = cam.world_of(cols, rows)  # the chief rays: the contact band's pixels of the drop
        ray, _, _, _ = scene.first_hit(np.stack([x, np.full_like(x, y0), z], 1),
                                       np.tile([0.0, 1.0, 0.0], (len(x), 1)))
        hit[ray] = True
    for s, (dx, dz) in enumerate(_SPP[spp]):
        if spp > 1:
            dx = dx + jitter.uniform(-half, half, H * W)
            dz = dz + jitter.uniform(-half, half, H * W)
        x, z = cam.world_of(cols + dx, rows + dz)
        if traced:
            u, v = _stratum_uv(dir_rng, strata[:, s], math.isqrt(spp))
            sample = _shade_traced(scene, optics, x, z, u, v, y_start)
        else:
            sample, ray, loc = _shade(scene, optics, x, z, y0)
            if spp == 1:
                depth[ray] = loc[:, 1]
                mask[ray] = True
            hit[ray] = True
        radiance += sample / len(_SPP[spp])
        np.minimum(lo, sample, out=lo)
        np.maximum(hi, sample, out=hi)
    if spp > 1 and refine:
        spread = ((hi - lo).max(1) > REFINE_SPREAD).reshape(H, W)
        todo = cv2.dilate(spread.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        if optics.substrate:
            near = cv2.dilate(hit.reshape(H, W).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            _, zc = cam.world_of(0.0, np.arange(H))
            band = (zc >= -0.5 * cam.mm_per_px) & (zc <= CONTACT_BAND_PX * cam.mm_per_px)
            todo |= near & band[:, None]
        todo = np.flatnonzero(todo.ravel())
        if len(todo):
            cells = np.asarray(_SPP[REFINE_K * REFINE_K])
            n = len(cells)
            hk = 0.5 / REFINE_K
            dx = np.tile(cells[:, 0], len(todo)) + jitter.uniform(-hk, hk, n * len(todo))
            dz = np.tile(cells[:, 1], len(todo)) + jitter.uniform(-hk, hk, n * len(todo))
            x, z = cam.world_of(np.repeat(cols[todo], n) + dx, np.repeat(rows[todo], n) + dz)
            if traced:
                cell = _direction_strata(dir_rng, len(todo), REFINE_K).ravel()
                u, v = _stratum_uv(dir_rng, cell, REFINE_K)
                sample = _shade_traced(scene, optics, x, z, u, v, y_start)
                radiance[todo] = (radiance[todo] * spp + sample.reshape(len(todo), n, 3).sum(1)) / (spp + n)
            else:
                sample, _, _ = _shade(scene, optics, x, z, y0)
                radiance[todo] = sample.reshape(len(todo), n, 3).mean(1)
    if spp > 1 or traced:  # silhouette and depth from the pixel centres
        x, z = cam.world_of(cols, rows)
        ray, loc, _, _ = scene.first_hit(np.stack([x, np.full_like(x, y0), z], 1),
                                      np.tile([0.0, 1.0, 0.0], (len(x), 1)))
        depth[ray] = loc[:, 1]
        mask[ray] = True
    radiance = radiance.reshape(H, W, 3).astype(np.float32)
    if not traced:  # the traced aperture's rays carry the defocus already
        radiance = _defocus(radiance, depth.reshape(H, W), cam)
    if not counts:
        return Render(radiance, None, None, mask.reshape(H, W), depth.reshape(H, W).astype(np.float32))
    cts = sensor_counts(radiance, optics, noise=noise, seed=seed)
    full = float(2 ** optics.sensor.bits - 1)
    return Render(radiance, cts, cts.astype(np.float32) / full, mask.reshape(H, W),
                  depth.reshape(H, W).astype(np.float32))


def _defocus(radiance: np.ndarray, depth: np.ndarray, cam) -> np.ndarray:
    """Blur by distance from the focal plane: the drop's median depth sets one pentagon kernel."""
    if cam.blur_px_per_mm <= 0 or np.all(np.isnan(depth)):
        return radiance
    dy = abs(float(np.nanmedian(depth)) - cam.focus_y_mm)
    k = pentagon_kernel(cam.blur_px_per_mm * dy)
    return cv2.filter2D(radiance, -1, k, borderType=cv2.BORDER_REPLICATE)


def sensor_counts(radiance: np.ndarray, optics: RigOptics, noise: bool = True, seed: int = 0) -> np.ndarray:
    """Camera counts (H, W, 3) uint16 from per-light radiance (H, W, 3): crosstalk, noise, clipping."""
    s = optics.sensor
    T = np.asarray(s.crosstalk, np.float64)
    mixed = radiance.astype(np.float64) @ T.T * s.full_scale + s.dark_counts
    if noise:
        rng = np.random.default_rng(seed)
        electrons = rng.poisson(np.clip(mixed, 0, None) * s.electrons_per_count)
        mixed = electrons / s.electrons_per_count + rng.normal(0.0, s.read_noise_counts, mixed.shape)
    top = 2 ** s.bits - 1
    return np.clip(np.rint(mixed), 0, top).astype(np.uint16)
