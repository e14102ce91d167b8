"""Benchmark: reading a >= 1 GB 12-bit Photron export of 1280x512 frames, labkit vs pyMRAW.

Each reader runs in its own subprocess (so peak RSS is its own): labkit streams the file with
`iter_chunks` (bounded memory), pyMRAW's `load_video` decodes it whole. Both have their numba
kernel loaded before the clock starts (pyMRAW compiles its kernel at import). Also timed: one random
frame from labkit (open + decode). Prints a table and writes benchmarks/results/photron.json.

    python benchmarks/bench_photron.py [--gb 1.0] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent

LABKIT = """
import resource, sys, time, numpy as np
from labkit.io import photron, mraw_codec
mraw_codec.unpack(np.zeros(3, np.uint8), 12)  # load the JIT kernel first, as pyMRAW does at import
t = time.perf_counter()
rec = photron.open(sys.argv[1])
n = 0
chk = 0
for start, block in rec.iter_chunks():
    n += block.size
    chk += int(block[:, ::97, ::89].sum())
dt = time.perf_counter() - t
print(dt, n * 2, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, chk)
"""
PYMRAW = """
import resource, sys, time, numpy as np
import pyMRAW
t = time.perf_counter()
images, cih = pyMRAW.load_video(sys.argv[1])
chk = int(np.asarray(images)[:, ::97, ::89].sum())
dt = time.perf_counter() - t
print(dt, images.size * 2, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, chk)
"""
RANDOM = """
import sys, time, numpy as np
from labkit.io import photron
rec = photron.open(sys.argv[1])
rec[0]  # compile/warm the decoder
rng = np.random.default_rng(0)
ts = []
for i in rng.integers(0, len(rec), 50):
    t = time.perf_counter(); rec[int(i)]; ts.append(time.perf_counter() - t)
t = time.perf_counter(); r2 = photron.open(sys.argv[1]); r2[len(r2) // 2]; cold = time.perf_counter() - t
print(float(np.median(ts)), float(np.max(ts)), cold)
"""


def make_file(folder: Path, gb: float) -> Path:
    from labkit.io.photron_write import MrawWriter

    W, H = 1280, 512
    frames = int(np.ceil(gb * 1e9 / (W * H * 1.5)))
    rng = np.random.default_rng(0)
    block = rng.integers(0, 4096, size=(16, H, W), dtype=np.uint16)
    with MrawWriter(folder / "big", W, H, bit_depth=12, fps=7500) as w:
        for k in range(0, frames, 16):
            w.append(block[: min(16, frames - k)])
    return folder / "big.cihx"


def run(code: str, path: Path) -> list[float]:
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    return [float(v) for v in out.stdout.split()]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gb", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="labkit_bench_"))
    try:
        path = make_file(tmp, args.gb)
        size = path.with_suffix(".mraw").stat().st_size
        run(LABKIT, path)  # warm the page cache and numba's cache for both readers
        res = {"labkit": [], "pyMRAW": []}
        for _ in range(args.repeats):  # interleaved, same conditions
            res["labkit"].append(run(LABKIT, path))
            res["pyMRAW"].append(run(PYMRAW, path))
        rnd = run(RANDOM, path)
        best = {k: min(v, key=lambda r: r[0]) for k, v in res.items()}
        assert best["labkit"][3] == best["pyMRAW"][3], "readers disagree on the data"
        rows = []
        for k, (dt, nbytes, rss, _) in best.items():
            rows.append({"reader": k, "seconds": dt, "GB_per_s_uint16": nbytes / dt / 1e9,
                         "peak_rss_GB": rss / 1e9, "peak_over_file": rss / size})
        out = {"file_GB": size / 1e9, "frames": int(size // (1280 * 512 * 1.5)), "rows": rows,
               "throughput_ratio_labkit_over_pymraw": rows[0]["GB_per_s_uint16"] / rows[1]["GB_per_s_uint16"],
               "random_frame_ms_median": rnd[0] * 1e3, "random_frame_ms_max": rnd[1] * 1e3,
               "open_plus_first_frame_ms": rnd[2] * 1e3, "cpus": os.cpu_count(),
               "time": time.strftime("%Y-%m-%d %H:%M:%S")}
        print(f"12-bit export: {out['file_GB']:.2f} GB, {out['frames']} frames of 1280x512")
        print(f"{'reader':8} {'s':>7} {'GB/s (uint16)':>14} {'peak RSS GB':>12} {'peak/file':>10}")
        for r in rows:
            print(f"{r['reader']:8} {r['seconds']:7.2f} {r['GB_per_s_uint16']:14.2f} {r['peak_rss_GB']:12.3f} "
                  f"{r['peak_over_file']:10.2f}")
        print(f"labkit / pyMRAW throughput: {out['throughput_ratio_labkit_over_pymraw']:.2f}x")
        print(f"random frame: median {out['random_frame_ms_median']:.2f} ms, max {out['random_frame_ms_max']:.2f} ms; "
              f"open + first frame {out['open_plus_first_frame_ms']:.1f} ms")
        (HERE / "results").mkdir(exist_ok=True)
        (HERE / "results" / "photron.json").write_text(json.dumps(out, indent=1))
    finally:
        if not args.keep:
            for p in tmp.iterdir():
                p.unlink()
            tmp.rmdir()


if __name__ == "__main__":
    main()
