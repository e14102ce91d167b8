"""Benchmark: dataset rendering rate (images/s) at 256^2 on all cores with the ray tracer.

Builds a small dataset (grooved PLA, 36 rotations per time step) in a temporary folder and reports
images per second (C renders; each also yields its E image), against the 5 images/s target, and
images per CPU second (the fairer figure for before/after comparisons on a shared machine).
Writes benchmarks/results/synth.json.

    python benchmarks/bench_synth.py [--size 256] [--steps 4] [--workers 2] [--baseline REV] [--repeat 2]

`--baseline REV` also times labkit at git revision REV (its tree exported to a temporary folder and
this script run there), alternating baseline and current `--repeat` times, and reports the ratio of
the best rates (wall and CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from labkit.synth.dataset import DatasetConfig, build_dataset

HERE = Path(__file__).parent


def _cpu_seconds() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _run(size: int, steps: int, workers: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="labkit_synth_"))
    try:
        cfg = DatasetConfig(cases=[{"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=steps,
                            t_min_s=1e-3, t_max_s=8e-3, size_px=size)
        t = time.perf_counter()
        cpu0 = _cpu_seconds()
        build_dataset(tmp, cfg, workers=workers)
        dt = time.perf_counter() - t
        cpu = _cpu_seconds() - cpu0
        images = steps * cfg.rotations
        return {"size_px": size, "images": images, "seconds": dt, "images_per_s": images / dt,
                # CPU seconds of this process and its workers: less sensitive than wall time to a
                # machine shared with other jobs
                "cpu_seconds": cpu, "images_per_cpu_s": images / cpu, "workers": workers,
                "target_images_per_s": 5.0, "ratio_to_target": images / dt / 5.0,
                "includes": "render + E image + 4096 occupancy samples + 64^3 exact grid per image"}
    finally:
        shutil.rmtree(tmp)


def _baseline(rev: str, args) -> dict:
    """This benchmark run on labkit as of git revision `rev` (exported to a temporary folder)."""
    import subprocess
    import sys

    root = Path(tempfile.mkdtemp(prefix="labkit_baseline_"))
    try:
        archive = subprocess.run(["git", "archive", rev], cwd=HERE.parent, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
        res = root / "result.json"
        code = (f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import bench_synth as b; "
                f"json.dump(b._run({args.size}, {args.steps}, {args.workers}), open({str(res)!r}, 'w'))")
        env = {**os.environ, "PYTHONPATH": str(root)}
        subprocess.run([sys.executable, "-c", code], cwd=root, env=env, check=True)
        return json.loads(res.read_text())
    finally:
        shutil.rmtree(root)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--baseline", default=None, help="git revision to compare with (e.g. 8150e3a)")
    ap.add_argument("--repeat", type=int, default=2, help="alternating runs of baseline and current")
    args = ap.parse_args()
    runs, base = [], []
    for _ in range(args.repeat if args.baseline else 1):
        if args.baseline:
            base.append(_baseline(args.baseline, args))
            print(f"  baseline {args.baseline}: {base[-1]['images_per_s']:.2f} images/s, "
                  f"{base[-1]['images_per_cpu_s']:.2f} images per CPU s")
        runs.append(_run(args.size, args.steps, args.workers))
        print(f"  current: {runs[-1]['images_per_s']:.2f} images/s, {runs[-1]['images_per_cpu_s']:.2f} images per CPU s")
    out = max(runs, key=lambda r: r["images_per_s"])
    print(f"{out['images']} images at {args.size}^2 in {out['seconds']:.1f} s with {args.workers} workers: "
          f"{out['images_per_s']:.2f} images/s ({out['ratio_to_target']:.2f}x the 5/s target); "
          f"{out['images_per_cpu_s']:.2f} images per CPU s")
    if base:
        best_b = max(b["images_per_s"] for b in base)
        best_bc = max(b["images_per_cpu_s"] for b in base)
        out["baseline"] = {"rev": args.baseline, "runs": base, "current_runs": [dict(r) for r in runs],
                           "ratio_images_per_s": out["images_per_s"] / best_b,
                           "ratio_images_per_cpu_s": max(r["images_per_cpu_s"] for r in runs) / best_bc}
        print(f"current / baseline {args.baseline}: {out['baseline']['ratio_images_per_s']:.2f}x images/s, "
              f"{out['baseline']['ratio_images_per_cpu_s']:.2f}x images per CPU s (best of {args.repeat} each)")
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "synth.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
