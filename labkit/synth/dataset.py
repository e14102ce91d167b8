"""Labelled training datasets: rendered impact sequences + occupancy samples, in HDF5 shards.

A dataset is a folder:

    DATASET/manifest.json        config, seed, provenance, list of shards with their split
    DATASET/shard_00042.h5       one time step of one sequence, all its rotations

Each shard holds, for R rotations of one shape at S x S pixels:

    counts_C (R, S, S, 3) uint16   camera counts with the lateral glare-point LEDs (variant C)
    counts_E (R, S, S, 3) uint16   the same frame with the backlight only (variant E)
    mask     (R, S, S)   bool      silhouette from the renderer (the network's mask is recomputed
                                   from the image by labkit.recon.preprocess, as for real frames)
    points   (R, P, 3)   float32   occupancy sample points, world mm (of that rotation)
    labels   (R, P)      uint8     1 inside, from the shape's exact inside test
    grid     (R, G^3/8)  uint8     packed exact occupancy on a G^3 grid over the view (for 3D-IoU)
    attrs: case, U0_m_s, alpha_deg, t_s, time_index, rotations_deg, volume_mm3, split, camera JSON,
           view_scale, volume_world_mm3, augment (JSON: each rotation's drawn augmentation)

Augmentation (labkit.synth.augment, `DatasetConfig.augment`, recorded in the manifest): backlight
level and profile, blur, noise, bit depth (stored on the 12-bit reference scale with its own
quantisation), diffuse-backlight drops, substrate reflectance, mono cameras, and drop sizes D0.
With a D0 range the view follows the drop as labkit.recon.pipeline's scale-free view does (side
fov_mm x D0 / D0_ref, D0_ref = `DatasetConfig.D0_mm`): each shard stores its drop rendered and
sampled in the reference view, i.e. scaled by D0_ref / D0; `view_scale` = D0 / D0_ref converts
its points, grid and volume_mm3 (view mm) into world mm. The default (`Augment()`) changes nothing.

Sampling follows PIFu: surface points plus isotropic Gaussian noise (`sigmas`: 0.05 of the view's
half-width, 0.12 mm here), and 1/16 as many uniform points, balanced between inside and outside.
Several sigmas spread the surface points over several noise scales (the scales tried: see the
model card). The split is
by time step (every rotation of one time step in one split). Shards are written atomically, so
an interrupted build resumes by skipping the shards that exist.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np
import trimesh

from .. import __version__
from ..errors import ModelError
from ..fileutil import atomic_path, atomic_write_text
from . import augment as aug_mod
from .augment import Augment
from .impact import ImpactSequence, sequence_for
from .optics import Camera, RigOptics
from .render import render, sensor_counts, turned_mesh
from .substrates import material_name_for

SPLITS = ("train", "val", "test")

#: Samples per pixel of the training images (jittered 4 x 4 grid, refined where the samples disagree
#: and at the contact line): a contact-line glare point a fraction of a pixel wide is counted by its
#: area, not as a single-pixel spike, and the traced aperture's cone is sampled densely enough that
#: its noise does not make glare points of its own (BENCHMARKS.md, "Synthetic datasets", gives the
#: cost).
TRAIN_SPP = 16

#: The camera model of the training images (labkit.synth.render.APERTURES): thin-lens rays through
#: the lens's cone, which put the glare points of thin lamellae where an independent path tracer
#: puts them (BENCHMARKS.md, "Renderer against Mitsuba 3"); datasets from before record "overlap".
TRAIN_APERTURE = "traced"


@dataclass
class DatasetConfig:
    """What a dataset holds. Times in s, speeds in m/s, angles in deg, sizes in px and mm."""

    cases: list = field(default_factory=lambda: [
        {"case": "flat", "U0_m_s": 0.7, "alpha_deg": 0.0},
        {"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0},
        {"case": "PDMS", "U0_m_s": 0.7, "alpha_deg": 0.0},
        {"case": "flat", "U0_m_s": 0.5, "alpha_deg": 0.0},
        {"case": "PLA", "U0_m_s": 0.55, "alpha_deg": 0.0},
        {"case": "PDMS", "U0_m_s": 0.85, "alpha_deg": 0.0},
    ])
    t_min_s: float = -1.0e-3
    t_max_s: float = 12.0e-3
    time_steps: int = 40
    rotations: int = 36
    rotations_axisymmetric: int = 4
    size_px: int = 128
    fov_mm: float = 4.8
    z_bottom_mm: float = -0.3
    points: int = 4096
    sigmas: tuple = (0.05,)  # near-surface noise, fractions of the view's half-width
    grid: int = 64
    seed: int = 0
    blur_mm_per_mm: float = 0.044  # defocus blur radius per mm off focus: 10.6 mm pentagon at ~120 mm
    val_every: int = 10  # time step k is val if k % val_every == 7 and test if == 3
    D0_mm: float = 2.1  # the reference drop diameter: the view (fov_mm, z_bottom_mm) is for this D0
    augment: dict = field(default_factory=lambda: Augment().to_dict())  # see labkit.synth.augment
    spp: int = TRAIN_SPP  # samples per pixel of the renders (labkit.synth.render.render)
    aperture: str = TRAIN_APERTURE  # the renders' camera model (labkit.synth.render.APERTURES)

    def split_of(self, k: int) -> str:
        r = k % self.val_every
        return "test" if r == 3 else "val" if r == 7 else "train"

    def camera(self) -> Camera:
        px = self.fov_mm / self.size_px
        return Camera.square(self.size_px, self.fov_mm, self.z_bottom_mm, blur_px_per_mm=self.blur_mm_per_mm / px)

    def augmentation(self) -> Augment:
        return Augment.from_dict(self.augment, "dataset config augment")

    def jobs(self) -> list[dict]:
        """One job per shard; a drop-size augmentation draws each shard's D0 from the seed."""
        out = []
        times = np.linspace(self.t_min_s, self.t_max_s, self.time_steps)
        aug = self.augmentation()
        for ci, case in enumerate(self.cases):
            for k, t in enumerate(times):
                job = {"shard": len(out), "case_index": ci, **case, "t_s": float(t), "time_index": k,
                       "split": self.split_of(k)}
                if aug.D0_mm is not None and "D0_mm" not in case:
                    rng = np.random.default_rng(_seed_of(self.seed, f"D0:{ci}:{k}"))
                    job["D0_mm"] = aug.draw_D0(rng, self.D0_mm)
                out.append(job)
        return out


