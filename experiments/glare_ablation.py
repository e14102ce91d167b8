"""Does a C model use the glare points? Its 3D-IoU with and without them.

The C input is (red, green, blue, mask): red and green carry the two lateral LEDs' glare points,
blue the backlight with its p=1 glare point. Two ablations (`preprocess.blank_glare_points`):
"without glare points" zeroes red and green, leaving the shadowgraph a C model would see without
the lateral LEDs; "silhouette only" zeroes blue too, so no glare point of any kind is left, as in
the paper's dataset for E. If the IoU does not move, the model reconstructs from what is left and
its margin over an E model does not come from the glare points.

IoU here is against the dataset's stored G^3 exact occupancy (voxel centres), per case and time
window, on `--samples` images of a split spread evenly over it; E models can be listed for
comparison (they are evaluated once, on their own input). Each row also gives the silhouette IoU
(occupancy projected along the camera axis) and the share of wrong voxels inside both
silhouettes: errors in depth, which the silhouette cannot show.

    python experiments/glare_ablation.py --dataset DATASET --model-C F [--model-C F2 ...] [--model-E F]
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
from labkit.recon.preprocess import blank_glare_points, input_options

HERE = Path(__file__).parent


def group_of(meta: dict) -> str:
    pinned = f" aspect {meta['aspect_eq']:g}" if "aspect_eq" in meta else ""
    phase = "falling" if meta["t_s"] < 0.5e-3 else "spreading" if meta["t_s"] < 5e-3 else "resting"
    return f"{meta['case']}{pinned} {phase}"


def ious(model, data, view, pts, pick, blank: str | None, grid: int) -> list[tuple[float, float, float]]:
    """Per image: 3D-IoU; IoU of the silhouettes (occupancy projected along the camera axis y);
    and the share of wrong voxels that lie inside both silhouettes, i.e. errors in depth that the
    silhouette cannot show and that only depth cues such as glare points can fix."""
    out = []
    dev = model.device
    with torch.no_grad():
        for i in pick:
            x = torch.from_numpy(data.inputs[i:i + 1].astype(np.float32)).to(dev)
            if blank:
                blank_glare_points(x, blank)
            feats, logit = model.net.features(x)[-1], model.net.turn_logit(x)
            # 8192 points a chunk: the MLP activations stay in cache (see labkit.recon.infer.network_field)
            occ = torch.cat([model.net.query_turned(feats, pts[s:s + 8192][None], logit)
                             for s in range(0, len(pts), 8192)], 1)
            pred = (occ[0] > 0.5).cpu().numpy()
            gt = np.unpackbits(data.grid[i])[: len(pred)].astype(bool)
            P, G = pred.reshape(grid, grid, grid), gt.reshape(grid, grid, grid)  # axes x, y (depth), z
            ps, gs = P.any(1), G.any(1)
            wrong = P ^ G
            out.append((float((P & G).sum() / max((P | G).sum(), 1)),
                        float((ps & gs).sum() / max((ps | gs).sum(), 1)),
                        float((wrong & (ps & gs)[:, None, :]).sum() / max(wrong.sum(), 1))))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--samples", type=int, default=160)
    ap.add_argument("--model-C", dest="model_C", nargs="+", required=True)
    ap.add_argument("--model-E", dest="model_E", nargs="*", default=[])
    ap.add_argument("--hard-turn", action="store_true",
                    help="canonical-turn models: answer with the likelier turn alone (no blend of the two)")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "glare_ablation.json")
    args = ap.parse_args()
    if args.hard_turn:
        import labkit.recon.model

        labkit.recon.model.TURN_CERTAIN = 0.5
    from labkit.synth.dataset import grid_points, DatasetConfig

    t0 = time.time()
    result = {"dataset": str(args.dataset), "split": args.split, "models": []}
    cache = {}

    def data_for(variant: str, glare: dict):
        """The split as this model's preprocessing makes it (grown glare points or plain)."""
        key = (variant, json.dumps(glare, sort_keys=True))
        if key not in cache:
            cache[key] = load_split(args.dataset, args.split, variant, glare=glare)
        return cache[key]

    dC, view, man = data_for("C", {})
    cfg = DatasetConfig(**man["config"])
    pts = torch.from_numpy(view.normalise(grid_points(cfg)).astype(np.float32))
    n = len(dC)
    pick = np.unique(np.linspace(0, n - 1, min(args.samples, n)).astype(int))
    groups = [group_of(dC.meta[i]) for i in pick]
    rows = []
    for variant, files in (("C", args.model_C), ("E", args.model_E)):
        for f in files:
            m = load_model(f, variant)
            p = pts.to(m.device)
            d = data_for(variant, input_options(m.meta["preprocess"]))[0]
            runs = {"as trained": ious(m, d, view, p, pick, None, cfg.grid)}
            if variant == "C":
                runs["without glare points"] = ious(m, d, view, p, pick, "lateral", cfg.grid)
                runs["silhouette only"] = ious(m, d, view, p, pick, "all", cfg.grid)
            for label, trip in runs.items():
                v = [t[0] for t in trip]
                per = {}
                for g, x in zip(groups, v):
                    per.setdefault(g, []).append(x)
                rows.append({"model": Path(f).name, "sha256": m.sha256[:12], "variant": variant, "input": label,
                             "mean": float(np.mean(v)), "per_group": {g: float(np.mean(x)) for g, x in per.items()},
                             "silhouette_iou": float(np.mean([t[1] for t in trip])),
                             "depth_error_share": float(np.mean([t[2] for t in trip]))})
                print(f"{variant} {m.sha256[:10]} {label:22s} 3D-IoU {np.mean(v):.4f}  silhouette IoU "
                      f"{rows[-1]['silhouette_iou']:.4f}  wrong voxels inside both silhouettes "
                      f"{100 * rows[-1]['depth_error_share']:.0f} %", flush=True)
    result["models"] = rows
    result["n"] = len(pick)
    result["seconds"] = time.time() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    names = sorted({g for r in rows for g in r["per_group"]})
    head = ["group"] + [f"{r['variant']} {r['sha256'][:8]} {r['input']}" for r in rows]
    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for g in names + ["all"]:
        cells = [r["per_group"].get(g, float("nan")) if g != "all" else r["mean"] for r in rows]
        print(f"| {g} | " + " | ".join(f"{c:.4f}" for c in cells) + " |")
    print(f"\n{len(pick)} {args.split} images of {args.dataset}, {result['seconds']:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
