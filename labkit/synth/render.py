"""Deterministic geometric-optics renderer of the rig (trimesh + embreex ray casting).

For each camera ray (orthographic, along +y):
- blue backlight (p=1): the ray is refracted into the drop, out through its far side (Fresnel
  transmission at both, total internal reflection ends it); the pixel is lit if the exit
  direction lies within the lens's acceptance angle of the axis. A ray that misses the drop sees
  the backlight, unless the substrate is in the way: the dark silhouette with a bright centre.
- lateral LEDs (p=0): the LED's light is reflected at the first surface point (Fresnel
  reflectance); the pixel is lit with a smooth fall-off in the angle between the reflected ray
  and the direction to the camera, over the LED's divergence.
Then the camera: defocus by depth (pentagon aperture), crosstalk between channels, shot and read
noise, bit depth and saturation. Surface normals are interpolated from vertex normals, so glare
points do not jump between facets.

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

#: Stratified sub-pixel offsets for spp = 1 and 4 (deterministic).
_SPP = {1: [(0.0, 0.0)], 4: [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]}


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


def _refract(d: np.ndarray, n: np.ndarray, eta: float, cos_t: np.ndarray) -> np.ndarray:
    """Refract unit directions d at unit normals n (facing against d), eta = n1/n2."""
    cos_i = -(d * n).sum(1, keepdims=True)
    return eta * d + (eta * cos_i - cos_t[:, None]) * n


class _Scene:
    """A mesh ready for ray queries with smooth normals."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.mesh = mesh
        self.rt = RayMeshIntersector(mesh)
        self.vn = mesh.vertex_normals.copy()

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray):
        """(ray index, location, smooth normal) of each ray's first hit."""
        tri, ray, loc = self.rt.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
        if len(tri) == 0:
            return ray, loc, np.zeros((0, 3))
        bary = trimesh.triangles.points_to_barycentric(self.mesh.triangles[tri], loc)
        n = (self.vn[self.mesh.faces[tri]] * bary[:, :, None]).sum(1)
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        return ray, loc, n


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


def render(shape_or_mesh, optics: RigOptics, spp: int = 1, noise: bool = True, seed: int = 0) -> Render:
    """Render one frame of a droplet shape (or trimesh) with the rig's optics.

    Parameters
    ----------
    shape_or_mesh : Shape or trimesh.Trimesh
        The drop in world mm (see labkit.synth.shapes).
    optics : RigOptics
        Camera, lights, sensor and substrate.
    spp : {1, 4}
        Samples per pixel (stratified, deterministic).
    noise : bool
        Add shot and read noise (seeded by `seed`).
    """
    mesh = shape_or_mesh if isinstance(shape_or_mesh, trimesh.Trimesh) else shape_or_mesh.mesh()
    cam = optics.camera
    H, W = cam.height, cam.width
    if spp not in _SPP:
        raise ValueError(f"spp must be one of {sorted(_SPP)}, got {spp}")
    scene = _Scene(mesh)
    m = optics.refractive_index
    radiance = np.zeros((H * W, 3), np.float64)
    depth = np.full(H * W, np.nan)
    mask = np.zeros(H * W, bool)
    rows, cols = np.mgrid[0:H, 0:W]
    y0 = float(mesh.bounds[0, 1]) - 1.0
    blur_layers: list[tuple[np.ndarray, float]] = []
    for (dx, dz) in _SPP[spp]:
        x, z = cam.world_of(cols.ravel() + dx, rows.ravel() + dz)
        origins = np.stack([x, np.full_like(x, y0), z], 1)
        dirs = np.tile([0.0, 1.0, 0.0], (len(x), 1))
        sample = np.zeros((H * W, 3))
        ray, loc, n = scene.first_hit(origins, dirs)
        if spp == 1:
            depth[ray] = loc[:, 1]
            mask[ray] = True
        # --- p=0 glare points of the lateral lights
        for k, light in enumerate(optics.lights[:2]):
            L = np.asarray(light.direction, float)
            cos_i = -(n @ L)
            lit = cos_i > 0
            R, _ = _fresnel_unpolarised(cos_i, 1.0, m)
            refl = L[None, :] - 2 * (n @ L)[:, None] * n
            ang = np.degrees(np.arccos(np.clip(refl @ TO_CAMERA, -1.0, 1.0)))
            w = np.exp(-0.5 * (ang / max(light.divergence_deg / 2, 1e-3)) ** 2)
            # LEDs are bright: R ~ 0.05 at these incidences gives a glare point that clips the sensor,
            # and its fall-off tail makes the spot a few pixels wide, as in the rig's images
            sample[ray, k] += np.where(lit, light.intensity * 60.0 * R * w, 0.0)
        # --- p=1: backlight through two refractions
        d = dirs[ray]
        cos1 = -(d * n).sum(1)
        R1, cos_t1 = _fresnel_unpolarised(cos1, 1.0, m)
        ok = ~np.isnan(cos_t1)
        d_in = _refract(d[ok], n[ok], 1.0 / m, cos_t1[ok])
        trans = np.zeros(len(ray))
        if ok.any():
            r2, loc2, n2 = scene.first_hit(loc[ok] + d_in * 1e-4, d_in)
            d2 = d_in[r2]
            n_in = -n2  # inside, the normal faces the ray
            cos2 = -(d2 * n_in).sum(1)
            R2, cos_t2 = _fresnel_unpolarised(cos2, m, 1.0)
            ok2 = ~np.isnan(cos_t2)
            d_out = _refract(d2[ok2], n_in[ok2], m, cos_t2[ok2])
            # the backlight is seen if the exit ray (traced back) heads into the lens's acceptance cone
            ang = np.degrees(np.arccos(np.clip(d_out[:, 1], -1.0, 1.0)))
            accepted = np.exp(-0.5 * (ang / optics.camera.acceptance_deg) ** 2)
            idx_ok = np.flatnonzero(ok)[r2][ok2]
            trans[idx_ok] = (1 - R1[idx_ok]) * (1 - R2[ok2]) * accepted
        blocked = _substrate_blocks(optics, x, z)
        back = np.where(blocked, 0.0, optics.backlight)
        sample[:, 2] = back
        sample[ray, 2] = np.where(blocked[ray], 0.0, optics.backlight * trans)
        radiance += sample / len(_SPP[spp])
    if spp > 1:  # silhouette and depth from the pixel centres
        x, z = cam.world_of(cols.ravel(), rows.ravel())
        ray, loc, _ = scene.first_hit(np.stack([x, np.full_like(x, y0), z], 1),
                                      np.tile([0.0, 1.0, 0.0], (len(x), 1)))
        depth[ray] = loc[:, 1]
        mask[ray] = True
    radiance = radiance.reshape(H, W, 3).astype(np.float32)
    radiance = _defocus(radiance, depth.reshape(H, W), cam)
    counts = sensor_counts(radiance, optics, noise=noise, seed=seed)
    full = float(2 ** optics.sensor.bits - 1)
    return Render(radiance, counts, counts.astype(np.float32) / full, mask.reshape(H, W),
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
