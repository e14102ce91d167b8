"""Benchmark: where a frame of `reconstruct` at 128^3 spends its time, and the query-chunk fix.

Reconstructs the same frames of a simulated impact export with the bundled C model, one torch
thread, alternating two settings of the network query's chunk (points per MLP call on the CPU):
65536 (before) and 8192 (now the default in `recon.infer.network_field`). Prints seconds per
frame for each (median over alternating repeats, same run), their ratio, and the cProfile
breakdown of one pass with the new setting. Writes benchmarks/results/reconstruct_profile.json.

    python benchmarks/bench_reconstruct_profile.py [--frames 4] [--repeats 3]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=128)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from labkit.recon import infer, pipeline
    from labkit.recon.options import ReconOptions
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    tmp = Path(tempfile.mkdtemp(prefix="labkit_bench_profile_"))
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=56 + a.frames,
                        pre_trigger_frames=50)
    hp = record_impact(tmp / "drop", sequence_for("flat"), st, seed=1)
    model = infer.load_model(None, "C")
    frames = (56, 56 + a.frames)
    original = pipeline.network_field

    def run(chunk: int) -> list[float]:
        pipeline.network_field = lambda m, x: original(m, x, chunk=chunk)
        try:
            res = pipeline.reconstruct_recording(hp, model, st.mm_per_px, ReconOptions(resolution=a.resolution),
                                                 frames=frames)
        finally:
            pipeline.network_field = original
        return [f.seconds for f in res.frames if f.ok]

    run(8192)  # warm-up: imports, allocator
    per = {65536: [], 8192: []}
    for _ in range(a.repeats):
        for chunk in per:
            per[chunk].extend(run(chunk))
    med = {c: statistics.median(v) for c, v in per.items()}
    prof = cProfile.Profile()
    prof.enable()
    run(8192)
    prof.disable()
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(18)
    print(f"reconstruct at {a.resolution}^3, {a.frames} frames x {a.repeats} repeats, bundled C model, 1 torch thread; "
          f"{os.cpu_count()} cores shared with other work")
    print(f"{'query chunk':>12} {'s / frame':>10}")
    for c, v in med.items():
        print(f"{c:>12} {v:>10.3f}")
    print(f"speed-up 65536 -> 8192: {med[65536] / med[8192]:.2f}x")
    print(s.getvalue())
    out = {"resolution": a.resolution, "frames": a.frames, "repeats": a.repeats,
           "seconds_per_frame": {str(c): v for c, v in med.items()}, "speedup": med[65536] / med[8192],
           "all_seconds": {str(c): v for c, v in per.items()},
           "machine": f"{os.cpu_count()} cores, shared with other work (compare the ratio)"}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "reconstruct_profile.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
