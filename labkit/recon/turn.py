"""Training a canonical-turn model's turn classifier on its own, the occupancy network frozen.

A canonical-turn model (`PIFuConfig.canonical_turn`) predicts every drop in one turn and asks a
small CNN which way the drop in the image is turned (the views at +phi and -phi share one
silhouette). `labkit train` fits that CNN jointly, over the whole input, with a tenth of the loss
weight; it then reads the turn mostly from the backlight's refraction pattern and an E model's
classifier never leaves 0.5 (experiments/results/model_experiments.md). Here the classifier is
refitted alone, over chosen input channels (all of them, or for C only the two glare channels and
the mask, so that the glare points alone decide the turn), on the training split's views whose
footprint is elongated enough for the turn to matter, and the epoch with the best validation
accuracy is kept. The result is a new model file: the same
occupancy network, a new classifier, and a `turn_training` record of how it was made.

    labkit train-turn MODEL DATASET --out NEW.pt [--channels all|glare] [--epochs 40]
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import ModelError
from . import families
from .data import load_split
from .model import PIFu, PIFuConfig, TurnClassifier
from .modelfile import validate_model_file
from .preprocess import channel_names, input_options

#: channel selections by name besides "all", per family (indices into the network input), and the
#: input channels that trade places when the image is mirrored left-right: the families' own
CHANNEL_SETS = {c: f.channel_sets for c, f in families.families().items()}
FLIP_SWAP = {c: f.mirror_swap for c, f in families.families().items()}


@dataclass
class TurnTrainConfig:
    channels: str | None = None  # a name of CHANNEL_SETS or comma-separated indices; None: all
    epochs: int = 40
    batch: int = 32
    lr: float = 1e-3
    seed: int = 0
    threads: int | None = None
    min_axis: float | None = None  # |e sin 2 theta| of a labelled view; None: the model's training value
    # mirror half of each batch left-right (red and green swapped, the turn label flipped): the
    # x-mirrored drop under the mirrored LEDs is another valid view, e sin 2 theta changes sign
    flip: bool = True


def channel_indices(spec: str | None, variant: str, e_input: str = "backlight") -> list[int]:
    """'glare', 'all' or '0,1,3' -> input channel indices, checked against the variant and, for E,
    its input (None: every channel, as the bundled models were refitted)."""
    names = channel_names(variant, e_input)
    n = len(names)
    named = {"all": list(range(n)), **families.get(variant).channel_sets}
    if spec is None:
        spec = "all"
    if spec in named:
        return list(named[spec])
    try:
        idx = [int(v) for v in spec.split(",") if v.strip()]
    except ValueError:
        raise ModelError(f"--channels {spec!r}: variant {variant} takes one of {sorted(named)} or comma-separated "
                         "channel numbers") from None
    if not idx or any(not 0 <= c < n for c in idx) or len(set(idx)) != len(idx):
        raise ModelError(f"--channels {spec!r}: variant {variant} has input channels 0..{n - 1} "
                         f"({', '.join(names)})")
    return idx


def mirror_order(channels: list[int], variant: str) -> list[int] | None:
    """For the classifier's input (these channels, in order): where each channel of the left-right
    mirrored view comes from (red and green trade places); None if a channel's partner is missing."""
    swap = families.get(variant).mirror_swap
    if any(swap.get(c, c) not in channels for c in channels):
        return None
    return [channels.index(swap.get(c, c)) for c in channels]


def turn_labels(grid_packed: np.ndarray, g: int, min_axis: float) -> tuple[np.ndarray, np.ndarray]:
    """(label, labelled) per view: the drop shows the canonical turn (e sin 2 theta > 0), and
    whether its footprint is elongated enough (|e sin 2 theta| > min_axis) for the turn to count."""
    from .train import footprint_axes

    s = footprint_axes(grid_packed, g)[:, 1]
    return (s > 0).astype(np.float32), np.abs(s) > min_axis


def _logits(clf: TurnClassifier, x: np.ndarray, channels: list[int], device, blank: list[int] | None = None,
            batch: int = 64) -> np.ndarray:
    out = []
    clf.eval()
    with torch.no_grad():
        for s in range(0, len(x), batch):
            xb = torch.from_numpy(x[s:s + batch].astype(np.float32)).to(device)
            if blank:
                xb[:, blank] = 0.0
            out.append(clf(xb[:, channels]).cpu())
    return torch.cat(out).numpy()


