"""Fast PIFu inference: near-surface (narrow-band) evaluation, marching cubes, meshes in mm.

`extract(field, resolution)` evaluates an occupancy field on a coarse grid, then refines level by
level only where the surface can be: cells whose corners disagree about inside/outside, dilated
by one cell so that a surface passing between coarse samples is not lost. Elsewhere the finer
grid takes trilinear interpolation of the coarser one, which keeps every sign (and so marching
cubes' result) away from the band. Everything is array code: no per-cell Python loops, no dense
boundary slabs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from scipy import ndimage
from skimage import measure

from ..errors import ModelError
from .data import View
from .device import denormals_flushed, pick_device
from .model import PIFu
from .modelfile import validate_model_file

BUNDLED = Path(__file__).parent / "models"


@dataclass
class LoadedModel:
    net: PIFu
    view: View
    variant: str
    meta: dict
    path: Path
    sha256: str
    device: torch.device


def resolve_model(name: str | Path | None, variant: str = "C") -> Path:
    """A model path: an explicit file, 'bundled-C'/'bundled-E', or (None) the bundled one of `variant`.

    Only names are resolved here; what the file holds is checked by `load_model`.
    """
    if name is None or str(name).lower() in ("bundled", "bundled-c", "bundled-e"):
        v = variant if name is None or str(name).lower() == "bundled" else str(name)[-1].upper()
        p = BUNDLED / f"pifu_small_{v}.pt"
        if not p.exists():
            raise ModelError(f"the bundled {v} model is not installed ({p}); train one with 'labkit train'")
        return p
    p = Path(name)
    if not p.exists():
        raise ModelError(f"{p}: model file not found")
    return p


def load_model(name: str | Path | None = None, variant: str = "C", device: torch.device | None = None) -> LoadedModel:
    """Load a model file written by labkit.recon.train.save_model (a LoadedModel is passed through).

    The file is checked first (labkit.recon.modelfile.validate_model_file: regular file, size,
    archive checksums, weights-only load, format version, required fields, tensor shapes, finite
    weights); a fault is a one-line ModelError naming it.
    """
    if isinstance(name, LoadedModel):
        return name
    path = resolve_model(name, variant)
    device = device or pick_device()
    mf = validate_model_file(path)
    net = mf.net.to(device).eval()
    return LoadedModel(net, mf.view, mf.variant, mf.meta, path, mf.sha256, device)


def network_field(model: LoadedModel, net_input: np.ndarray, chunk: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Occupancy function of normalised points (n, 3) -> (n,) float32 for one image (C, S, S)."""
    dev = model.device
    # CPU: 8192 points a chunk keeps the MLP's activations (8192 x 256 float32 = 8 MB) in cache;
    # 65536 made every layer's concatenation and activation memory-bound
    # (benchmarks/bench_reconstruct_profile.py)
    chunk = chunk or (1 << 18 if dev.type == "cuda" else 1 << 13)
    with torch.no_grad(), denormals_flushed():
        img = torch.from_numpy(np.ascontiguousarray(net_input))[None].float().to(dev)
        feats = model.net.features(img)[-1]
        logit = model.net.turn_logit(img)

    def f(points: np.ndarray) -> np.ndarray:
        out = np.empty(len(points), np.float32)
        with torch.no_grad(), denormals_flushed():
            for s in range(0, len(points), chunk):
                p = torch.from_numpy(np.ascontiguousarray(points[s:s + chunk], np.float32)).to(dev)[None]
                out[s:s + chunk] = model.net.query_turned(feats, p, logit)[0].float().cpu().numpy()
        return out
    # canonical-turn models: the classifier's logit (> 0: shown in the canonical turn), else None
    f.turn_logit = None if logit is None else float(logit[0])
    return f


