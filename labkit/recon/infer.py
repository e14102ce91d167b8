"""Fast PIFu inference: near-surface (narrow-band) evaluation, marching cubes, meshes in mm.

`extract_narrow_band(field, resolution)` evaluates an occupancy field on a coarse grid, then
refines level by level only where the surface can be. Each finer grid starts as the trilinear
interpolation of the coarser one; the corners of its cells whose corners disagree about
inside/outside are evaluated, and then, until nothing changes, the still-interpolated corners of
every cell that a newly evaluated node turned into a crossing one (the closure: the band follows
the surface wherever the evaluated values lead it, so a sheet that first shows at a finer level
is traced along, not cut off at a fixed margin). Every cell that marching cubes sees crossing
has all 8 corners evaluated; away from the band the interpolated values keep their sign. On the
bundled models' frames this gives the dense evaluation's grid (benchmarks/bench_speed.py).
Everything is array code: no per-cell Python loops, no dense boundary slabs.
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
from .model import TURN_CERTAIN, PIFu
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
    """A model path: an explicit file, 'bundled-FAMILY' (a family's code or name:
    'bundled-C', 'bundled-glare-points', 'bundled-E', 'bundled-silhouette'), or (None, 'bundled')
    the bundled one of `variant`.

    Only names are resolved here; what the file holds is checked by `load_model`.
    """
    from . import families

    text = None if name is None else str(name)
    if text is None or text.lower() == "bundled" or (text.lower().startswith("bundled-") and not Path(text).exists()):
        v = families.get(variant if text is None or text.lower() == "bundled" else text[len("bundled-"):]).code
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
    # channels-last: the image filter's convolutions run 10-25 % faster on the CPU (same results to 1e-6)
    net = mf.net.to(device).eval().to(memory_format=torch.channels_last)
    return LoadedModel(net, mf.view, mf.variant, mf.meta, path, mf.sha256, device)


class NetworkField:
    """Occupancy of one image's drop at normalised points: callable, (n, 3) float -> (n,) float32 in [0, 1].

    The same function as `PIFu.query_turned` on the last stack's features, computed in a cheaper
    order (equal up to float rounding, ~1e-6):

    - every MLP layer sees the point's sampled features again (PIFu's skip concatenation), and
      that part of each layer is linear in the features, so it is applied once to the whole
      feature map (a 1x1 projection to the 449 channels of all four layers) and sampled from
      there: bilinear sampling commutes with a linear map. Per point only the depth term, the
      bias and the hidden-to-hidden products remain (41 k of the 70 k multiply-adds);
    - the two turns of a canonical-turn model, f(x, y, z) and f(x, -y, z), share that sample;
    - on a grid (`grid`, used by the extraction) a point and its depth mirror are the same
      canonical query seen from the two turns, so each distinct canonical point is evaluated
      once: a front-back symmetric set of points costs one network query per point, not two.

    `evaluations` counts the canonical network queries (MLP passes over one point) made so far.
    """

    nonnegative = True  # occupancies: a sigmoid, blended with weights p and 1 - p

    def __init__(self, model: LoadedModel, net_input: np.ndarray, chunk: int | None = None):
        self.device = dev = model.device
        net = model.net
        self.cfg = cfg = net.cfg
        # CPU: 8192 points a chunk keeps the MLP's activations (8192 x 256 float32 = 8 MB) in cache
        # (benchmarks/bench_reconstruct_profile.py)
        self.chunk = chunk or (1 << 18 if dev.type == "cuda" else 1 << 13)
        self.evaluations = 0
        with torch.inference_mode(), denormals_flushed():
            img = torch.from_numpy(np.ascontiguousarray(net_input))[None].float().to(dev)
            img = img.contiguous(memory_format=torch.channels_last)  # the filter's layout (load_model)
            feats = net.features(img)[-1]  # (1, C, h, w)
            logit = net.turn_logit(img)
            layers = net.mlp.layers
            C = feats.shape[1]
            widths = [layer.out_channels for layer in layers]
            ws, wz, bias, self.hidden = [], [], [], []
            code = net.global_code(feats.mean((2, 3)))[0] if net.global_code is not None else None
            for i, layer in enumerate(layers):
                W = layer.weight[:, :, 0].float()  # (out, in): [previous hidden (i > 0), features, depth, code]
                h = widths[i - 1] if i else 0
                Wf = W[:, h:]
                ws.append(Wf[:, :C])
                wz.append(Wf[:, C] * cfg.depth_scale)
                b = layer.bias.float().clone()
                if code is not None:
                    b += Wf[:, C + 1:] @ code
                bias.append(b)
                self.hidden.append(W[:, :h].t().contiguous() if i else None)  # (in, out)
            self.widths = widths
            self.splits = np.cumsum([0] + widths)
            # the feature part of every layer, applied to the whole map: (h * w, sum(widths)), pixel-major
            self.map_hw = tuple(feats.shape[2:])
            proj = torch.einsum("oc,chw->hwo", torch.cat(ws), feats[0]).reshape(-1, sum(widths))
            self.proj = torch.cat([proj, torch.cat(bias)[None], torch.cat(wz)[None]]).contiguous()
        # canonical-turn models: the classifier's logit (> 0: shown in the canonical turn), else None
        self.turn_logit = None if logit is None else float(logit[0])
        if logit is None:
            self.turns = ((1.0, 1.0),)
        else:
            p = float(torch.sigmoid(logit.float())[0])
            if p >= TURN_CERTAIN:
                self.turns = ((1.0, 1.0),)
            elif p <= 1 - TURN_CERTAIN:
                self.turns = ((1.0, -1.0),)
            else:  # the expectation over the two turns (PIFu.query_turned)
                self.turns = ((p, 1.0), (1.0 - p, -1.0))

    def _pre(self, points: torch.Tensor, sign: float) -> torch.Tensor:
        """Everything but the hidden-to-hidden products of every layer at (n, 3) points, the depth
        times `sign`: (n, sum(widths)) = sampled projected features + depth * w_depth + bias.

        Bilinear sampling of the projected map as F.grid_sample(align_corners=True, zero padding)
        does it, written as one weighted sum of map rows per point (embedding_bag): four pixels,
        and the bias and depth-weight rows stored after the map's (weights 1 and the depth).
        """
        H, W = self.map_hw
        ix = (points[:, 0] + 1) * (0.5 * (W - 1))
        iy = (1 - points[:, 2]) * (0.5 * (H - 1))
        x0, y0 = torch.floor(ix), torch.floor(iy)
        fx, fy = ix - x0, iy - y0
        idx, wts = [], []
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                xc, yc = x0 + dx, y0 + dy
                ok = (xc >= 0) & (xc <= W - 1) & (yc >= 0) & (yc <= H - 1)
                idx.append((yc.clamp(0, H - 1) * W + xc.clamp(0, W - 1)).long())
                wts.append(wx * wy * ok)
        n = len(points)
        idx += [torch.full((n,), H * W, dtype=torch.long), torch.full((n,), H * W + 1, dtype=torch.long)]
        wts += [torch.ones(n), points[:, 1] * sign]
        return F.embedding_bag(torch.stack(idx, 1), self.proj, per_sample_weights=torch.stack(wts, 1), mode="sum")

    def _mlp(self, pre: torch.Tensor) -> torch.Tensor:
        """Occupancy (n,) from `_pre`'s (n, sum(widths)) per-point part of every layer."""
        s = self.splits
        y = None
        for i in range(len(self.widths)):
            a = pre[:, s[i]:s[i + 1]]
            if i:
                a = torch.addmm(a, y, self.hidden[i])
            y = F.leaky_relu_(a) if i < len(self.widths) - 1 else torch.sigmoid(a)  # a is this pass's own
        return y[:, 0]

    def _outside(self, points: torch.Tensor) -> torch.Tensor:
        xz = points[:, [0, 2]]
        return ((xz >= -1) & (xz <= 1)).all(-1).float()

    def _canonical(self, points: np.ndarray, signs: tuple[float, ...]) -> list[np.ndarray]:
        """The canonical network at (n, 3) points, with depth times each of `signs`: one (n,) array each."""
        outs = [np.empty(len(points), np.float32) for _ in signs]
        with torch.inference_mode(), denormals_flushed():
            for s in range(0, len(points), self.chunk):
                p = torch.from_numpy(np.ascontiguousarray(points[s:s + self.chunk], np.float32)).to(self.device)
                keep = self._outside(p) if self.cfg.outside_zero else None
                for out, sign in zip(outs, signs):
                    occ = self._mlp(self._pre(p, sign))
                    if keep is not None:
                        occ = occ * keep
                    out[s:s + self.chunk] = occ.float().cpu().numpy()
        self.evaluations += len(points) * len(signs)
        return outs

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, np.float32)
        vals = self._canonical(points, tuple(sign for _, sign in self.turns))
        out = vals[0] * np.float32(self.turns[0][0]) if len(vals) > 1 else vals[0]
        for (w, _), v in zip(self.turns[1:], vals[1:]):
            out = out + np.float32(w) * v
        return out

    def grid(self, idx: np.ndarray, n: int) -> np.ndarray:
        """The occupancy at integer nodes `idx` (k, 3) of the (n+1)^3 grid over [-1, 1]^3: (k,) float32.

        With two turns, node (i, j, k) needs the canonical network at (i, j, k) and at its depth
        mirror (i, n - j, k); the distinct ones of both sets are evaluated once each.
        """
        if len(self.turns) == 1 or not len(idx):
            return self(_grid_coords(idx, n))
        idx = np.asarray(idx, np.int64)
        col = idx[:, 0] * (n + 1) + idx[:, 2]
        keys = np.concatenate([col * (n + 1) + idx[:, 1], col * (n + 1) + (n - idx[:, 1])])
        uniq, inv = np.unique(keys, return_inverse=True)
        nodes = np.stack([uniq // (n + 1) // (n + 1), uniq % (n + 1), uniq // (n + 1) % (n + 1)], 1)
        c = self._canonical(_grid_coords(nodes, n), (1.0,))[0]
        (p, _), (q, _) = self.turns
        m = len(idx)
        return (np.float32(p) * c[inv[:m]] + np.float32(q) * c[inv[m:]]).astype(np.float32)


def network_field(model: LoadedModel, net_input: np.ndarray, chunk: int | None = None) -> NetworkField:
    """Occupancy function of normalised points (n, 3) -> (n,) float32 for one image (C, S, S).

    See `NetworkField`; `turn_logit` is the canonical-turn classifier's logit (None without one).
    """
    return NetworkField(model, net_input, chunk)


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


class CarvedField:
    """min(field, silhouette) at every point: the occupancy cut to the silhouette's cylinder.

    A field that declares itself non-negative (`nonnegative`, as NetworkField does) is not asked
    about points where the silhouette is 0: the minimum there is 0 whatever it says. On a grid
    (`grid`) the field's own grid evaluation is used when it has one.
    """

    def __init__(self, field: Callable, silhouette: Callable):
        self.field, self.silhouette = field, silhouette
        self.nonnegative = bool(getattr(field, "nonnegative", False))
        self.turn_logit = getattr(field, "turn_logit", None)

    def _carve(self, points: np.ndarray, ask: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        sil = np.asarray(self.silhouette(points), np.float32)
        if not self.nonnegative:
            return np.minimum(ask(np.arange(len(sil))), sil)
        out = np.zeros(len(sil), np.float32)
        need = np.flatnonzero(sil > 0)
        if len(need):
            out[need] = np.minimum(ask(need), sil[need])
        return out

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self._carve(points, lambda sel: self.field(points[sel]))

    def grid(self, idx: np.ndarray, n: int) -> np.ndarray:
        """The carved occupancy at integer nodes `idx` (k, 3) of the (n+1)^3 grid (see NetworkField.grid)."""
        ask = getattr(self.field, "grid", None)
        if ask is None:
            return self(_grid_coords(idx, n))
        return self._carve(_grid_coords(idx, n), lambda sel: ask(idx[sel], n))

    @property
    def evaluations(self) -> int | None:
        return getattr(self.field, "evaluations", None)


def carve_field(field: Callable, silhouette: Callable) -> CarvedField:
    """The occupancy cut to the silhouette's cylinder: min(network, silhouette) at every point.

    Under an orthographic camera no liquid can lie where the camera saw background, at any depth.
    """
    return CarvedField(field, silhouette)


def _grid_coords(idx: np.ndarray, n: int) -> np.ndarray:
    """Normalised coordinates in [-1, 1] of integer grid indices (k, 3) on an (n+1)^3 grid."""
    return (idx.astype(np.float32) / n) * 2.0 - 1.0


@dataclass
class FieldResult:
    """Occupancy on the (R+1)^3 grid of an extraction (x, y, z index order), kept as the box of
    nodes that holds the surface: `box` (a, b, c) float32 covers nodes `origin` + [0, a) x [0, b)
    x [0, c), and every node outside it lies below the level (it reads 0 in `values`)."""

    box: np.ndarray
    queries: int  # network queries made
    resolution: int
    origin: tuple = (0, 0, 0)

    @property
    def values(self) -> np.ndarray:
        """The whole (R+1)^3 grid: the box, 0 elsewhere."""
        n = self.resolution + 1
        if self.box.shape == (n, n, n):
            return self.box
        out = np.zeros((n, n, n), np.float32)
        out[self.box_slices] = self.box
        return out

    @property
    def box_slices(self) -> tuple:
        """Where `box` lies in the whole grid."""
        return tuple(slice(o, o + s) for o, s in zip(self.origin, self.box.shape))


def _evaluate(field: Callable, idx: np.ndarray, n: int) -> np.ndarray:
    """`field` at integer nodes `idx` (k, 3) of the (n+1)^3 grid: its `grid` method when it has one."""
    on_grid = getattr(field, "grid", None)
    return on_grid(idx, n) if on_grid is not None else field(_grid_coords(idx, n))


def extract_dense(field: Callable, resolution: int) -> FieldResult:
    """Reference: query every point of the (R+1)^3 grid."""
    n = resolution
    ax = np.arange(n + 1)
    I, J, K = np.meshgrid(ax, ax, ax, indexing="ij")
    idx = np.stack([I.ravel(), J.ravel(), K.ravel()], 1)
    vals = _evaluate(field, idx, n).reshape(n + 1, n + 1, n + 1)
    return FieldResult(vals, idx.shape[0], n)


def _upsample(vals: np.ndarray) -> np.ndarray:
    """Trilinear upsampling of nodes (a, b, c) to the grid of half the spacing, (2a-1, 2b-1, 2c-1)."""
    t = torch.from_numpy(vals)[None, None]
    return F.interpolate(t, size=tuple(2 * d - 1 for d in vals.shape), mode="trilinear",
                         align_corners=True)[0, 0].numpy()


#: the 8 corners of a grid cell, as offsets from its lowest node
_CORNERS = np.array([(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], np.int64)


def _crossing_corners(inside: np.ndarray) -> np.ndarray:
    """Nodes (bool, same shape as `inside` (n+1)^3) that are corners of a cell whose 8 corners disagree.

    Only the bounding box of the inside nodes, one node wider, is scanned: no cell outside it can cross.
    """
    sel = np.zeros(inside.shape, bool)
    where = [np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    if not len(where[0]):
        return sel
    box = tuple(slice(max(int(w[0]) - 1, 0), min(int(w[-1]) + 2, inside.shape[ax])) for ax, w in enumerate(where))
    sub = inside[box]
    m = [d - 1 for d in sub.shape]
    if min(m) < 1:
        return sel
    cmin = np.ones(m, bool)
    cmax = np.zeros(m, bool)
    for dx, dy, dz in _CORNERS:
        c = sub[dx:dx + m[0], dy:dy + m[1], dz:dz + m[2]]
        cmin &= c
        cmax |= c
    cross = cmax & ~cmin
    out = sel[box]
    for dx, dy, dz in _CORNERS:
        out[dx:dx + m[0], dy:dy + m[1], dz:dz + m[2]] |= cross
    return sel


def _unique_nodes(idx: np.ndarray, n: int) -> np.ndarray:
    """Distinct rows of integer nodes (k, 3) of an (n+1)^3 grid, in (i, j, k) order."""
    key = np.unique((idx[:, 0] * (n + 1) + idx[:, 1]) * (n + 1) + idx[:, 2])
    return np.stack([key // (n + 1) // (n + 1), key // (n + 1) % (n + 1), key % (n + 1)], 1)


#: coarse nodes a refinement box grows by beyond the nodes the band needs
_BOX_MARGIN = 2


class _Pyramid:
    """The levels of a coarse-to-fine extraction, each finer level held only in a box.

    Level 0 is the dense coarse grid. A finer level keeps its values and `known` flags (evaluated
    rather than interpolated) in a box that covers every node of it that was evaluated or lies
    above the level; outside its box a level is exactly the trilinear upsampling of the level
    below, which `box` recomputes on demand, so no level is ever built whole.
    """

    def __init__(self, coarse: np.ndarray, n: int):
        self.levels = [(n, np.zeros(3, np.int64), coarse, np.ones(coarse.shape, bool))]

    def box(self, lv: int, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values and known flags of level `lv` on nodes lo..hi (inclusive, (3,) each)."""
        n, o, vals, known = self.levels[lv]
        shape = tuple(hi - lo + 1)
        if (o <= lo).all() and (hi < o + np.asarray(vals.shape)).all():  # wholly inside the stored box
            sl = tuple(slice(a - b, c - b + 1) for a, b, c in zip(lo, o, hi))
            return vals[sl].copy(), known[sl].copy()
        if lv == 0:
            raise ValueError("nodes outside the coarse grid")
        clo, chi = lo // 2, -(-hi // 2)
        cv, ck = self.box(lv - 1, clo, chi)
        out = _upsample(np.ascontiguousarray(cv))
        kn = np.zeros(out.shape, bool)
        kn[::2, ::2, ::2] = ck
        crop = tuple(slice(a - 2 * c, a - 2 * c + s) for a, c, s in zip(lo, clo, shape))
        out, kn = np.ascontiguousarray(out[crop]), np.ascontiguousarray(kn[crop])
        # the stored box where it overlaps
        a = np.maximum(lo, o)
        b = np.minimum(hi, o + np.asarray(vals.shape) - 1)
        if (a <= b).all():
            dst = tuple(slice(x - y, z - y + 1) for x, y, z in zip(a, lo, b))
            src = tuple(slice(x - y, z - y + 1) for x, y, z in zip(a, o, b))
            out[dst], kn[dst] = vals[src], known[src]
        return out, kn


def _above_box(vals: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Index range (lo, hi inclusive, (3,) each) of the nodes of `vals` above `level`; None if none."""
    above = vals > level
    lo, hi = [], []
    for ax in range(3):
        w = np.flatnonzero(above.any(axis=tuple(a for a in range(3) if a != ax)))
        if not len(w):
            return None
        lo.append(int(w[0]))
        hi.append(int(w[-1]))
    return np.asarray(lo, np.int64), np.asarray(hi, np.int64)


def extract_narrow_band(field: Callable, resolution: int, coarse: int = 32, level: float = 0.5,
                        dilate: int = 0) -> FieldResult:
    """Coarse-to-fine evaluation near the surface (see module docstring).

    `resolution` must be `coarse` times a power of two. `dilate` widens each level's first
    selection of nodes by that many nodes (0: the corners of the crossing cells, then the closure).

    Each finer level is worked on in the box of the coarser level's nodes above `level`, a few
    nodes wider (grown when the band's closure reaches its side): outside that box every node is
    an interpolation of nodes below the level, so no cell there crosses, and the nodes evaluated,
    their values and every node's side are the same as over the whole grid.
    """
    steps = math.log2(resolution / coarse)
    if steps < 0 or steps != int(steps):
        raise ValueError(f"resolution {resolution} must be coarse ({coarse}) times a power of two")
    first = extract_dense(field, coarse)
    queries, n = first.queries, coarse
    pyr = _Pyramid(first.box, n)
    margin = _BOX_MARGIN + (dilate + 1) // 2
    for lv in range(1, int(steps) + 1):
        _, o_prev, prev, _ = pyr.levels[lv - 1]
        nf = 2 * n
        where = _above_box(prev, level)
        if where is None:  # nothing above the level: no cell crosses at any finer level
            n = resolution
            return FieldResult(np.zeros((1, 1, 1), np.float32), queries, n)
        lo = np.maximum(2 * (where[0] + o_prev - margin), 0)
        hi = np.minimum(2 * (where[1] + o_prev + margin), nf)
        pyr.levels.append((nf, lo, np.zeros((0, 0, 0), np.float32), np.zeros((0, 0, 0), bool)))
        fine, kf = pyr.box(lv, lo, hi)
        o = lo
        inside = fine > level
        sel = _crossing_corners(inside)
        if dilate:
            sel = ndimage.binary_dilation(sel, iterations=dilate)
        idx = np.argwhere(sel & ~kf) + o
        while len(idx):
            at = tuple((idx - o).T)
            new = _evaluate(field, idx, nf)
            queries += len(idx)
            now = new > level
            flipped = idx[now != inside[at]]
            fine[at], kf[at], inside[at] = new, True, now
            if not len(flipped):
                break
            # the closure: cells touching a node whose side changed may cross now; their corners
            # that are still interpolated are evaluated next
            cells = (flipped[:, None, :] - _CORNERS[None]).reshape(-1, 3)
            cells = _unique_nodes(cells[((cells >= 0) & (cells < nf)).all(1)], nf)
            corner = cells[:, None, :] + _CORNERS[None]  # (m, 8, 3)
            flat = corner.reshape(-1, 3)
            top = o + np.asarray(fine.shape) - 1
            if (flat.min(0) < o).any() or (flat.max(0) > top).any():  # the band leaves the box: grow it
                pyr.levels[lv] = (nf, o, fine, kf)
                lo = np.maximum(np.minimum(o, flat.min(0) - 2 * margin), 0)
                hi = np.minimum(np.maximum(top, flat.max(0) + 2 * margin), nf)
                fine, kf = pyr.box(lv, lo, hi)
                o = lo
                inside = fine > level
            loc = corner - o
            ci = inside[loc[..., 0], loc[..., 1], loc[..., 2]]
            cand = corner[ci.any(1) & ~ci.all(1)].reshape(-1, 3)
            cand = cand[~kf[tuple((cand - o).T)]]
            idx = _unique_nodes(cand, nf) if len(cand) else cand
        pyr.levels[lv] = (nf, o, fine, kf)
        n = nf
    _, o, vals, _ = pyr.levels[-1]
    return FieldResult(vals, queries, n, tuple(int(v) for v in o))


def mesh_from_field(res: FieldResult, view: View, level: float = 0.5) -> trimesh.Trimesh:
    """Marching cubes (scikit-image) -> watertight mesh in world mm.

    The grid is closed with a layer of 0 on every side, and only the box around its nodes at or
    above `level`, one node wider, is given to marching cubes: no cell outside it has corners on
    both sides, so the mesh is the whole grid's. (Every corner of a crossing cell lies in the
    result's `box`: outside it the nodes read 0.)
    """
    v, origin = res.box, np.asarray(res.origin)
    if not v.size or v.max() <= level:
        return trimesh.Trimesh()
    above = v >= level
    lo, hi = [], []
    for ax in range(3):
        w = np.flatnonzero(above.any(axis=tuple(a for a in range(3) if a != ax)))
        lo.append(int(w[0]) - 1)  # one node wider; outside the box (and the grid) the nodes are 0
        hi.append(int(w[-1]) + 2)
    box = tuple(slice(max(a, 0), min(b, d)) for a, b, d in zip(lo, hi, v.shape))
    pad = [(max(a, 0) - a, b - min(b, d)) for a, b, d in zip(lo, hi, v.shape)]
    sub = np.pad(v[box], pad, constant_values=0.0)
    lo = np.asarray(lo) + origin
    verts, faces, _, _ = measure.marching_cubes(sub, level=level)
    verts = verts + np.asarray(lo, verts.dtype)
    norm = verts / res.resolution * 2.0 - 1.0
    mm = view.denormalise(norm)
    # process=False: merging near-duplicate vertices (mm-scale tolerance) breaks the closed surface
    m = trimesh.Trimesh(mm, faces[:, ::-1], process=False)
    if _signed_volume(m.vertices, m.faces) < 0:
        m.invert()
    return m


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed triangle mesh (vertex units cubed), positive for outward faces:
    the sum of the signed tetrahedra from the origin (divergence theorem)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.stack([b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1], b[:, 2] * c[:, 0] - b[:, 0] * c[:, 2],
                      b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0]], 1)
    return float(np.einsum("ij,ij->", a, cross)) / 6.0


def mesh_volume(mesh: trimesh.Trimesh) -> float:
    """Volume of a closed mesh (mm^3 for labkit's meshes; 0 for an empty one), as trimesh's
    `volume` gives it without its mass properties (inertia and all), which cost a frame 5-10 ms."""
    return abs(_signed_volume(np.asarray(mesh.vertices), np.asarray(mesh.faces))) if len(mesh.faces) else 0.0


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