def train_turn(model_file: str | Path, dataset: str | Path, out: str | Path, cfg: TurnTrainConfig | None = None,
               log: Callable[[str], None] = print, resume: bool = False, command: str = "") -> dict:
    """Refit the turn classifier of `model_file` on `dataset`; write the new model to `out`.

    Resumable: a checkpoint (`out` + '.turn-ckpt') is written after every epoch and read back
    with `resume`. Returns the `turn_training` record stored in the new file.
    """
    from ..fileutil import file_sha256
    from .device import pick_device
    from .train import _atomic_torch_save

    cfg = cfg or TurnTrainConfig()
    out = Path(out)
    if cfg.epochs < 1 or cfg.batch < 1:
        raise ModelError(f"epochs {cfg.epochs}, batch {cfg.batch}: both must be at least 1")
    if out.exists() and out.resolve() == Path(model_file).resolve():
        raise ModelError(f"--out {out}: write the refitted model to a new file, not over MODEL")
    if not out.parent.is_dir():
        raise ModelError(f"--out {out}: folder {out.parent} does not exist")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    # checked whole (structure, shapes, finite weights, training records) before any data is read
    base = validate_model_file(model_file, training=True)
    obj, mcfg = base.data, base.config
    if not mcfg.canonical_turn:
        raise ModelError(f"{model_file}: not a canonical-turn model (trained without --canonical-turn): "
                         "it has no turn classifier to refit")
    variant = obj["variant"]
    e_input = obj["preprocess"].get("e_input", "backlight")
    names = channel_names(variant, e_input)
    channels = channel_indices(cfg.channels, variant, e_input)
    min_axis = cfg.min_axis if cfg.min_axis is not None else float(obj["train_config"].get("turn_min_axis", 0.02))
    g = int(obj["dataset_config"]["grid"])
    glare = input_options(obj["preprocess"])
    device = pick_device()
    t0 = time.time()
    log(f"loading {dataset} (train and val, variant {variant}) ...")
    train, _, man = load_split(dataset, "train", variant, glare=glare)
    val, _, _ = load_split(dataset, "val", variant, glare=glare)
    if int(man["config"]["grid"]) != g:
        raise ModelError(f"{dataset}: grid {man['config']['grid']} but the model was trained on grid {g}")
    want = {k: obj["view"][k] for k in ("fov_mm", "z_bottom_mm", "size_px")}
    have = {k: man["config"][k] for k in want}
    if any(abs(float(want[k]) - float(have[k])) > 1e-9 for k in want):
        raise ModelError(f"{dataset}: its view {have} is not the model's {want}")
    y_tr, m_tr = turn_labels(train.grid, g, min_axis)
    y_va, m_va = turn_labels(val.grid, g, min_axis)
    x_tr = train.inputs[m_tr]
    y_tr = y_tr[m_tr]
    log(f"  {int(m_tr.sum())} of {len(m_tr)} training views and {int(m_va.sum())} of {len(m_va)} validation "
        f"views labelled (|e sin 2 theta| > {min_axis:g}); channels {channels} "
        f"({', '.join(names[c] for c in channels)})")
    if len(y_tr) < 8 or m_va.sum() < 2:
        raise ModelError(f"{dataset}: too few views with an elongated footprint to learn the turn from")
    flip_order = mirror_order(channels, variant) if cfg.flip else None
    flip = flip_order is not None
    if cfg.flip and not flip:
        log("  no left-right mirroring: a glare channel is used without its partner")
    torch.manual_seed(cfg.seed)
    clf = TurnClassifier(len(channels)).to(device)
    opt = torch.optim.Adam(clf.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    ckpt = out.with_name(out.name + ".turn-ckpt")
    state = {"epoch": 0, "best": None, "history": [], "seconds": 0.0}
    # what a checkpoint must agree with to be continued
    run_id = {**{k: v for k, v in asdict(cfg).items() if k != "threads"}, "channels": channels, "min_axis": min_axis,
              "base_model_sha256": base.sha256, "dataset": str(Path(dataset).resolve())}
    if resume and ckpt.exists():
        try:
            c = torch.load(ckpt, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ModelError(f"{ckpt}: cannot be read ({type(exc).__name__}); delete it to start over") from None
        if c.get("run") != run_id:
            diff = sorted(k for k in run_id if (c.get("run") or {}).get(k) != run_id[k])
            raise ModelError(f"{ckpt}: made by another run (differs in {', '.join(diff)}); "
                             "resume with the same options, or delete it to start over")
        clf.load_state_dict(c["clf"])
        opt.load_state_dict(c["opt"])
        sched.load_state_dict(c["sched"])
        state = c["state"]
        log(f"  resumed after epoch {state['epoch']}")
    rng = np.random.default_rng(cfg.seed)
    for _ in range(state["epoch"]):
        rng.permutation(len(y_tr))  # the same order a run without interruption draws
    while state["epoch"] < cfg.epochs:
        t_ep = time.time()
        clf.train()
        perm = rng.permutation(len(y_tr))
        rng_flip = np.random.default_rng([cfg.seed, state["epoch"]])  # per epoch, so a resumed run draws alike
        loss_sum = 0.0
        for s in range(0, len(perm), cfg.batch):
            idx = np.sort(perm[s:s + cfg.batch])
            xb = torch.from_numpy(x_tr[idx].astype(np.float32)).to(device)[:, channels]
            yb = torch.from_numpy(y_tr[idx]).to(device)
            if flip:
                f = torch.from_numpy(rng_flip.random(len(idx)) < 0.5).to(device)
                xf = xb[:, flip_order].flip(-1)
                xb = torch.where(f[:, None, None, None], xf, xb)
                yb = torch.where(f, 1.0 - yb, yb)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(clf(xb), yb)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum += loss.item() * len(idx)
        sched.step()
        p_va = _logits(clf, val.inputs[m_va], channels, device) > 0
        acc = float((p_va == (y_va[m_va] > 0.5)).mean())
        state["epoch"] += 1
        state["seconds"] += time.time() - t_ep
        state["history"].append({"epoch": state["epoch"], "loss": loss_sum / len(perm), "val_accuracy": acc})
        if state["best"] is None or acc > state["best"]["val_accuracy"]:  # ties: the earlier epoch
            state["best"] = {"epoch": state["epoch"], "val_accuracy": acc,
                             "state_dict": {k: v.detach().cpu().clone() for k, v in clf.state_dict().items()}}
        _atomic_torch_save({"clf": clf.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                            "state": state, "run": run_id}, ckpt)
        log(f"epoch {state['epoch']}/{cfg.epochs}: loss {loss_sum / len(perm):.4f}  val accuracy {acc:.3f}  "
            f"({time.time() - t_ep:.0f} s)")
    best = state["best"]
    clf.load_state_dict(best["state_dict"])
    glare_ch = [c for c in channels if names[c] in ("red", "green")]
    va_blank = (_logits(clf, val.inputs[m_va], channels, device, blank=glare_ch) > 0) if glare_ch else None
    record = {"channels": channels, "flip": flip, "channel_names": [names[c] for c in channels],
              "epochs": cfg.epochs, "best_epoch": best["epoch"], "val_accuracy": best["val_accuracy"],
              "val_accuracy_glare_blanked": None if va_blank is None else float((va_blank == (y_va[m_va] > 0.5)).mean()),
              "labelled_train_views": int(m_tr.sum()), "labelled_val_views": int(m_va.sum()), "min_axis": min_axis,
              "seconds": state["seconds"], "config": asdict(cfg), "base_model_sha256": base.sha256,
              "dataset": str(dataset), "history": state["history"], "command": command}
    new_cfg = PIFuConfig.from_dict({**obj["config"], "turn_channels": channels})
    net = PIFu(new_cfg)
    sd = {k: v for k, v in obj["state_dict"].items() if not k.startswith("turn_classifier.")}
    sd.update({f"turn_classifier.{k}": v.detach().cpu() for k, v in clf.state_dict().items()})
    net.load_state_dict(sd)  # checks that the new classifier fits the config
    new = {**obj, "config": new_cfg.to_dict(), "state_dict": sd, "turn_training": record}
    _atomic_torch_save(new, out)
    ckpt.unlink(missing_ok=True)
    record["sha256"] = file_sha256(out)
    blanked = record["val_accuracy_glare_blanked"]
    log(f"wrote {out} (sha256 {record['sha256'][:12]}): best epoch {best['epoch']}, val accuracy "
        f"{best['val_accuracy']:.3f}" + (f" ({blanked:.3f} with the glare points blanked)" if blanked is not None else "")
        + f", {(time.time() - t0) / 60:.1f} min (the accuracy is of the epoch it picked: optimistic)")
    return record
