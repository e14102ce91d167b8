"""Benchmark: `labkit reprocess` throughput against the plain `labkit reconstruct` loop, same run.

One simulated impact export (rendered by labkit's camera model) is registered in one fresh session
file per configuration, and the same frames are reconstructed with the bundled C model by:

- `reconstruct`: labkit.analysis.reconstruct in a process of its own, torch on every core (what
  `labkit reconstruct` does);
- `reprocess 1 worker`: a LocalCluster of one worker given every core (`reprocess --workers 1`'s
  default: the cores are shared among the local workers);
- `reprocess 1 worker, 1 thread` and `reprocess 2 workers` (one thread each, the default for 2
  workers on 2 cores): the scaling pair.

Throughput is frames per hour of wall time over the frame phase (first frame started or first task
submitted, to the last frame stored); the cluster's start-up and model load are reported apart.
Targets: `reprocess 1 worker` within 10 % of `reconstruct`, 2 workers >= 1.8x one worker of one
thread. All runs must store the same volumes. The reference for the second: two plain loops of
one thread side by side against one alone, what two processes of this work get from this
machine at all.

The scaling model printed at the end is what `labkit reprocess --dry-run` assumes: a worker costs
its start-up (interpreter, torch, model) once and `s/frame` per frame, the single writer in the
client costs `writer s/frame` per stored frame (measured here around RunWriter.store and
surface_of; with several workers the workers measure the surfaces and the writer only stores,
beside a lone worker of fewer threads than the cores the client measures them), and the frames are read by the workers (read
s/frame, measured on the export alone). N workers deliver min(N / worker s/frame, 1 / writer
s/frame) frames per second, the writer's cost taken from the 2-worker run.
Writes benchmarks/results/reprocess.json.

    python benchmarks/bench_reprocess.py [--frames 24] [--resolution 128] [--chunk 4]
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
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

PLAIN_LOOP = r"""
import json, sys, time
import torch
torch.set_num_threads(int(sys.argv[4]))
from labkit.recon.device import roomy_malloc
roomy_malloc()  # as the `labkit reconstruct` command does
from labkit.analysis.reconstruct import reconstruct
from labkit.io.session import Session
from labkit.recon.infer import load_model
t0 = time.perf_counter()
model = load_model(None, "C")
startup = time.perf_counter() - t0
s = Session(sys.argv[1])
stamps = [time.perf_counter()]
reconstruct(s, ["rec_00001"], model, "C", int(sys.argv[2]), frames=tuple(json.loads(sys.argv[3])),
            on_frame=lambda rid, fr: stamps.append(time.perf_counter()))
print(json.dumps({"startup_s": startup, "stamps": stamps}))
"""


def plain_loop(session_path: Path, resolution: int, frames: tuple[int, int], threads: int) -> dict:
    """`labkit reconstruct`'s loop in a fresh process; frames per hour from the first frame started."""
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)
    cmd = [sys.executable, "-c", PLAIN_LOOP, str(session_path), str(resolution), json.dumps(list(frames)), str(threads)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, check=True)
    d = json.loads(r.stdout.strip().splitlines()[-1])
    st = d["stamps"]
    n = len(st) - 1
    phase = st[-1] - st[0]
    return {"config": f"reconstruct ({threads} threads)", "workers": 0, "threads": threads, "frames": n,
            "startup_s": d["startup_s"], "frame_phase_s": phase, "frames_per_hour": 3600 * n / phase}