def _seed_of(seed: int, key) -> int:
    return int(hashlib.sha256(f"{seed}:{key}".encode()).hexdigest()[:8], 16)


CASE_KEYS = ("case", "U0_m_s", "alpha_deg", "aspect_eq", "aspect_spread", "D0_mm")


def sequence_of(job: dict) -> ImpactSequence:
    """The impact sequence of a dataset case (a job, a shard's attrs or a sample's meta), in world mm.

    A shard with its own D0_mm stores that drop scaled into the reference view (see `view_scale`).
    """
    extra = {k: float(job[k]) for k in ("aspect_eq", "aspect_spread", "D0_mm") if k in job}
    return sequence_for(job["case"], U0_m_s=float(job["U0_m_s"]), alpha_deg=float(job["alpha_deg"]), **extra)


def view_scale(job: dict, D0_ref_mm: float) -> float:
    """World mm per view mm of a shard: D0 / D0_ref (1 without a drop-size augmentation)."""
    return float(job["D0_mm"]) / D0_ref_mm if "D0_mm" in job else 1.0


def check_cases(cases: list) -> list:
    """Validate a list of case dicts (as in a cases YAML file); returns it with defaults filled in."""
    out = []
    for i, c in enumerate(cases):
        if not isinstance(c, dict) or "case" not in c:
            raise ModelError(f"case {i}: expected a mapping with at least 'case' (flat, PLA or PDMS), got {c!r}")
        unknown = set(c) - set(CASE_KEYS)
        if unknown:
            raise ModelError(f"case {i}: unknown keys {sorted(unknown)}; allowed: {', '.join(CASE_KEYS)}")
        c = {"U0_m_s": 0.7, "alpha_deg": 0.0, **c}
        try:
            sequence_of(c)
        except (TypeError, ValueError) as e:
            raise ModelError(f"case {i}: {e}") from None
        out.append(c)
    if not out:
        raise ModelError("no cases given")
    return out


def optics_for(seq: ImpactSequence, camera: Camera, lateral: bool = True) -> RigOptics:
    s = seq.substrate
    return RigOptics.paper(camera=camera, lateral=lateral, groove_pitch_mm=s.groove_pitch_mm,
                           groove_depth_mm=s.groove_depth_mm, alpha_deg=seq.alpha_deg,
                           substrate_material=material_name_for(s.name))


def grid_points(cfg: DatasetConfig) -> np.ndarray:
    """(G^3, 3) world mm cell centres of the IoU grid: x, y in +-fov/2, z over the view."""
    g = cfg.grid
    h = cfg.fov_mm / 2
    c = (np.arange(g) + 0.5) / g
    xs = -h + c * cfg.fov_mm
    zs = cfg.z_bottom_mm + c * cfg.fov_mm
    X, Y, Z = np.meshgrid(xs, xs, zs, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)


