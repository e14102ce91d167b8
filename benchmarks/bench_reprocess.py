"""Benchmark: `labkit reprocess` throughput against the plain `labkit reconstruct` loop, same run.

One simulated impact export (rendered by labkit's camera model) is registered in one fresh session
file per configuration, and the same frames are reconstructed with the bundled C model by:

- `reconstruct`: labkit.analysis.reconstruct in a process of its own, torch on every core (what
  `labkit reconstruct` does);
- `reprocess --workers 1`: one local worker, whose tasks run in the calling process on every core
  (no cluster: labkit.campaign.reprocess.in_process), and the same with one thread; each in a
  fresh process, as the plain loop, so that neither starts warmer;
- a Dask LocalCluster of one worker of one thread (its client measures the frames' surfaces on
  the other core) and of two such workers (`--workers 2` on 2 cores): the scaling pair.

Throughput is frames per hour of wall time over the frame phase (first frame started or first task
submitted, to the command's return: the last commit and the summary written); the cluster's
start-up and model load are reported apart.
Targets: `reprocess --workers 1` within 10 % of `reconstruct`, 2 workers >= 1.8x one worker of one
thread. All runs must store the same volumes. The reference for the second: two plain loops of
one thread side by side against one alone, what two processes of this work get from this
machine at all. The machine's speed drifts by 20-40 % over minutes, so every configuration is run
once per round (`--repeats` rounds) and the ratios are taken within a round; the medians and
ranges are reported.

The scaling model printed at the end is what `labkit reprocess --dry-run` assumes: a worker costs
its start-up (interpreter, torch, model) once and `s/frame` per frame, the single writer in the
client costs `writer s/frame` per stored frame (measured here around RunWriter.store; with
several workers the workers measure the surfaces and the writer only stores), and the frames are
read by the workers (read s/frame, measured on the export alone). N workers deliver
min(N / worker s/frame, 1 / writer s/frame) frames per second, the writer's cost taken from the
2-worker run of the last round.
Writes benchmarks/results/reprocess.json.

    python benchmarks/bench_reprocess.py [--frames 24] [--resolution 128] [--chunk 4] [--repeats 3]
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
end = time.perf_counter()  # the last commit and the summary written
print(json.dumps({"startup_s": startup, "stamps": stamps, "end": end}))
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
    phase = d["end"] - st[0]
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
        d = json.loads(out.strip().splitlines()[-1])
        st = d["stamps"]
        rates.append(3600 * (len(st) - 1) / (d["end"] - st[0]))
        n += len(st) - 1
    return {"config": "2 x reconstruct (1 thread) side by side", "workers": 0, "threads": 1, "frames": n,
            "startup_s": float("nan"), "frame_phase_s": float("nan"), "frames_per_hour": sum(rates)}


def cluster_run(session_path: Path, workers: int, threads: int, resolution: int, frames: tuple[int, int],
                chunk: int) -> dict:
    from labkit.analysis import runs
    from labkit.campaign.reprocess import local_cluster, reprocess

    t0 = time.perf_counter()
    client, cluster = local_cluster(workers)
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
        stamps.append(time.perf_counter())  # the last commit and the summaries written
        cpu = sum(client.run(_cpu_seconds).values()) - cpu0
    finally:
        runs.RunWriter.store, runs.RunWriter.surface_of = original, surface
        client.close()
        cluster.close()
    phase = stamps[-1] - t_submit
    return {"config": f"Dask LocalCluster, {workers} worker(s) x {threads} thread", "workers": workers,
            "threads": threads, "frames": res.stored, "run": res.jobs[0].run, "startup_s": startup,
            "frame_phase_s": phase, "frames_per_hour": 3600 * res.stored / phase,
            "worker_cpu_s_per_frame": cpu / res.stored, "writer_store_s_per_frame": sum(store_s) / res.stored}


IN_PROCESS = r"""
import importlib, json, resource, sys, time
from pathlib import Path
import torch
from labkit.analysis import runs
from labkit.recon.infer import resolve_model
rp = importlib.import_module("labkit.campaign.reprocess")
threads, workers = int(sys.argv[4]), int(sys.argv[6])
t0 = time.perf_counter()
if workers == 1:  # the model's load: start-up, as for a cluster (a pool's workers load theirs in its phase)
    rp._worker_model(str(resolve_model(None, "C")), "C", threads)
startup = time.perf_counter() - t0
stamps, store_s = [], []
original = runs.RunWriter.store
def timed_store(self, frames_, surfaces=None):
    t = time.perf_counter()
    original(self, frames_, surfaces)
    store_s.append(time.perf_counter() - t)
