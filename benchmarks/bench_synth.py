"""Benchmark: dataset rendering rate (images/s) at 256^2 on all cores with the ray tracer.

Builds a small dataset (grooved PLA, 36 rotations per time step) in a temporary folder and reports
images per second (C renders; each also yields its E image), against the 5 images/s target.
Writes benchmarks/results/synth.json.

    python benchmarks/bench_synth.py [--size 256] [--steps 4] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from labkit.synth.dataset import DatasetConfig, build_dataset

HERE = Path(__file__).parent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="labkit_synth_"))
    try:
        cfg = DatasetConfig(cases=[{"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=args.steps,
                            t_min_s=1e-3, t_max_s=8e-3, size_px=args.size)
        t = time.perf_counter()
        build_dataset(tmp, cfg, workers=args.workers)
        dt = time.perf_counter() - t
        images = args.steps * cfg.rotations
        out = {"size_px": args.size, "images": images, "seconds": dt, "images_per_s": images / dt,
               "workers": args.workers, "target_images_per_s": 5.0, "ratio_to_target": images / dt / 5.0,
               "includes": "render + E image + 4096 occupancy samples + 64^3 exact grid per image"}
        print(f"{images} images at {args.size}^2 in {dt:.1f} s with {args.workers} workers: "
              f"{out['images_per_s']:.2f} images/s ({out['ratio_to_target']:.2f}x the 5/s target)")
        (HERE / "results").mkdir(exist_ok=True)
        (HERE / "results" / "synth.json").write_text(json.dumps(out, indent=1))
    finally:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