def sample_points(shape, rng: np.random.Generator, n: int, sigma_mm, lo: np.ndarray,
                  hi: np.ndarray, mesh=None) -> tuple[np.ndarray, np.ndarray]:
    """PIFu's sampling: surface + Gaussian noise, 1/16 uniform, balanced inside/outside.

    sigma_mm: one noise scale (mm) or several, spread evenly over the surface points. `mesh`: the
    shape's mesh if at hand.
    """
    mesh = shape.mesh() if mesh is None else mesh
    # from `rng` (trimesh's own default draws from the global state: datasets were not reproducible)
    surf = np.asarray(trimesh.sample.sample_surface(mesh, 4 * n, seed=rng)[0])
    sig = np.atleast_1d(np.asarray(sigma_mm, float))
    scale = sig[np.arange(len(surf)) % len(sig)][:, None]
    near = surf + rng.normal(0.0, 1.0, surf.shape) * scale
    uni = rng.uniform(lo, hi, size=(n // 4, 3))
    cand = np.concatenate([near, uni])
    inside = shape.contains(cand)
    ins, outs = cand[inside], cand[~inside]
    half = n // 2
    n_in = min(half, len(ins))
    n_out = n - n_in
    pick_in = rng.choice(len(ins), n_in, replace=False) if n_in else np.zeros(0, int)
    # keep the 1/16 uniform share among the outside points (most uniform points are outside)
    pick_out = rng.choice(len(outs), n_out, replace=len(outs) < n_out)
    pts = np.concatenate([ins[pick_in], outs[pick_out]]).astype(np.float32)
    lab = np.concatenate([np.ones(n_in, np.uint8), np.zeros(n_out, np.uint8)])
    perm = rng.permutation(len(pts))
    return pts[perm], lab[perm]


def build_shard(job: dict, cfg: DatasetConfig, out: Path) -> str:
    """Render and sample one shard; returns its file name. Written atomically."""
    name = f"shard_{job['shard']:05d}.h5"
    target = out / name
    if target.exists():
        return name
    seq = sequence_of(job)
    world = seq.shape_at(job["t_s"])
    scale = view_scale(job, cfg.D0_mm)
    # the view follows the drop: a drop of D0 in a view of fov x D0/D0_ref is the reference view's
    # image of the drop scaled by D0_ref/D0 (geometric optics has no length scale)
    base = world.scaled(1.0 / scale) if scale != 1.0 else world
    aug = cfg.augmentation()
    cam = cfg.camera()
    nrot = cfg.rotations if seq.substrate.grooved else cfg.rotations_axisymmetric
    angles = np.arange(nrot) * (360.0 / nrot)
    seed = _seed_of(cfg.seed, job["shard"])
    rng = np.random.default_rng(seed)
    S, P = cfg.size_px, cfg.points
    gpts = grid_points(cfg)
    h = cfg.fov_mm / 2
    lo = np.array([-h, -h, cfg.z_bottom_mm])
    hi = np.array([h, h, cfg.z_bottom_mm + cfg.fov_mm])
    arr = {
        "counts_C": np.zeros((nrot, S, S, 3), np.uint16), "counts_E": np.zeros((nrot, S, S, 3), np.uint16),
        "mask": np.zeros((nrot, S, S), bool), "points": np.zeros((nrot, P, 3), np.float32),
        "labels": np.zeros((nrot, P), np.uint8), "grid": np.zeros((nrot, cfg.grid ** 3 // 8), np.uint8),
    }
    drawn = []
    base_mesh, normals = base.mesh(), None
    for r, a in enumerate(angles):
        shape = base.rotated(float(a)) if a else base
        mesh, normals = turned_mesh(base_mesh, float(a), normals)  # one mesh and its normals, turned
        # rotating the grooves with the drop: the substrate's alpha turns too
        opt = optics_for(seq, cam, lateral=True)
        opt.alpha_deg = (seq.alpha_deg + a) % 180.0
        p = aug.draw(np.random.default_rng(_seed_of(seed, f"aug:{r}")))
        aug_mod.apply_optics(opt, p)
        ren = render(mesh, opt, spp=cfg.spp, noise=False, counts=False, seed=seed + r, aperture=cfg.aperture)
        rad = aug_mod.radiance_for(ren.radiance, p)
        opt.sensor = aug_mod.sensor_for(p)
        arr["counts_C"][r] = aug_mod.to_reference_counts(sensor_counts(rad, opt, noise=True, seed=seed + r),
                                                         opt.sensor)
        if p["mono"]:  # a mono camera's one plane holds every light
            rad_e = aug_mod.mono_radiance(rad)
        else:
            rad_e = rad.copy()
            rad_e[..., :2] = 0.0
        arr["counts_E"][r] = aug_mod.to_reference_counts(sensor_counts(rad_e, opt, noise=True, seed=seed + r + 1000),
                                                         opt.sensor)
        arr["mask"][r] = ren.mask
        pts, lab = sample_points(shape, rng, P, [f * h for f in cfg.sigmas], lo, hi, mesh)
        arr["points"][r], arr["labels"][r] = pts, lab
        arr["grid"][r] = np.packbits(shape.contains(gpts))
        drawn.append(p)
    with atomic_path(target) as tmp, h5py.File(tmp, "w") as f:
        for k, v in arr.items():
            f.create_dataset(k, data=v, compression="lzf" if v.dtype != np.float32 else None)
        meta = {**job, "rotations_deg": angles.tolist(), "volume_mm3": base.volume_mm3,
                "camera": asdict(cam), "We": seq.We, "Re": seq.Re, "seed": seed,
                # points, grid and volume_mm3 are in view mm; world mm = view mm x view_scale
                "view_scale": scale, "volume_world_mm3": world.volume_mm3, "augment": drawn}
        for k, v in meta.items():
            f.attrs[k] = json.dumps(v) if isinstance(v, (dict, list)) else v
    return name


def _worker(args):
    job, cfg_dict, out = args
    return job["shard"], build_shard(job, DatasetConfig(**cfg_dict), Path(out))


def build_dataset(out: str | Path, cfg: DatasetConfig, workers: int | None = None, progress=None,
                  part: tuple[int, int] | None = None) -> Path:
    """Build (or resume) a dataset in folder `out`. `progress(done, total)` is called per shard.

    `part=(k, n)` builds only the shards whose index is k mod n, so that n machines sharing the
    folder (same options) build disjoint parts; each shard is written under a temporary name and
    renamed, and training reads whichever shards exist. `progress` then counts that part only.
    """
    if part is not None:
        k, n = part
        if not (isinstance(k, int) and isinstance(n, int) and n >= 1 and 0 <= k < n):
            raise ValueError(f"part must be (k, n) with 0 <= k < n, got {part!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.json"
    cfg_dict = json.loads(json.dumps(asdict(cfg)))  # as the manifest stores it (tuples -> lists)
    if manifest.exists():
        old = load_manifest(out)
        if old["config"] != cfg_dict:
            raise ModelError(f"{manifest}: the folder holds a dataset with another configuration; "
                             "use a new folder or the same options to resume")
    jobs = cfg.jobs()
    _write_manifest(manifest, cfg_dict, jobs, out, started=time.time())
    mine = [j for j in jobs if part is None or j["shard"] % part[1] == part[0]]
    todo = [j for j in mine if not (out / f"shard_{j['shard']:05d}.h5").exists()]
    done = len(mine) - len(todo)
    total = len(mine)
    if progress:
        progress(done, total)
    workers = workers or min(os.cpu_count() or 1, 8)
    args = [(j, cfg_dict, str(out)) for j in todo]
    if workers > 1 and len(args) > 1:
        ctx = mp.get_context("fork")
        with ctx.Pool(workers) as pool:
            for _ in pool.imap_unordered(_worker, args):
                done += 1
                if progress:
                    progress(done, total)
    else:
        for a in args:
            _worker(a)
            done += 1
            if progress:
                progress(done, total)
    if all((out / f"shard_{j['shard']:05d}.h5").exists() for j in jobs):
        _write_manifest(manifest, cfg_dict, jobs, out, finished=time.time())
    return out


def _write_manifest(path: Path, cfg_dict, jobs, out: Path, **times) -> None:
    old = json.loads(path.read_text()) if path.exists() else {}
    data = {"format": "labkit-synth-dataset", "format_version": 1, "labkit_version": __version__,
            "config": cfg_dict, "shards": [{"file": f"shard_{j['shard']:05d}.h5", "split": j["split"],
                                            "case": j["case"], "t_s": j["t_s"]} for j in jobs],
            **{k: v for k, v in old.items() if k in ("started", "finished")}, **times}
    # atomic_path's temporary name is our own: with --part, several machines may rewrite the manifest at once
    atomic_write_text(path, json.dumps(data, indent=1))


def load_manifest(folder: str | Path) -> dict:
    p = Path(folder) / "manifest.json"
    if not p.exists():
        raise ModelError(f"{folder}: no manifest.json; not a labkit synthetic dataset")
    man = json.loads(p.read_text())
    man["config"].setdefault("sigmas", [0.05])  # datasets from before the two-scale sampling
    man["config"].setdefault("D0_mm", 2.1)  # datasets from before the augmentation options
    man["config"].setdefault("augment", Augment().to_dict())
    man["config"].setdefault("spp", 1)  # datasets from before the jittered samples
    man["config"].setdefault("aperture", "overlap")  # datasets from before the traced aperture
    return man


def crop_geometry(cfg_dict: dict) -> dict:
    """The view a dataset (and the model trained on it) uses: fov, bottom, size."""
    return {"fov_mm": cfg_dict["fov_mm"], "z_bottom_mm": cfg_dict["z_bottom_mm"], "size_px": cfg_dict["size_px"]}
