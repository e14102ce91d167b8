"""Droplet shapes in mm with exact volume and an exact inside test.

World frame (DESIGN.md): x right in the image, z up (substrate plane z = 0), y along the camera
axis pointing away from the camera. Every shape offers

    shape.contains(points)   (n, 3) mm -> (n,) bool, exact for the shape as defined
    shape.volume_mm3         exact volume (mm^3 = uL)
    shape.mesh()             a watertight trimesh.Trimesh in mm, for rendering

`RevolvedBody` is the workhorse: a body of revolution given by a lower and an upper height
profile zlo(rho) <= zhi(rho) over a radial grid (piecewise linear, so both the inside test and
the closed-form volume are exact for it), stretched by (sx, sy) in its own frame (elliptic
footprints for anisotropic wetting; sx*sy scales the volume) and turned by a yaw angle about z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ..errors import LabkitError


class Shape:
    """Interface of every droplet shape (see module docstring)."""

    volume_mm3: float

    def contains(self, points: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise TypeError(f"{type(self).__name__} does not define contains()")

    def mesh(self) -> trimesh.Trimesh:  # pragma: no cover - interface
        raise TypeError(f"{type(self).__name__} does not define mesh()")

    def bounds(self) -> np.ndarray:
        """(2, 3) min/max corner in mm."""
        return self.mesh().bounds


def _yaw_matrix(yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class RevolvedBody(Shape):
    """Body between zlo(rho) and zhi(rho), rho in [0, rho[-1]], in mm.

    Parameters
    ----------
    rho : (n,) float
        Increasing radii from 0, mm.
    zlo, zhi : (n,) float
        Lower and upper surface heights at those radii, mm, zlo <= zhi. They should meet at
        rho[-1] (a closed rim) unless the body has a vertical wall there.
    sx, sy : float
        Stretch of the body's own x and y axes (its x is the groove direction on a grooved
        substrate).
    yaw_deg : float
        Turn of the body's x axis from world x towards world y, deg.
    center : (2,) float
        World (x, y) of the axis, mm.
    """

    rho: np.ndarray
    zlo: np.ndarray
    zhi: np.ndarray
    sx: float = 1.0
    sy: float = 1.0
    yaw_deg: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)
    n_theta: int = 128
    _mesh: trimesh.Trimesh | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.rho = np.asarray(self.rho, float)
        self.zlo = np.asarray(self.zlo, float)
        self.zhi = np.asarray(self.zhi, float)
        if self.rho[0] != 0 or np.any(np.diff(self.rho) <= 0):
            raise LabkitError("RevolvedBody: rho must start at 0 and increase strictly")
        if np.any(self.zhi < self.zlo - 1e-12):
            raise LabkitError("RevolvedBody: zhi must be >= zlo everywhere")

    @property
    def volume_mm3(self) -> float:
        r0, r1 = self.rho[:-1], self.rho[1:]
        t = self.zhi - self.zlo
        t0, t1 = t[:-1], t[1:]
        # integral of rho * t(rho) over a segment where t is linear in rho, times 2 pi
        per = (r1 - r0) * (r0 * (2 * t0 + t1) + r1 * (t0 + 2 * t1)) / 6.0
        return float(2 * math.pi * per.sum() * self.sx * self.sy)

    def _to_body(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, float) - np.array([self.center[0], self.center[1], 0.0])
        return p @ _yaw_matrix(self.yaw_deg)  # row vectors: p @ R == R^T p

    def contains(self, points: np.ndarray) -> np.ndarray:
        b = self._to_body(points)
        r = np.hypot(b[:, 0] / self.sx, b[:, 1] / self.sy)
        lo = np.interp(r, self.rho, self.zlo)
        hi = np.interp(r, self.rho, self.zhi)
        return (r <= self.rho[-1]) & (b[:, 2] >= lo) & (b[:, 2] <= hi)

    def top_height(self) -> float:
        return float(self.zhi.max())

    def mesh(self) -> trimesh.Trimesh:
        if self._mesh is None:
            self._mesh = self._build_mesh()
        return self._mesh

    def _build_mesh(self) -> trimesh.Trimesh:
        # Profile loop in the (rho, z) half-plane: lower curve outwards, upper curve back in.
        lower = np.stack([self.rho, self.zlo], 1)
        upper = np.stack([self.rho[::-1], self.zhi[::-1]], 1)
        if abs(self.zhi[-1] - self.zlo[-1]) < 1e-9:
            upper = upper[1:]
        loop = np.concatenate([lower, upper])
        # a flat run (e.g. the wetted bottom at z = 0) needs no interior rings
        keep = np.ones(len(loop), bool)
        flat = (np.abs(np.diff(loop[:, 1])) < 1e-12)
        keep[1:-1] = ~(flat[:-1] & flat[1:])
        loop = loop[keep]
        nt = self.n_theta
        th = np.linspace(0, 2 * np.pi, nt, endpoint=False)
        on_axis = loop[:, 0] == 0.0
        sizes = np.where(on_axis, 1, nt)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        verts = np.zeros((sizes.sum(), 3))
        for i, (rho, z) in enumerate(loop):
            if on_axis[i]:
                verts[starts[i]] = (0.0, 0.0, z)
            else:
                sl = slice(starts[i], starts[i] + nt)
                verts[sl, 0] = self.sx * rho * np.cos(th)
                verts[sl, 1] = self.sy * rho * np.sin(th)
                verts[sl, 2] = z
        k = np.arange(nt)
        k1 = (k + 1) % nt
        faces = []
        for i in range(len(loop) - 1):
            a, b = starts[i], starts[i + 1]
            if on_axis[i] and on_axis[i + 1]:
                continue
            if on_axis[i]:
                faces.append(np.stack([np.full(nt, a), b + k1, b + k], 1))
            elif on_axis[i + 1]:
                faces.append(np.stack([a + k, a + k1, np.full(nt, b)], 1))
            else:
                faces.append(np.stack([a + k, a + k1, b + k1], 1))
                faces.append(np.stack([a + k, b + k1, b + k], 1))
        v = verts @ _yaw_matrix(self.yaw_deg).T + np.array([self.center[0], self.center[1], 0.0])
        m = trimesh.Trimesh(v, np.concatenate(faces), process=False)
        if m.volume < 0:
            m.invert()
        return m

    def scaled(self, factor: float) -> "RevolvedBody":
        """The same body scaled by `factor` about the world origin (volume x factor^3)."""
        return RevolvedBody(self.rho * factor, self.zlo * factor, self.zhi * factor, self.sx, self.sy,
                            self.yaw_deg, (self.center[0] * factor, self.center[1] * factor), self.n_theta)

    def rotated(self, yaw_deg: float) -> "RevolvedBody":
        """The same body turned by `yaw_deg` about the world z axis."""
        c = _yaw_matrix(yaw_deg) @ np.array([self.center[0], self.center[1], 0.0])
        return RevolvedBody(self.rho, self.zlo, self.zhi, self.sx, self.sy, self.yaw_deg + yaw_deg,
                            (float(c[0]), float(c[1])), self.n_theta)


@dataclass
class Spheroid(Shape):
    """Spheroid with horizontal semi-axis `a`, vertical semi-axis `b` (mm), centre (x, y, z) mm."""

    a: float
    b: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    subdivisions: int = 5

    @property
    def volume_mm3(self) -> float:
        return 4.0 / 3.0 * math.pi * self.a ** 2 * self.b

    def contains(self, points):
        p = np.asarray(points, float) - np.asarray(self.center)
        return (p[:, 0] ** 2 + p[:, 1] ** 2) / self.a ** 2 + p[:, 2] ** 2 / self.b ** 2 <= 1.0

    def mesh(self):
        m = trimesh.creation.icosphere(subdivisions=self.subdivisions)
        m.apply_scale((self.a, self.a, self.b))
        m.apply_translation(self.center)
        return m

    def scaled(self, f):
        return Spheroid(self.a * f, self.b * f, tuple(np.asarray(self.center) * f), self.subdivisions)

    def rotated(self, yaw_deg):
        c = _yaw_matrix(yaw_deg) @ np.asarray(self.center, float)
        return Spheroid(self.a, self.b, tuple(c), self.subdivisions)


def Sphere(radius: float, center=(0.0, 0.0, 0.0)) -> Spheroid:
    """A sphere of `radius` mm."""
    return Spheroid(radius, radius, tuple(center))


@dataclass
class Union(Shape):
    """Disjoint bodies (e.g. a sessile drop and a detached jet droplet)."""

    bodies: list

    @property
    def volume_mm3(self):
        return float(sum(b.volume_mm3 for b in self.bodies))

    def contains(self, points):
        inside = np.zeros(len(points), bool)
        for b in self.bodies:
            inside |= b.contains(points)
        return inside

    def mesh(self):
        return trimesh.util.concatenate([b.mesh() for b in self.bodies])

    def scaled(self, f):
        return Union([b.scaled(f) for b in self.bodies])

    def rotated(self, yaw_deg):
        return Union([b.rotated(yaw_deg) for b in self.bodies])


@dataclass
class MeshShape(Shape):
    """A user mesh (e.g. a DNS interface), watertight, in mm."""

    tm: trimesh.Trimesh
    source: str = ""

    @property
    def volume_mm3(self):
        return float(abs(self.tm.volume))

    def contains(self, points):
        return self.tm.contains(np.asarray(points, float))

    def mesh(self):
        return self.tm

    def scaled(self, f):
        m = self.tm.copy()
        m.apply_scale(f)
        return MeshShape(m, self.source)

    def rotated(self, yaw_deg):
        m = self.tm.copy()
        T = np.eye(4)
        T[:3, :3] = _yaw_matrix(yaw_deg)
        m.apply_transform(T)
        return MeshShape(m, self.source)


def load_mesh(path: str | Path, scale_to_mm: float = 1.0, repair: bool = True) -> MeshShape:
    """Import an STL/PLY/OBJ mesh as a shape.

    A mesh that is not watertight is repaired (merge vertices, fill holes, fix winding) when
    `repair` is set; if it is still open, or `repair` is off, it is refused with a clear error:
    volume and inside tests are undefined for an open surface.
    """
    path = Path(path)
    if not path.exists():
        raise LabkitError(f"{path}: mesh file not found")
    try:
        m = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise LabkitError(f"{path}: cannot be read as a mesh ({exc})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise LabkitError(f"{path}: holds no triangles")
    if scale_to_mm != 1.0:
        m.apply_scale(scale_to_mm)
    if not m.is_watertight and repair:
        m.merge_vertices()
        trimesh.repair.fill_holes(m)
        trimesh.repair.fix_winding(m)
    if not m.is_watertight:
        raise LabkitError(f"{path}: mesh is not watertight ({len(m.faces)} faces, "
                          f"{'after' if repair else 'without'} repair); volume and inside tests need a closed surface")
    trimesh.repair.fix_normals(m)
    return MeshShape(m, str(path))


def load_mesh_series(paths: list[str | Path], scale_to_mm: float = 1.0) -> list[MeshShape]:
    """Import a mesh time series (one file per time step, in the order given)."""
    return [load_mesh(p, scale_to_mm) for p in paths]


def truncated_sphere(volume_mm3: float, contact_angle_deg: float, n: int = 160) -> RevolvedBody:
    """A sessile cap: the sphere of the given volume cut by z = 0 at the given contact angle.

    For contact angles above 90 deg the body bulges beyond its contact line (zlo > 0 there).
    """
    th = math.radians(contact_angle_deg)
    R = (3 * volume_mm3 / (math.pi * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2)) ** (1 / 3)
    c = -R * math.cos(th)  # centre height
    rc = R * math.sin(th)
    rmax = R if th > math.pi / 2 else rc
    # cluster samples towards the rim where the surface turns fastest
    u = np.sin(np.linspace(0, np.pi / 2, n))
    rho = rmax * u
    root = np.sqrt(np.clip(R ** 2 - rho ** 2, 0, None))
    zhi = c + root
    zlo = np.where(rho <= rc, 0.0, c - root)
    zlo[-1] = zhi[-1]
    return RevolvedBody(rho, zlo, zhi)


def spheroid_body(a: float, b: float, z_center: float, n: int = 160) -> RevolvedBody:
    """A spheroid as a RevolvedBody (so it blends with the other profiles)."""
    rho = a * np.sin(np.linspace(0, np.pi / 2, n))
    root = b * np.sqrt(np.clip(1 - (rho / a) ** 2, 0, None))
    return RevolvedBody(rho, z_center - root, z_center + root)
