"""Train PIFu on a synthetic dataset: the paper's schedule, checkpoints, resume, logs, plots.

Defaults follow the paper: RMSprop, lr 1e-3, x0.1 after epochs 4 and 6, 8 epochs, batch 12.
Every `checkpoint_minutes` (and at each epoch end) the whole state (model, optimiser, epoch,
position in the epoch's permutation, RNG, log) is saved atomically to OUT/checkpoint.pt, so an
interrupted run resumes where it stopped. Each epoch's loss and 3D-IoU (train and val) go to
OUT/train_log.h5 and OUT/training.png. The result is OUT/model.pt (see `save_model`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np
import torch

from .. import __version__
from ..errors import ModelError
from ..fileutil import atomic_path, file_sha256
from ..synth.optics import Sensor
from .data import SplitData, View, load_split
from .device import flush_denormals, pick_device  # noqa: F401  (pick_device: also used by turn)
from .model import PIFu, PIFuConfig, count_parameters
from .preprocess import E_INPUTS, blank_glare_points


@dataclass
class TrainConfig:
    variant: str = "C"
    size: str = "small"  # "small" (bundled) or "full" (the paper's network)
    epochs: int = 8
    milestones: list = field(default_factory=lambda: [4, 6])
    lr: float = 1e-3
    batch: int = 12
    points_per_sample: int = 2048
    feature_stride: int = 2  # small network only: 2 (the bundled models) or 4 as in PIFu
    hg_depth: int = 2  # small network only: levels of each hourglass (PIFu's 2)
    global_channels: int = 0  # small network only: image-wide code appended to each query (model.PIFuConfig)
    turn_weight: float = 0.0  # > 0: also fit the footprint axis from the global code (footprint_axes), this weight
    canonical_turn: bool = False  # targets in one canonical turn + a turn classifier (model.PIFuConfig)
    turn_cls_weight: float = 0.1  # weight of the classifier's cross-entropy in the loss
    turn_min_axis: float = 0.02  # |e sin 2 theta| below this: the turn does not matter (no mirror, no label)
    rotation_stride: int = 1  # train on every n-th view of a time step
    turn_views: bool = False  # start that stride at view (time index mod n): every angle seen
    glare_gain: float = 1.0  # C only: scale of the glare channels (preprocess.network_input)
    glare_dilate_px: int = 0  # C only: grow each glare point by a disk of this radius, px
    # E only: "silhouette" (the paper's E: the contour alone) or "backlight" (masked blue + mask)
    e_input: str = "silhouette"
    seed: int = 0
    eval_samples: int = 48
    eval_grid_stride: int = 2  # IoU on every 2nd cell of the stored 64^3 grid (32^3)
    checkpoint_minutes: float = 5.0
    max_minutes: float | None = None  # stop (resumable) after this long
    threads: int | None = None
    init: str | None = None  # a model file whose weights the run starts from (same network), else random


def footprint_axes(grid_packed: np.ndarray, g: int, chunk: int = 256) -> np.ndarray:
    """Auxiliary targets: the principal axis of each drop's footprint in the camera frame.

    grid_packed: (N, g^3/8) packed exact occupancy on the g^3 grid (axes x, y = depth, z).
    Returns (N, 2) float32: e * (cos 2 theta, sin 2 theta), theta the angle of the long axis of the
    shape's projection onto the substrate plane from the image's x axis, e = (l1 - l2) / (l1 + l2)
    from its second moments (0 for a round footprint). The sign of sin 2 theta is which way the drop
    is turned, the one thing the views at +phi and -phi do not share.
    """
    c = np.arange(g) - (g - 1) / 2
    out = np.zeros((len(grid_packed), 2), np.float32)
    for s in range(0, len(grid_packed), chunk):
        occ = np.unpackbits(grid_packed[s:s + chunk], axis=1)[:, :g ** 3].reshape(-1, g, g, g)
        foot = occ.any(3).astype(np.float64)  # (n, x, y)
        w = foot.sum((1, 2)) + 1e-9
        mx = (foot * c[:, None]).sum((1, 2)) / w
        my = (foot * c[None, :]).sum((1, 2)) / w
        dx, dy = c[None, :, None] - mx[:, None, None], c[None, None, :] - my[:, None, None]
        ixx, iyy, ixy = ((foot * dx * dx).sum((1, 2)) / w, (foot * dy * dy).sum((1, 2)) / w,
                         (foot * dx * dy).sum((1, 2)) / w)
        tr = ixx + iyy + 1e-9
        out[s:s + chunk, 0] = (ixx - iyy) / tr  # e cos 2 theta
        out[s:s + chunk, 1] = 2 * ixy / tr  # e sin 2 theta
    return out


def _grid_subset(cfg_dataset: dict, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices into the packed G^3 grid at the given stride, and their normalised points."""
    from ..synth.dataset import DatasetConfig, grid_points

    dc = DatasetConfig(**cfg_dataset)
    g = dc.grid
    ii = np.arange(0, g, stride)
    I, J, K = np.meshgrid(ii, ii, ii, indexing="ij")
    flat = (I * g * g + J * g + K).ravel()
    return flat, grid_points(dc)[flat]