def plain_pair(paths: tuple[Path, Path], resolution: int, frames: tuple[int, int]) -> dict:
    """Two of `labkit reconstruct`'s loops of one thread each, side by side (one session each):
    what two processes of this work deliver together on this machine, the ceiling of any two
    workers here (memory bandwidth and caches are shared even where the cores are not)."""
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)
    procs = [subprocess.Popen([sys.executable, "-c", PLAIN_LOOP, str(p), str(resolution), json.dumps(list(frames)), "1"],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env) for p in paths]
    outs = [pr.communicate()[0] for pr in procs]
    if any(pr.returncode for pr in procs):
        raise RuntimeError("a plain loop of the side-by-side pair failed")
    rates, n = [], 0
    for out in outs:
        st = json.loads(out.strip().splitlines()[-1])["stamps"]
        rates.append(3600 * (len(st) - 1) / (st[-1] - st[0]))
        n += len(st) - 1
    return {"config": "2 x reconstruct (1 thread) side by side", "workers": 0, "threads": 1, "frames": n,
            "startup_s": float("nan"), "frame_phase_s": float("nan"), "frames_per_hour": sum(rates)}


def cluster_run(session_path: Path, workers: int, threads: int, resolution: int, frames: tuple[int, int],
                chunk: int) -> dict:
    from distributed import Client, LocalCluster

    from labkit.analysis import runs
    from labkit.campaign.reprocess import reprocess

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=50, env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    client = Client(cluster)
    from labkit.recon.infer import resolve_model

    model = str(resolve_model(None, "C"))
    client.run(lambda: __import__("labkit.campaign.reprocess", fromlist=["_worker_model"])._worker_model(
        model, "C", threads))
    startup = time.perf_counter() - t0
    stamps, store_s = [], []
    original, surface = runs.RunWriter.store, runs.RunWriter.surface_of

    def timed_store(self, frames_, surfaces=None):  # the single writer's cost, in the client
        t = time.perf_counter()
        original(self, frames_, surfaces)
        store_s.append(time.perf_counter() - t)

    def timed_surface(self, *args, **kw):  # the writer measures each frame's surface before storing it
        t = time.perf_counter()
        out = surface(self, *args, **kw)
        store_s.append(time.perf_counter() - t)
        return out

    cpu0 = sum(client.run(_cpu_seconds).values())
    runs.RunWriter.store, runs.RunWriter.surface_of = timed_store, timed_surface
    try:
        t_submit = time.perf_counter()
        res = reprocess([session_path], None, "C", resolution, frames=frames, chunk=chunk, client=client,
                        mesh_root=None, threads=threads, progress=lambda d, n: stamps.append(time.perf_counter()))
        cpu = sum(client.run(_cpu_seconds).values()) - cpu0
    finally:
        runs.RunWriter.store, runs.RunWriter.surface_of = original, surface
        client.close()
        cluster.close()
    phase = stamps[-1] - t_submit
    return {"config": f"reprocess {workers} worker(s) x {threads} thread(s)", "workers": workers, "threads": threads,
            "frames": res.stored, "run": res.jobs[0].run, "startup_s": startup, "frame_phase_s": phase,
            "frames_per_hour": 3600 * res.stored / phase, "worker_cpu_s_per_frame": cpu / res.stored,
            "writer_store_s_per_frame": sum(store_s) / res.stored}


