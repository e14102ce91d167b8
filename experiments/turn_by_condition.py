"""Does a model's turn decision hold across the conditions real rigs vary? Turn accuracy per bin.

A canonical-turn model (`labkit train --canonical-turn`) reconstructs the drop in one turn and
lets a small classifier decide, from the input, whether the view shows that turn or its mirror in
depth. Whatever decides the depth must also hold on other frames than the reference
renders: other drop sizes, bit depths, backlights, blur. This script scores the classifier alone on
the labelled views of a split (footprints elongated enough for the turn to exist, |e sin 2 theta| >
the model's `turn_min_axis`), grouped by the augmentation drawn for each image, with the lateral
glare points as seen and blanked (red, green zeroed; C models only).

    python experiments/turn_by_condition.py --dataset runs/ds_aug [--model F ...] [--split test] [--out F.json]

Prints one table per model and writes JSON (accuracy and count per bin). The bins are not
independent: a test split holds few time steps (ds_aug: 12 labelled shards of 32 views, each with
its own drawn D0), so a drop-size bin is also a choice of shapes. Read the table for where a
classifier is weak, not why.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from labkit.recon.data import load_split
from labkit.recon.infer import load_model
from labkit.recon.preprocess import input_options
from labkit.recon.turn import turn_labels

from eval_models import orientation_bin  # experiments/ is on the path of a script run from it

# (name, function of a sample's meta giving its bin label); bins print in sorted order
GROUPS = [
    ("all", lambda m: "all"),
    ("D0 (mm)", lambda m: ("< 1" if m.get("D0_mm", 2.1) < 1 else "1-2.5" if m.get("D0_mm", 2.1) < 2.5 else ">= 2.5")),
    ("bits", lambda m: f"{m['augment'].get('bits', 12)}-bit"),
    ("backlight level", lambda m: "< 0.85" if m["augment"].get("backlight_level", 1.0) < 0.85 else ">= 0.85"),
    ("blur (px)", lambda m: "< 0.6" if m["augment"].get("blur_px", 0.0) < 0.6 else ">= 0.6"),
    ("substrate reflectance", lambda m: "< 0.2" if m["augment"].get("substrate_reflectance", 0.0) < 0.2 else ">= 0.2"),
    ("diffuse backlight", lambda m: "yes" if m["augment"].get("diffuse") else "no"),
    ("mono sensor", lambda m: "yes" if m["augment"].get("mono") else "no"),
    # the grooves turn with the view: the observation angle is the shard's alpha plus the view's rotation
    ("substrate, alpha", lambda m: f"{m['case']} {orientation_bin(m['alpha_deg'] + m['rotation_deg'])}"),
]


def _accuracy(model, x: np.ndarray, y: np.ndarray, blank: list[int] | None) -> np.ndarray:
    """Per view: whether the classifier's logit has the sign of the true turn. x (N, C, S, S), y (N,)."""
    out = []
    model.net.eval()
    with torch.no_grad():
        for s in range(0, len(x), 64):
            xb = torch.from_numpy(x[s:s + 64].astype(np.float32)).to(model.device)
            if blank:
                xb[:, blank] = 0.0
            out.append(model.net.turn_logit(xb).cpu().numpy())
    return (np.concatenate(out) > 0) == (y > 0.5)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--model", nargs="+", default=["bundled-C"], help="model files (default: the bundled C)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    t0 = time.time()
    results = []
    for name in args.model:
        model = load_model(name, "C")
        if model.net.turn_classifier is None:
            raise SystemExit(f"{name}: not a canonical-turn model, it has no turn classifier")
        data, _, man = load_split(args.dataset, args.split, model.variant, glare=input_options(model.meta["preprocess"]))
        min_axis = float(model.meta["train_config"].get("turn_min_axis", 0.02))
        y, labelled = turn_labels(data.grid, int(man["config"]["grid"]), min_axis)
        idx = np.flatnonzero(labelled)
        x, y = data.inputs[idx], y[idx]
        meta = [data.meta[i] for i in idx]
        seen = _accuracy(model, x, y, None)
        blanked = _accuracy(model, x, y, [0, 1]) if model.variant == "C" else None
        rows = []
        for group, key in GROUPS:
            labels = np.array([key(m) for m in meta])
            for b in sorted(set(labels)):
                sel = labels == b
                rows.append({"group": group, "bin": b, "n": int(sel.sum()), "accuracy": float(seen[sel].mean()),
                             **({"accuracy_glare_blanked": float(blanked[sel].mean())} if blanked is not None else {})})
        print(f"\n{model.path.name} ({model.sha256[:10]}, variant {model.variant}): turn accuracy on {len(idx)} labelled "
              f"{args.split} views of {args.dataset.name}")
        print("| group | bin | views | accuracy |" + (" lateral glare points blanked |" if blanked is not None else ""))
        print("|---|---|---|---|" + ("---|" if blanked is not None else ""))
        for r in rows:
            print(f"| {r['group']} | {r['bin']} | {r['n']} | {r['accuracy']:.3f} |"
                  + (f" {r['accuracy_glare_blanked']:.3f} |" if blanked is not None else ""))
        results.append({"model": model.path.name, "sha256": model.sha256[:12], "variant": model.variant,
                        "labelled_views": int(len(idx)), "rows": rows})
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"dataset": str(args.dataset), "split": args.split, "models": results,
                                        "seconds": time.time() - t0}, indent=1))
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