@torch.no_grad()
def evaluate_iou(model: PIFu, data: SplitData, view: View, grid_idx: np.ndarray, grid_pts_mm: np.ndarray,
                 device: torch.device, samples: int, seed: int = 0, batch: int = 4, blank_glare: bool = False) -> float:
    """Mean 3D-IoU (occupancy > 0.5) over `samples` samples of a split, on the sub-grid.

    blank_glare: zero a C input's red and green channels (the lateral LEDs' glare points) first; a
    C model whose IoU does not drop then is not using the glare points.
    """
    model.eval()
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(data), min(samples, len(data)), replace=False)
    pts = torch.from_numpy(view.normalise(grid_pts_mm)).to(device)
    ious = []
    for k in range(0, len(pick), batch):
        idx = pick[k:k + batch]
        img = torch.from_numpy(data.inputs[idx].astype(np.float32)).to(device)
        if blank_glare:
            blank_glare_points(img, "lateral")
        feats = model.features(img)[-1]
        logit = model.turn_logit(img)  # canonical-turn models mirror the views they judge turned
        occ = []
        for s in range(0, len(pts), 65536):
            occ.append(model.query_turned(feats, pts[s:s + 65536].expand(len(idx), -1, -1), logit))
        pred = (torch.cat(occ, 1) > 0.5).cpu().numpy()
        for j, i in enumerate(idx):
            gt = np.unpackbits(data.grid[i])[grid_idx].astype(bool)
            union = (pred[j] | gt).sum()
            ious.append((pred[j] & gt).sum() / union if union else 1.0)
    model.train()
    return float(np.mean(ious))


def _atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _glare(cfg: TrainConfig) -> dict:
    """The input options a run trains with (preprocess.network_input): for C its glare options
    (none left at their defaults), for E which input it sees (always written down)."""
    if cfg.variant == "E":
        if cfg.e_input not in E_INPUTS:
            raise ModelError(f"e_input {cfg.e_input!r} is not one of {', '.join(E_INPUTS)}")
        return {"e_input": cfg.e_input}
    if cfg.glare_gain == 1.0 and cfg.glare_dilate_px == 0:
        return {}
    return {"glare_gain": float(cfg.glare_gain), "glare_dilate_px": int(cfg.glare_dilate_px)}


def save_model(model: PIFu, path: Path, view: View, train_cfg: TrainConfig, manifest: dict,
               history: list, extra: dict | None = None) -> str:
    """Write a self-contained model file; returns its SHA-256.

    It holds the network config and weights (float32), the view (crop) the model expects, the
    preprocessing it was trained with (sensor crosstalk, dark level, gain), and provenance.
    """
    sensor = Sensor()
    obj = {
        "format": "labkit-pifu", "format_version": 1, "labkit_version": __version__,
        "config": model.cfg.to_dict(), "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "view": view.to_dict(), "variant": model.cfg.variant,
        "preprocess": {"crosstalk": np.asarray(sensor.crosstalk).tolist(), "dark_counts": sensor.dark_counts,
                       "gain": sensor.full_scale, "bits": sensor.bits, **_glare(train_cfg)},
        "train_config": asdict(train_cfg), "dataset_config": manifest["config"], "history": history,
        **(extra or {}),
    }
    _atomic_torch_save(obj, path)
    return file_sha256(path)


