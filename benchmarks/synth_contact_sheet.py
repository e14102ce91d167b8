"""Contact sheet of a synthetic dataset: C and E inputs of a few shards, labelled with their augmentation.

    python benchmarks/synth_contact_sheet.py DATASET [--out benchmarks/results/synth_contact_sheet.png] [--n 24]

Each tile is one image (counts on the 12-bit reference scale, shown as 8-bit, gamma 1/2.2 so that
dark drops stay readable): the C image above its E image, with its shard's D0, bit depth, and
whether it is mono (M) or has a diffuse backlight (D).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import h5py
import numpy as np

HERE = Path(__file__).parent


def _tile(counts: np.ndarray) -> np.ndarray:
    v = np.clip(counts.astype(np.float32) / 4095.0, 0, 1) ** (1 / 2.2)
    return cv2.cvtColor((v * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "synth_contact_sheet.png")
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--cols", type=int, default=8)
    args = ap.parse_args()
    shards = sorted(args.dataset.glob("shard_*.h5"))
    if not shards:
        raise SystemExit(f"{args.dataset}: no shards")
    rng = np.random.default_rng(0)
    picks = [shards[i] for i in np.sort(rng.choice(len(shards), min(args.n, len(shards)), replace=False))]
    tiles = []
    for path in picks:
        with h5py.File(path, "r") as f:
            r = int(rng.integers(len(f["counts_C"])))
            drawn = json.loads(f.attrs["augment"])[r] if "augment" in f.attrs else {}
            d0 = float(f.attrs.get("D0_mm", 2.1))
            top, bottom = _tile(f["counts_C"][r]), _tile(f["counts_E"][r])
        S = top.shape[0]
        f_up = max(1, 160 // S)
        col = np.concatenate([top, bottom], 0)
        col = cv2.resize(col, None, fx=f_up, fy=f_up, interpolation=cv2.INTER_NEAREST)
        label = f"D0 {d0:.2f} {drawn.get('bits', 12)}b" + (" M" if drawn.get("mono") else "") + \
                (" D" if drawn.get("diffuse") else "")
        cv2.putText(col, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(col, path.stem.replace("shard_", "#"), (3, col.shape[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(np.pad(col, ((2, 2), (2, 2), (0, 0)), constant_values=255))
    while len(tiles) % args.cols:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.concatenate(tiles[i:i + args.cols], 1) for i in range(0, len(tiles), args.cols)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), np.concatenate(rows, 0))
    print(f"wrote {args.out} ({len(picks)} images)")


if __name__ == "__main__":
    main()