def _cpu_seconds() -> float:
    """CPU time (user + system) of the calling worker process so far."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def read_cost(header: Path, frames: tuple[int, int]) -> float:
    """Seconds per frame to read the export's frames (what every worker task does first)."""
    from labkit.io import recording

    rec = recording.open(header)
    t = time.perf_counter()
    for k in range(*frames):
        np.asarray(rec[k])
    dt = (time.perf_counter() - t) / (frames[1] - frames[0])
    rec.close()
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="Frames per run (from the contact frame on).")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--chunk", type=int, default=4, help="Frames per Dask task.")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from labkit.io.session import Session
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    tmp = Path(tempfile.mkdtemp(prefix="labkit_bench_reprocess_"))
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=50 + a.frames,
                        pre_trigger_frames=50)
    hp = record_impact(tmp / "drop", sequence_for("flat"), st, seed=1)
    frames = (50, 50 + a.frames)

    def session(name):
        s = Session.create(tmp / name)
        s.write_group("calibration/scale", {}, {"mm_per_px": st.mm_per_px})
        s.add_recording(hp)
        return s.path

    results = [plain_loop(session("plain.h5"), a.resolution, frames, cores)]
    for workers, threads, name in ((1, cores, "w1.h5"), (1, 1, "w1t1.h5"), (2, 1, "w2.h5")):
        r = cluster_run(session(name), workers, threads, a.resolution, frames, a.chunk)
        r["session"] = name
        results.append(r)
    alone = plain_loop(session("alone.h5"), a.resolution, frames, 1)
    alone["config"] = "reconstruct (1 thread)"
    pair = plain_pair((session("pair_a.h5"), session("pair_b.h5")), a.resolution, frames)
    ceiling = pair["frames_per_hour"] / alone["frames_per_hour"]
    vols = []
    for r, name in zip(results, ["plain.h5"] + [r.get("session") for r in results[1:]]):
        with Session(tmp / name).read() as f:
            g = next(iter(f["reconstruction/rec_00001"].values()))
            o = np.argsort(g["frame"][()])
            vols.append(g["volume_mm3"][()][o])
    same = all(np.allclose(v, vols[0], rtol=1e-4, equal_nan=True) for v in vols[1:])
    read_s = read_cost(hp, frames)
    plain, w1, w1t1, w2 = results
    vs_plain = w1["frames_per_hour"] / plain["frames_per_hour"]
    scaling = w2["frames_per_hour"] / w1t1["frames_per_hour"]
    print(f"{a.frames} frames at {a.resolution}^3, chunk {a.chunk}, bundled C model; {cores} cores "
          f"(load average {os.getloadavg()[0]:.1f} at the end)")
    print(f"{'configuration':<34} {'startup s':>9} {'frames s':>9} {'frames/h':>9} {'worker CPU s/frame':>18} "
          f"{'writer s/frame':>14}")
    for r in results + [alone, pair]:
        print(f"{r['config']:<34} {r['startup_s']:>9.1f} {r['frame_phase_s']:>9.1f} {r['frames_per_hour']:>9.0f} "
              f"{r.get('worker_cpu_s_per_frame', float('nan')):>18.3f} {r.get('writer_store_s_per_frame', float('nan')):>14.4f}")
    print(f"reprocess 1 worker / reconstruct: {vs_plain:.2f} (target >= 0.90)")
    print(f"2 workers / 1 worker of 1 thread: {scaling:.2f} (target >= 1.8); two plain 1-thread loops side by "
          f"side / one alone: {ceiling:.2f} (this machine's ceiling for two processes of this work)")
    print(f"same volumes in every session: {same}; frame read {1e3 * read_s:.1f} ms/frame")
    t_worker = w1t1["frame_phase_s"] / w1t1["frames"]
    t_writer = w2["writer_store_s_per_frame"]  # with several workers they measure, the writer only stores
    print("scaling model (1-thread workers of this machine's speed, one writer): frames per hour")
    model = {}
    for n in (1, 2, 8, 32, 128):
        fph = 3600 * min(n / t_worker, 1 / t_writer)
        model[n] = fph
        print(f"  {n:>4} workers: {fph:>10.0f}" + ("  (writer-bound)" if n / t_worker > 1 / t_writer else ""))
    out = {"frames": a.frames, "resolution": a.resolution, "chunk": a.chunk, "cores": cores, "runs": results,
           "reprocess_1_worker_over_reconstruct": vs_plain, "two_workers_over_one": scaling,
           "plain_alone_1_thread": alone, "plain_pair_1_thread": pair, "two_processes_ceiling": ceiling,
           "read_s_per_frame": read_s, "worker_s_per_frame_1_thread": t_worker, "writer_s_per_frame": t_writer,
           "model_frames_per_hour": model, "load_average_1min": os.getloadavg()[0], "same_volumes": same,
           "machine": f"{cores} cores, shared with other work (ratios only)"}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "reprocess.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