runs.RunWriter.store = timed_store
r0 = resource.getrusage(resource.RUSAGE_SELF)
t_submit, wall_submit = time.perf_counter(), time.time()
res = rp.reprocess([Path(sys.argv[1])], None, "C", int(sys.argv[2]), workers=workers, frames=tuple(json.loads(sys.argv[3])),
                   chunk=int(sys.argv[5]), mesh_root=None, threads=threads,
                   progress=lambda d, n: stamps.append(time.perf_counter()))
end = time.perf_counter()  # the last commit and the summaries written
r1 = resource.getrusage(resource.RUSAGE_SELF)
cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
print(json.dumps({"startup_s": startup, "phase": end - t_submit, "stored": res.stored, "run": res.jobs[0].run,
                  "cpu": cpu, "store_s": sum(store_s), "stamps": stamps, "t_submit": t_submit, "end": end,
                  "first_started": t_submit + min(res.first_started.values()) - wall_submit}))
"""


def in_process_run(session_path: Path, threads: int, resolution: int, frames: tuple[int, int], chunk: int,
                   workers: int = 1) -> dict:
    """`labkit reprocess --workers N` in a fresh process, as the plain loop's, so neither is warmer
    than the other. N = 1: the tasks run in that process (no pool, the model loaded before the
    phase as start-up); N > 1: a pool of N one-thread processes (labkit.campaign.pool), whose
    start-up (interpreter, torch, the model) is inside the phase. "steady_frames_per_hour" counts
    every frame from the moment the first task's frames began (the first worker ready; a later
    one's start-up stays inside) to the return: what a long campaign gets once started."""
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)
    cmd = [sys.executable, "-c", IN_PROCESS, str(session_path), str(resolution), json.dumps(list(frames)),
           str(threads), str(chunk), str(workers)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, check=True)
    d = json.loads(r.stdout.strip().splitlines()[-1])
    n = d["stored"]
    first = d["first_started"]
    kind = "in process" if workers == 1 else "local pool"
    return {"config": f"reprocess --workers {workers}, {kind}, {threads} thread(s)", "workers": workers,
            "threads": threads, "frames": n, "run": d["run"], "startup_s": d["startup_s"],
            "frame_phase_s": d["phase"], "frames_per_hour": 3600 * n / d["phase"],
            "steady_frames_per_hour": 3600 * n / (d["end"] - first), "startup_in_phase_s": first - d["t_submit"],
            # a pool's workers are not this process's children (the fork server's): their CPU is not counted
            "worker_cpu_s_per_frame": d["cpu"] / n if workers == 1 else float("nan"),
            "writer_store_s_per_frame": d["store_s"] / n}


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
    ap.add_argument("--out", type=Path, default=HERE / "results" / "reprocess.json", help="The JSON written.")
    ap.add_argument("--repeats", type=int, default=3, help="Rounds of every configuration, interleaved (the "
                    "machine's speed drifts; ratios are taken within a round).")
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

    import torch

    def one_repeat(k: int) -> dict:
        torch.set_num_threads(cores)
        r = {"plain": plain_loop(session(f"plain{k}.h5"), a.resolution, frames, cores)}
        r["inproc"] = in_process_run(session(f"ip{k}.h5"), cores, a.resolution, frames, a.chunk)
        r["inproc1"] = in_process_run(session(f"ip1{k}.h5"), 1, a.resolution, frames, a.chunk)
        r["pool2"] = in_process_run(session(f"pool2{k}.h5"), 1, a.resolution, frames, a.chunk, workers=2)
        torch.set_num_threads(cores)
        for workers, key in ((1, "dask1"), (2, "dask2")):
            r[key] = cluster_run(session(f"{key}_{k}.h5"), workers, 1, a.resolution, frames, a.chunk)
        r["alone"] = plain_loop(session(f"alone{k}.h5"), a.resolution, frames, 1)
        r["alone"]["config"] = "reconstruct (1 thread)"
        r["pair"] = plain_pair((session(f"pa{k}.h5"), session(f"pb{k}.h5")), a.resolution, frames)
        fph = {key: v["frames_per_hour"] for key, v in r.items()}
        r["ratios"] = {"workers1_over_reconstruct": fph["inproc"] / fph["plain"],
                       "two_workers_over_one": fph["pool2"] / fph["inproc1"],
                       "two_workers_over_one_steady": r["pool2"]["steady_frames_per_hour"]
                       / r["inproc1"]["steady_frames_per_hour"],
                       "two_dask_workers_over_one": fph["dask2"] / fph["dask1"],
                       "two_dask_workers_over_one_in_process": fph["dask2"] / fph["inproc1"],
                       "two_processes_ceiling": fph["pair"] / fph["alone"]}
        return r

    reps = [one_repeat(k) for k in range(a.repeats)]
    with Session(tmp / "plain0.h5").read() as f:
        g = next(iter(f["reconstruction/rec_00001"].values()))
        ref = g["volume_mm3"][()][np.argsort(g["frame"][()])]
    same = True
    for p in tmp.glob("*.h5"):
        with Session(p).read() as f:
            g = next(iter(f["reconstruction/rec_00001"].values()))
            v = g["volume_mm3"][()][np.argsort(g["frame"][()])]
            same &= bool(np.allclose(v, ref, rtol=1e-4, equal_nan=True))
    read_s = read_cost(hp, frames)
    med = {k: float(np.median([r["ratios"][k] for r in reps])) for k in reps[0]["ratios"]}
    print(f"{a.frames} frames at {a.resolution}^3, chunk {a.chunk}, bundled C model; {cores} cores; {a.repeats} "
          f"repeat(s), the configurations interleaved (load average {os.getloadavg()[0]:.1f} at the end)")
    print(f"{'configuration':<50} {'startup s':>9} {'frames s':>9} {'in it':>6} {'frames/h':>9} {'steady':>7} "
          f"{'CPU s/frame':>11} {'writer s/frame':>14}")
    for k, r in enumerate(reps):
        print(f"repeat {k + 1}")
        for key in ("plain", "inproc", "inproc1", "pool2", "dask1", "dask2", "alone", "pair"):
            x = r[key]
            print(f"  {x['config']:<48} {x['startup_s']:>9.1f} {x['frame_phase_s']:>9.1f} "
                  f"{x.get('startup_in_phase_s', float('nan')):>6.1f} {x['frames_per_hour']:>9.0f} "
                  f"{x.get('steady_frames_per_hour', float('nan')):>7.0f} "
                  f"{x.get('worker_cpu_s_per_frame', float('nan')):>11.3f} "
                  f"{x.get('writer_store_s_per_frame', float('nan')):>14.4f}")
    print("(startup s: before the phase; in it: start-up inside the phase, to the first task's frames; steady: "
          "frames per hour from then on)")

    def span(key):
        v = [r["ratios"][key] for r in reps]
        return f"median {med[key]:.2f} ({min(v):.2f}-{max(v):.2f})"
    print(f"reprocess --workers 1 / reconstruct: {span('workers1_over_reconstruct')} (target >= 0.90)")
    print(f"--workers 2 (local pool) / --workers 1 of 1 thread (in process), once started: "
          f"{span('two_workers_over_one_steady')} (target >= 1.8)")
    print(f"  the same over the whole phase, the pool's start-up included: {span('two_workers_over_one')}")
    print(f"Dask LocalCluster, 2 workers / 1 worker (the client measuring its surfaces on the other core): "
          f"{span('two_dask_workers_over_one')}; 2 Dask workers / 1 worker in process: "
          f"{span('two_dask_workers_over_one_in_process')}")
    print(f"two plain 1-thread loops side by side / one alone: {span('two_processes_ceiling')} "
          f"(this machine's ceiling for two processes of this work)")
    print(f"same volumes in every session: {same}; frame read {1e3 * read_s:.1f} ms/frame")

    w1t1, w2 = reps[-1]["inproc1"], reps[-1]["pool2"]
    t_worker = w1t1["frame_phase_s"] / w1t1["frames"]
    t_writer = w2["writer_store_s_per_frame"]  # with several workers they measure, the writer only stores
    print("scaling model (1-thread workers of this machine's speed, one writer): frames per hour")
    model = {}
    for n in (1, 2, 8, 32, 128):
        fph = 3600 * min(n / t_worker, 1 / t_writer)
        model[n] = fph
        print(f"  {n:>4} workers: {fph:>10.0f}" + ("  (writer-bound)" if n / t_worker > 1 / t_writer else ""))
    out = {"frames": a.frames, "resolution": a.resolution, "chunk": a.chunk, "cores": cores, "repeats": reps,
           "median_ratios": med, "read_s_per_frame": read_s, "worker_s_per_frame_1_thread": t_worker, "writer_s_per_frame": t_writer,
           "model_frames_per_hour": model, "load_average_1min": os.getloadavg()[0], "same_volumes": same,
           "machine": f"{cores} cores, shared with other work (ratios only)"}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
