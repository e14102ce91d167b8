"""Benchmark: `labkit reprocess` throughput with 2 Dask workers against 1 worker, same run.

One simulated impact export (rendered by labkit's camera model) is registered in two fresh
session files; the same frames are reprocessed with a LocalCluster of 1 worker (session A) and of
2 workers (session B), one thread each, with the bundled C model. Throughput is frames per second
of wall time over the frame phase (first task submitted to last frame stored; the cluster's
start-up, a few seconds, is reported apart). The ratio 2-worker / 1-worker is the figure (target
>= 1.8 on 2 cores); both runs must store the same volumes. Writes benchmarks/results/reprocess.json.

    python benchmarks/bench_reprocess.py [--frames 16] [--resolution 64] [--chunk 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))


def run(session_path: Path, workers: int, resolution: int, frames: tuple[int, int], chunk: int) -> dict:
    from distributed import Client, LocalCluster

    from labkit.campaign.reprocess import reprocess

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=50, env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    client = Client(cluster)
    # load torch and the model in every worker first, so that both runs time frames, not imports
    from labkit.recon.infer import resolve_model

    model = str(resolve_model(None, "C"))
    client.run(lambda: __import__("labkit.campaign.reprocess", fromlist=["_worker_model"])._worker_model(model, "C", 1))
    startup = time.perf_counter() - t0
    stamps = []
    cpu0 = sum(client.run(_cpu_seconds).values())
    try:
        res = reprocess([session_path], None, "C", resolution, frames=frames, chunk=chunk, client=client,
                        mesh_root=None, progress=lambda d, n: stamps.append(time.perf_counter()))
        cpu = sum(client.run(_cpu_seconds).values()) - cpu0
    finally:
        client.close()
        cluster.close()
    t_start = stamps[0]
    phase = stamps[-1] - t_start
    return {"workers": workers, "frames": res.stored, "run": res.jobs[0].run, "startup_s": startup, "frame_phase_s": phase,
            "frames_per_s": res.stored / phase, "worker_cpu_s_per_frame": cpu / res.stored}


def _cpu_seconds() -> float:
    """CPU time (user + system) of the calling worker process so far."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=16, help="Frames per run (from the contact frame on).")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=2, help="Frames per Dask task.")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from labkit.io.session import Session
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    tmp = Path(tempfile.mkdtemp(prefix="labkit_bench_reprocess_"))
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=50 + a.frames,
                        pre_trigger_frames=50)
    hp = record_impact(tmp / "drop", sequence_for("flat"), st, seed=1)
    frames = (50, 50 + a.frames)
    results = []
    for workers, name in ((1, "a.h5"), (2, "b.h5")):
        s = Session.create(tmp / name)
        s.write_group("calibration/scale", {}, {"mm_per_px": st.mm_per_px})
        s.add_recording(hp)
        results.append(run(s.path, workers, a.resolution, frames, a.chunk))
    va = Session(tmp / "a.h5").read_group(f"reconstruction/rec_00001/{results[0].pop('run')}")[0]
    vb = Session(tmp / "b.h5").read_group(f"reconstruction/rec_00001/{results[1].pop('run')}")[0]
    oa, ob = np.argsort(va["frame"]), np.argsort(vb["frame"])
    same = bool(np.allclose(va["volume_mm3"][oa], vb["volume_mm3"][ob], equal_nan=True))
    ratio = results[1]["frames_per_s"] / results[0]["frames_per_s"]
    print(f"reprocess {a.frames} frames at {a.resolution}^3, chunk {a.chunk}, bundled C model; "
          f"{os.cpu_count()} cores, shared with other work (load average {os.getloadavg()[0]:.1f})")
    print(f"{'workers':>7} {'startup s':>10} {'frames s':>9} {'frames/s':>9} {'worker CPU s/frame':>19}")
    for r in results:
        print(f"{r['workers']:>7} {r['startup_s']:>10.1f} {r['frame_phase_s']:>9.1f} {r['frames_per_s']:>9.3f} "
              f"{r['worker_cpu_s_per_frame']:>19.3f}")
    cpu_ratio = results[0]["worker_cpu_s_per_frame"] / results[1]["worker_cpu_s_per_frame"]
    print(f"ratio 2 workers / 1 worker: {ratio:.2f} (target >= 1.8); same volumes in both sessions: {same}")
    print(f"CPU per frame, 1 worker / 2 workers: {cpu_ratio:.2f} (1.0: splitting the work costs no extra CPU; "
          "the wall-time ratio is then bounded by the cores other work leaves free)")
    out = {"frames": a.frames, "resolution": a.resolution, "chunk": a.chunk, "runs": results, "ratio": ratio,
           "cpu_per_frame_ratio_1_over_2": cpu_ratio, "load_average_1min": os.getloadavg()[0],
           "same_volumes": same, "machine": f"{os.cpu_count()} cores, shared with other work (ratios only)"}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "reprocess.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