def silhouette_field(blue: np.ndarray, background: float, mask: np.ndarray,
                     substrate_row: float | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """What the camera saw, as a function of normalised points (n, 3) -> (n,) in [0, 1]: 1 inside the silhouette.

    Only x and z matter (orthographic camera along y). Inside the mask eroded by one pixel the value
    is 1 (glare points included), outside the mask dilated by one pixel 0, and in between the
    darkness 1 - blue/background, which crosses 0.5 at the 50 % contour; bilinear interpolation
    between pixel centres makes the edge subpixel. Rows at and below `substrate_row` (the view's
    z = 0, rows grow downwards) are 0: nothing lies below the substrate.
    """
    m = mask.astype(bool)
    dark = np.clip(1.0 - np.asarray(blue, np.float32) / max(float(background), 1e-6), 0.0, 1.0)
    soft = np.where(ndimage.binary_erosion(m, iterations=1), 1.0,
                    np.where(ndimage.binary_dilation(m, iterations=1), dark, 0.0)).astype(np.float32)
    if substrate_row is not None:
        soft[int(np.ceil(substrate_row)):] = 0.0
    S = soft.shape[0]
    padded = np.pad(soft, 1)

    def f(points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float32)
        u = (p[:, 0] + 1.0) * 0.5 * S - 0.5 + 1.0  # pixel-centre coordinates in the padded image
        v = (1.0 - p[:, 2]) * 0.5 * S - 0.5 + 1.0
        u = np.clip(u, 0.0, S + 1 - 1e-4)
        v = np.clip(v, 0.0, S + 1 - 1e-4)
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        du, dv = u - u0, v - v0
        u1, v1 = np.minimum(u0 + 1, S + 1), np.minimum(v0 + 1, S + 1)
        return ((1 - dv) * ((1 - du) * padded[v0, u0] + du * padded[v0, u1])
                + dv * ((1 - du) * padded[v1, u0] + du * padded[v1, u1])).astype(np.float32)
    return f


def carve_field(field: Callable, silhouette: Callable) -> Callable[[np.ndarray], np.ndarray]:
    """The occupancy cut to the silhouette's cylinder: min(network, silhouette) at every point.

    Under an orthographic camera no liquid can lie where the camera saw background, at any depth.
    """
    def f(points: np.ndarray) -> np.ndarray:
        return np.minimum(field(points), silhouette(points))
    return f


def _grid_coords(idx: np.ndarray, n: int) -> np.ndarray:
    """Normalised coordinates in [-1, 1] of integer grid indices (k, 3) on an (n+1)^3 grid."""
    return (idx.astype(np.float32) / n) * 2.0 - 1.0


@dataclass
class FieldResult:
    values: np.ndarray  # (R+1, R+1, R+1) occupancy on the final grid (x, y, z index order)
    queries: int  # network queries made
    resolution: int


def extract_dense(field: Callable, resolution: int) -> FieldResult:
    """Reference: query every point of the (R+1)^3 grid."""
    n = resolution
    ax = np.arange(n + 1)
    I, J, K = np.meshgrid(ax, ax, ax, indexing="ij")
    idx = np.stack([I.ravel(), J.ravel(), K.ravel()], 1)
    vals = field(_grid_coords(idx, n)).reshape(n + 1, n + 1, n + 1)
    return FieldResult(vals, idx.shape[0], n)


def _upsample(vals: np.ndarray) -> np.ndarray:
    t = torch.from_numpy(vals)[None, None]
    n = vals.shape[0] - 1
    return F.interpolate(t, size=(2 * n + 1,) * 3, mode="trilinear", align_corners=True)[0, 0].numpy()


def extract_narrow_band(field: Callable, resolution: int, coarse: int = 32, level: float = 0.5,
                        dilate: int = 1) -> FieldResult:
    """Coarse-to-fine evaluation near the surface (see module docstring).

    `resolution` must be `coarse` times a power of two.
    """
    steps = math.log2(resolution / coarse)
    if steps < 0 or steps != int(steps):
        raise ValueError(f"resolution {resolution} must be coarse ({coarse}) times a power of two")
    first = extract_dense(field, coarse)
    vals, queries, n = first.values, first.queries, coarse
    for _ in range(int(steps)):
        inside = vals > level
        # cells (n^3) whose 8 corners disagree
        cmin = np.ones((n, n, n), bool)
        cmax = np.zeros((n, n, n), bool)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    c = inside[dx:dx + n, dy:dy + n, dz:dz + n]
                    cmin &= c
                    cmax |= c
        band = cmax & ~cmin
        if dilate:
            band = ndimage.binary_dilation(band, iterations=dilate)
        fine = _upsample(vals)
        nf = 2 * n
        # fine points touching a band cell: each coarse cell covers fine indices 2i..2i+2
        sel = np.zeros((nf + 1,) * 3, bool)
        bi = np.argwhere(band)
        if len(bi):
            for dx in range(3):
                for dy in range(3):
                    for dz in range(3):
                        sel[2 * bi[:, 0] + dx, 2 * bi[:, 1] + dy, 2 * bi[:, 2] + dz] = True
        sel[::2, ::2, ::2] = False  # known from the coarser level
        idx = np.argwhere(sel)
        if len(idx):
            fine[idx[:, 0], idx[:, 1], idx[:, 2]] = field(_grid_coords(idx, nf))
        queries += len(idx)
        vals, n = fine, nf
    return FieldResult(vals, queries, n)


def mesh_from_field(res: FieldResult, view: View, level: float = 0.5) -> trimesh.Trimesh:
    """Marching cubes (scikit-image) -> watertight mesh in world mm."""
    padded = np.pad(res.values, 1, constant_values=0.0)
    if padded.max() <= level:
        return trimesh.Trimesh()
    verts, faces, _, _ = measure.marching_cubes(padded, level=level)
    verts = verts - 1.0
    norm = verts / res.resolution * 2.0 - 1.0
    mm = view.denormalise(norm)
    # process=False: merging near-duplicate vertices (mm-scale tolerance) breaks the closed surface
    m = trimesh.Trimesh(mm, faces[:, ::-1], process=False)
    if m.volume < 0:
        m.invert()
    return m


def occupancy_iou(res: FieldResult, view: View, truth_contains: Callable, stride: int = 2, level: float = 0.5) -> float:
    """3D-IoU between the reconstruction and a ground-truth inside test, voxel by voxel.

    Both are compared at voxel centres (every `stride`-th voxel of the R^3 grid along each axis);
    the reconstruction's value there is the trilinear interpolation of its 8 corner nodes. Grid
    nodes are not used because a layer of them lies exactly on the substrate plane z = 0 (for the
    usual views), where inside/outside is a matter of convention, and for a flat sessile drop that
    zero-thickness layer alone is ~5 % of the voxels.
    """
    n = res.resolution
    v = res.values
    s = slice(0, n, stride)
    centre = sum(v[dx:dx + n, dy:dy + n, dz:dz + n][s, s, s]
                 for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)) / 8.0
    ax = np.arange(0, n, stride) + 0.5
    I, J, K = np.meshgrid(ax, ax, ax, indexing="ij")
    pts = view.denormalise(np.stack([I.ravel(), J.ravel(), K.ravel()], 1) / n * 2.0 - 1.0)
    gt = truth_contains(pts)
    pr = centre.ravel() > level
    union = (gt | pr).sum()
    return float((gt & pr).sum() / union) if union else 1.0


def contours(mesh: trimesh.Trimesh) -> dict[str, np.ndarray]:
    """In-plane (y = 0: x-z) and out-of-plane (x = 0: y-z) sections of a mesh, as (k, 2) mm polylines."""
    out = {}
    for name, normal, keep in (("in_plane_xz", (0, 1, 0), (0, 2)), ("out_of_plane_yz", (1, 0, 0), (1, 2))):
        pts = np.zeros((0, 2))
        if len(mesh.faces):
            sec = mesh.section(plane_origin=(0, 0, 0), plane_normal=normal)
            if sec is not None:
                segs = sec.vertices[sec.vertex_nodes] if hasattr(sec, "vertex_nodes") else sec.vertices
                pts = np.asarray(segs).reshape(-1, 3)[:, list(keep)]
        out[name] = pts.astype(np.float32)
    return out