def _plot(history: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    ax[0].plot(ep, [h["loss"] for h in history], "o-")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("MSE loss")
    ax[0].set_yscale("log")
    ax[1].plot(ep, [h["iou_train"] for h in history], "o-", label="train")
    ax[1].plot(ep, [h["iou_val"] for h in history], "s-", label="val")
    if any("iou_val_no_glare" in h for h in history):
        ax[1].plot(ep, [h.get("iou_val_no_glare", np.nan) for h in history], "s--", label="val, glare points blanked")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("3D-IoU")
    ax[1].legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _write_log(history: list, path: Path) -> None:
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for key in dict.fromkeys(k for h in history for k in h):  # a resumed run may add keys
            f.create_dataset(key, data=np.array([h.get(key, np.nan) for h in history], float))


def _init_turn_channels(path: str) -> list | None:
    """The input channels the turn classifier of model file `path` reads (None: all of them).

    A run started from a model file keeps them, so the classifier it carries over (one refitted on
    the glare channels by `labkit train-turn`, say) goes on deciding the turn from the first epoch;
    a fresh classifier would mirror about half the elongated views until it has learnt again, and
    the validation IoU would show that rather than the occupancy network.
    """
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ModelError(f"--init {path}: not a labkit model file ({str(exc).splitlines()[0]})") from None
    return (saved.get("config") or {}).get("turn_channels") if isinstance(saved, dict) else None


def _init_weights(model: PIFu, path: str, log) -> str:
    """Load the occupancy network of model file `path` into `model`, whose network must be the
    same; returns the file's sha256. The turn classifier comes along where it reads the same
    channels; one refitted on other channels (`labkit train-turn --channels`) is left to train
    from scratch."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        sd = saved["state_dict"]
    except Exception as exc:
        raise ModelError(f"--init {path}: not a labkit model file ({str(exc).splitlines()[0]})") from None
    mine = model.cfg.to_dict()
    theirs = saved.get("config", {})
    diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k) and k != "turn_channels")
    if diff:
        raise ModelError(f"--init {path}: its network differs from this run's in {', '.join(diff)}")
    if mine.get("turn_channels") != theirs.get("turn_channels"):
        sd = {k: v for k, v in sd.items() if not k.startswith("turn_classifier.")}
        log(f"  {path}: its turn classifier reads other channels; this run's starts from scratch")
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if unexpected or any(not k.startswith("turn_classifier.") for k in missing):
        raise ModelError(f"--init {path}: its weights do not fit this network "
                         f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    sha = file_sha256(path)
    log(f"  weights initialised from {path} (sha256 {sha[:12]})")
    return sha


def train(dataset: str | Path, out: str | Path, cfg: TrainConfig, resume: bool = False, log=print) -> Path:
    """Train a model on `dataset`, writing checkpoints and logs to `out`; returns OUT/model.pt."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise ModelError(f"{ckpt_path} exists: pass --resume to continue that run, or choose a new --out")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    flush_denormals()
    device = pick_device()
    torch.manual_seed(cfg.seed)
    log(f"loading {dataset} (variant {cfg.variant}) ...")
    t_load = time.time()
    if cfg.variant != "C" and _glare(replace(cfg, variant="C", e_input="silhouette")):
        raise ModelError("glare options (--glare-gain, --glare-dilate) are for variant C only")
    glare = _glare(cfg)
    if cfg.turn_weight > 0 and not cfg.global_channels:
        raise ModelError("--turn-weight needs --global-channels > 0 (the turn is read from the global code)")
    train_data, view, manifest = load_split(dataset, "train", cfg.variant, rotation_stride=cfg.rotation_stride,
                                            turn_views=cfg.turn_views, glare=glare)
    val_data, _, _ = load_split(dataset, "val", cfg.variant, glare=glare)
    log(f"  {len(train_data)} train / {len(val_data)} val samples in {time.time() - t_load:.0f} s")
    net_cfg = PIFuConfig.small(cfg.variant, in_channels=train_data.inputs.shape[1], feature_stride=cfg.feature_stride, hg_depth=cfg.hg_depth,
                               global_channels=cfg.global_channels, turn_head=cfg.turn_weight > 0,
                               canonical_turn=cfg.canonical_turn) if cfg.size == "small" else PIFuConfig(
        in_channels=train_data.inputs.shape[1], variant=cfg.variant, canonical_turn=cfg.canonical_turn)
    if cfg.init:
        net_cfg = replace(net_cfg, turn_channels=_init_turn_channels(cfg.init))
    model = PIFu(net_cfg).to(device)
    init_sha = _init_weights(model, cfg.init, log) if cfg.init and not (resume and ckpt_path.exists()) else None
    opt = torch.optim.RMSprop(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=cfg.milestones, gamma=0.1)
    state = {"epoch": 0, "pos": 0, "perm": None, "history": [], "elapsed_s": 0.0, "init_sha256": init_sha}
    if resume and ckpt_path.exists():
        try:  # plain data only: a checkpoint cannot run code on load
            ck = torch.load(ckpt_path, map_location=device, weights_only=True)
        except Exception as exc:
            raise ModelError(f"{ckpt_path}: cannot resume from this checkpoint ({str(exc).splitlines()[0]}); "
                             "delete it to start over") from None
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        state = ck["state"]
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed at epoch {state['epoch'] + 1}, sample {state['pos']} of {len(train_data)}")
    log(f"model: {cfg.size} ({count_parameters(model) / 1e6:.2f} M parameters) on {device}")
    grid_idx, grid_pts = _grid_subset(manifest["config"], cfg.eval_grid_stride)
    rng = np.random.default_rng(cfg.seed + 1000 * state["epoch"] + state["pos"])
    t_start = time.time()
    last_ckpt = time.time()

    def checkpoint():
        state["elapsed_s"] += time.time() - checkpoint.t0
        checkpoint.t0 = time.time()
        _atomic_torch_save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                            "state": state, "torch_rng": torch.get_rng_state(), "train_config": asdict(cfg)},
                           ckpt_path)
    checkpoint.t0 = time.time()

    P = cfg.points_per_sample
    n_avail = train_data.points.shape[1]
    if not 0 < P <= n_avail:
        raise ModelError(f"points_per_sample {P}: {dataset} holds {n_avail} occupancy samples per image; "
                         f"use {n_avail} or fewer (or build the dataset with more points)")
    axes = (footprint_axes(train_data.grid, manifest["config"]["grid"])
            if cfg.turn_weight > 0 or cfg.canonical_turn else None)
    turn_targets = torch.from_numpy(axes) if cfg.turn_weight > 0 else None
    if cfg.canonical_turn:
        # e sin 2 theta < 0: this view shows the drop turned the other way; train on its depth mirror
        # and teach the classifier the turn (only where the footprint is elongated enough to matter).
        turn_s = axes[:, 1]
        flip_all = torch.from_numpy(np.where(turn_s < -cfg.turn_min_axis, -1.0, 1.0).astype(np.float32))
        cls_all = torch.from_numpy((turn_s > 0).astype(np.float32))
        cls_mask_all = torch.from_numpy((np.abs(turn_s) > cfg.turn_min_axis).astype(np.float32))
        log(f"  canonical turn: {int((flip_all < 0).sum())} of {len(turn_s)} training views mirrored in depth, "
            f"{int(cls_mask_all.sum())} labelled for the turn classifier")
    while state["epoch"] < cfg.epochs:
        if state["perm"] is None:
            state["perm"] = np.random.default_rng(cfg.seed + state["epoch"]).permutation(len(train_data)).tolist()
            state["pos"] = 0
            state["loss_sum"], state["loss_n"] = 0.0, 0
        perm = state["perm"]
        t_epoch = time.time()
        while state["pos"] < len(perm):
            idx = np.array(perm[state["pos"]:state["pos"] + cfg.batch])
            sub = rng.choice(n_avail, P, replace=False)
            img = torch.from_numpy(train_data.inputs[idx].astype(np.float32)).to(device)
            pts = torch.from_numpy(train_data.points[idx][:, sub]).to(device)
            lab = torch.from_numpy(train_data.labels[idx][:, sub].astype(np.float32)).to(device)
            if cfg.canonical_turn:
                pts = pts.clone()
                pts[..., 1] *= flip_all[idx].to(device)[:, None]
            if turn_targets is None:
                preds = model(img, pts, all_stacks=True)
                loss = torch.stack([((p - lab) ** 2).mean() for p in preds]).mean()
            else:
                feats = model.features(img)
                loss = torch.stack([((model.query(f, pts) - lab) ** 2).mean() for f in feats]).mean()
                tgt = turn_targets[idx].to(device)
                loss = loss + cfg.turn_weight * torch.stack([((model.turn(f) - tgt) ** 2).mean() for f in feats]).mean()
            if cfg.canonical_turn:
                w = cls_mask_all[idx].to(device)
                if w.sum() > 0:
                    bce = torch.nn.functional.binary_cross_entropy_with_logits(
                        model.turn_logit(img), cls_all[idx].to(device), weight=w, reduction="sum") / w.sum()
                    loss = loss + cfg.turn_cls_weight * bce
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            state["pos"] += len(idx)
            state["loss_sum"] += loss.item() * len(idx)
            state["loss_n"] += len(idx)
            done = state["pos"] / len(perm)
            rate = (time.time() - t_epoch) / max(done, 1e-9)
            if state["pos"] // cfg.batch % 20 == 0:
                log(f"epoch {state['epoch'] + 1}/{cfg.epochs} {100 * done:5.1f}% loss {state['loss_sum'] / state['loss_n']:.4f}"
                    f" lr {opt.param_groups[0]['lr']:.0e} epoch ETA {rate * (1 - done) / 60:.1f} min")
            if time.time() - last_ckpt > 60 * cfg.checkpoint_minutes:
                checkpoint()
                last_ckpt = time.time()
            if cfg.max_minutes and time.time() - t_start > 60 * cfg.max_minutes:
                checkpoint()
                log(f"stopped after {cfg.max_minutes} min; resume with --resume")
                return ckpt_path
        iou_t = evaluate_iou(model, train_data, view, grid_idx, grid_pts, device, cfg.eval_samples, cfg.seed)
        iou_v = evaluate_iou(model, val_data, view, grid_idx, grid_pts, device, cfg.eval_samples, cfg.seed)
        entry = {"epoch": state["epoch"] + 1, "loss": state["loss_sum"] / max(state["loss_n"], 1),
                 "iou_train": iou_t, "iou_val": iou_v, "lr": opt.param_groups[0]["lr"],
                 "epoch_s": time.time() - t_epoch}
        glare = ""
        if cfg.variant == "C":  # is the model using the glare points at all?
            entry["iou_val_no_glare"] = evaluate_iou(model, val_data, view, grid_idx, grid_pts, device,
                                                     cfg.eval_samples, cfg.seed, blank_glare=True)
            glare = f" (without glare points {entry['iou_val_no_glare']:.4f})"
        state["history"].append(entry)
        log(f"epoch {entry['epoch']}: loss {entry['loss']:.4f}  3D-IoU train {iou_t:.4f}  val {iou_v:.4f}{glare}")
        sched.step()
        state["epoch"] += 1
        state["perm"] = None
        checkpoint()
        last_ckpt = time.time()
        _write_log(state["history"], out / "train_log.h5")
        _plot(state["history"], out / "training.png")
    state["elapsed_s"] += time.time() - checkpoint.t0
    if cfg.init:
        init_sha = state.setdefault("init_sha256", init_sha)
    extra = {"training_time_s": state["elapsed_s"], "device": str(device)}
    if cfg.init:
        extra["init_sha256"] = state.get("init_sha256")
    sha = save_model(model, out / "model.pt", view, cfg, manifest, state["history"], extra)
    (out / "model.json").write_text(json.dumps({"sha256": sha, "history": state["history"],
                                                "training_time_s": state["elapsed_s"], "device": str(device),
                                                "train_config": asdict(cfg)}, indent=1))
    log(f"wrote {out / 'model.pt'} (sha256 {sha[:12]}), {state['elapsed_s'] / 60:.1f} min of training")
    return out / "model.pt"
