"""Can a model tell a view at +phi from the view at -phi? The test the glare points are there for.

An orthographic camera sees the same silhouette of a shape and of its mirror image in depth. On the
grooved substrates the views of one time step at rotations +phi and -phi are such a pair: their
silhouettes agree to an IoU of 0.99 and more, but the drops differ (3D-IoU 0.83-0.90 between the
two at phi = 20-60 deg), and only depth cues such as the lateral LEDs' glare points (several pixels
apart between the two views) can tell them apart. A model that reads those cues matches its own
view's ground truth better than the mirror view's; one that reconstructs from the silhouette
hedges between the two and scores about the same on both.

Per model: mean 3D-IoU of its prediction for view a against a's ground truth ("own") and against
the mirror view b's ("mirror"), and their difference ("discrimination"); for C models also with
the glare channels blanked; and how symmetric front to back its drops are ("symmetry", 3D-IoU of
a prediction with its mirror image in depth; the true drops score the ground-truth pair IoU). Pairs: every test time step of the grooved cases, phi in --angles.

With --probe, the data side first: a small CNN (four strided convolutions, global pooling) is
trained on the train split to tell from one input which way the drop is turned (the sign of
sin 2 phi), for the C input, the C input with the glare channels blanked and the E input, and its
accuracy on the test split printed: how much of the answer each input holds.

    python experiments/mirror_views.py --dataset DATASET --model-C F [F2 ...] --model-E F [...] [--probe]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from labkit.recon.data import View, prepare_counts
from labkit.recon.infer import load_model
from labkit.recon.preprocess import blank_glare_points, input_options
from labkit.synth.dataset import DatasetConfig, grid_points, load_manifest

HERE = Path(__file__).parent


def mirror_pairs(dataset: Path, split: str, angles: list[int]) -> list[dict]:
    """Raw counts and exact occupancy of the +phi / -phi views of each grooved time step."""
    man = load_manifest(dataset)
    pairs = []
    for s in man["shards"]:
        if s["split"] != split or not (dataset / s["file"]).exists():
            continue
        with h5py.File(dataset / s["file"], "r") as f:
            if f.attrs["case"] == "flat":
                continue
            rots = [round(r) % 360 for r in json.loads(f.attrs["rotations_deg"])]
            for phi in angles:
                if phi not in rots or (360 - phi) % 360 not in rots:
                    continue
                i, j = rots.index(phi), rots.index((360 - phi) % 360)
                pairs.append({"case": str(f.attrs["case"]), "t_s": float(f.attrs["t_s"]), "phi": phi,
                              "counts": {v: (f[f"counts_{v}"][i], f[f"counts_{v}"][j]) for v in ("C", "E")},
                              "grid": (f["grid"][i], f["grid"][j])})
    return pairs


def predict(model, x: np.ndarray, pts: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        img = torch.from_numpy(x[None].astype(np.float32)).to(model.device)
        feats, logit = model.net.features(img)[-1], model.net.turn_logit(img)
        occ = torch.cat([model.net.query_turned(feats, pts[s:s + 65536][None], logit)
                         for s in range(0, len(pts), 65536)], 1)
    return (occ[0] > 0.5).cpu().numpy()


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def score(model, variant: str, pairs: list[dict], view: View, pts: torch.Tensor, n: int, blank: str | None) -> dict:
    """`symmetry`: 3D-IoU of each prediction with its own mirror image in depth (1: a drop
    symmetric front to back, the hedge between the two views)."""
    own, mirror, gt_pair, sym = [], [], [], []
    g = round(n ** (1 / 3))
    glare = input_options(model.meta["preprocess"])
    for p in pairs:
        for a, b in ((0, 1), (1, 0)):
            x = prepare_counts(p["counts"][variant][a], variant, view, glare=glare)
            if blank:
                blank_glare_points(x, blank)
            pred = predict(model, x, pts)
            ga, gb = (np.unpackbits(p["grid"][k])[:n].astype(bool) for k in (a, b))
            own.append(iou(pred, ga))
            mirror.append(iou(pred, gb))
            gt_pair.append(iou(ga, gb))
            P = pred.reshape(g, g, g)  # axes x, y (depth, symmetric about the axis), z
            sym.append(iou(P, P[:, ::-1]))
    own, mirror = np.array(own), np.array(mirror)
    return {"own": float(own.mean()), "mirror": float(mirror.mean()), "discrimination": float((own - mirror).mean()),
            "prefers_own": float((own > mirror).mean()), "gt_pair_iou": float(np.mean(gt_pair)),
            "symmetry": float(np.mean(sym)), "n_views": len(own)}


def turn_probe(dataset: Path, epochs: int = 15, seed: int = 0) -> dict:
    """Test accuracy of a small CNN telling sign(sin 2 phi) per input kind (see module docstring)."""
    import torch.nn as nn

    from labkit.recon.data import load_split

    def views(split: str, variant: str, blank: bool):
        d, _, _ = load_split(dataset, split, variant, rotation_stride=2 if split == "train" else 1)
        keep = [i for i, m in enumerate(d.meta)
                if m["case"] != "flat" and round(m["rotation_deg"]) % 90 and m["t_s"] > 0.5e-3]
        x = torch.from_numpy(d.inputs[keep].astype(np.float32))
        if blank:
            blank_glare_points(x, "lateral")
        y = torch.tensor([float(np.sin(np.radians(2 * d.meta[i]["rotation_deg"])) > 0) for i in keep])
        return x, y

    out = {}
    for label, variant, blank in (("C", "C", False), ("C, glare blanked", "C", True), ("E", "E", False)):
        torch.manual_seed(seed)
        (xt, yt), (xe, ye) = views("train", variant, blank), views("test", variant, blank)
        net = nn.Sequential(nn.Conv2d(xt.shape[1], 16, 5, 2, 2), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
                            nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(), nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(),
                            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(64, 1))
        opt = torch.optim.Adam(net.parameters(), 1e-3)
        for _ in range(epochs):
            perm = torch.randperm(len(xt))
            for k in range(0, len(xt), 32):
                i = perm[k:k + 32]
                loss = nn.functional.binary_cross_entropy_with_logits(net(xt[i])[:, 0], yt[i])
                opt.zero_grad()
                loss.backward()
                opt.step()
        with torch.no_grad():
            out[label] = float(((net(xe)[:, 0] > 0).float() == ye).float().mean())
        print(f"turn probe, {label:17s} input: test accuracy {out[label]:.3f} ({len(xt)} train / {len(xe)} test "
              "views)", flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--angles", default="20,40,60", help="phi, deg, comma-separated (views +phi and -phi)")
    ap.add_argument("--model-C", dest="model_C", nargs="*", default=[])
    ap.add_argument("--model-E", dest="model_E", nargs="*", default=[])
    ap.add_argument("--out", type=Path, default=HERE / "results" / "mirror_views.json")
    ap.add_argument("--hard-turn", action="store_true",
                    help="canonical-turn models: answer with the likelier turn alone (no blend of the two)")
    ap.add_argument("--probe", action="store_true", help="first train the small CNN that tells the turn")
    args = ap.parse_args()
    if args.hard_turn:
        import labkit.recon.model

        labkit.recon.model.TURN_CERTAIN = 0.5
    t0 = time.time()
    probe = turn_probe(args.dataset) if args.probe else None
    man = load_manifest(args.dataset)
    cfg = DatasetConfig(**man["config"])
    view = View(cfg.fov_mm, cfg.z_bottom_mm, cfg.size_px)
    pts = torch.from_numpy(view.normalise(grid_points(cfg)).astype(np.float32))
    pairs = mirror_pairs(args.dataset, args.split, [int(a) for a in args.angles.split(",")])
    if not pairs:
        raise SystemExit(f"{args.dataset}: no grooved {args.split} time steps with views at +-({args.angles}) deg")
    rows = []
    for variant, files in (("C", args.model_C), ("E", args.model_E)):
        for f in files:
            m = load_model(f, variant)
            for blank in ((None, "lateral", "all") if variant == "C" else (None,)):
                r = score(m, variant, pairs, view, pts.to(m.device), cfg.grid ** 3, blank)
                r.update(model=Path(f).name, sha256=m.sha256[:12], variant=variant,
                         input={None: "as trained", "lateral": "without glare points", "all": "silhouette only"}[blank])
                rows.append(r)
                print(f"{variant} {r['sha256'][:10]} {r['input']:21s} own {r['own']:.4f}  mirror {r['mirror']:.4f}  "
                      f"discrimination {r['discrimination']:+.4f}  prefers own {100 * r['prefers_own']:.0f} %  "
                      f"front-back symmetry {r['symmetry']:.4f}",
                      flush=True)
    result = {"dataset": str(args.dataset), "split": args.split, "angles_deg": args.angles, "pairs": len(pairs),
              "gt_pair_iou": rows[0]["gt_pair_iou"] if rows else None, "models": rows, "turn_probe_accuracy": probe,
              "seconds": time.time() - t0}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"\n| model | input | own | mirror | discrimination | prefers own | symmetry |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} {r['sha256'][:8]} | {r['input']} | {r['own']:.4f} | {r['mirror']:.4f} | "
              f"{r['discrimination']:+.4f} | {100 * r['prefers_own']:.0f} % | {r['symmetry']:.4f} |")
    print(f"\n{len(pairs)} pairs ({2 * len(pairs)} views) of {args.dataset} {args.split}; ground-truth 3D-IoU between "
          f"the two views of a pair {result['gt_pair_iou'] or float('nan'):.3f}; {result['seconds']:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
