"""Reprocess the recordings of many session files on local worker processes or a Dask cluster,
frame by frame and resumably.

    result = reprocess(["a.h5", "b.h5"], model=None, variant="C", resolution=128, workers=2)

Workers read the exports and return per-frame results; the calling process is the only one that
writes session files, buffering the finished tasks' frames as `labkit reconstruct` does
(`RunWriter.add`: one transaction per `COMMIT_EVERY_S` of results, each frame whole), so HDF5 is
never written concurrently and a frame is either wholly stored or not at all. What a session
holds complete is skipped (partial frames of format 1 files are dropped first and redone), so a
second call does nothing and an interrupted one continues where it stopped. A worker that dies
mid-task loses nothing: its tasks are run again (a new local pool, or another Dask worker) and
the caller stores each frame once when its result arrives (storing is idempotent besides).

Work is cut into tasks of `chunk` consecutive frames of one recording: each task calibrates the
sequence (substrate line, drop axis, crop: the same for every frame, as `reconstruct_recording`
does) and reconstructs its frames, so a larger chunk spends less on calibration and a smaller one
loses less when a worker dies.

Where the tasks run:
- one local worker (`workers` 1): in the calling process, one after the other, on every core
  (`in_process`);
- several local workers: a pool of `workers` processes (labkit.campaign.pool), the machine's cores
  shared among them; neither needs Dask;
- a running Dask scheduler by address (`scheduler="tcp://host:8786"`), e.g. one started by
  dask-jobqueue on a SLURM cluster (README.md, "Scaling out"), or a `distributed.Client` given;
  its workers must see the exports, the model file and the mesh folder at the same paths.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import LabkitError, SessionError
from ..io import store
from ..io.session import Session

DEFAULT_SECONDS_PER_FRAME_128 = 1.0  # s per frame at 128^3, one core, when no earlier run says better
# The scaling model of `estimate`, measured by benchmarks/bench_reprocess.py (2-core development
# machine, 128^3, bundled C): the client's single writer per stored frame (the HDF5 commit; the
# workers measure the surfaces when there are several), and a worker's start-up (interpreter,
# torch, model load) before its first frame.
WRITER_SECONDS_PER_FRAME = 0.012
WORKER_STARTUP_S = 4.0  # a Dask worker (interpreter, torch, model)
POOL_STARTUP_S = 3.0  # the local pool: its fork server's imports, then each worker's model and sequence
IN_PROCESS_STARTUP_S = 0.5  # one local worker: the model's load in the calling process
#: `estimate`'s start-up per place the tasks run
STARTUP_S = {"in_process": IN_PROCESS_STARTUP_S, "pool": POOL_STARTUP_S, "cluster": WORKER_STARTUP_S}
#: What the local pool's fork server imports once, so that its workers start without importing torch.
POOL_PRELOAD = ("torch", "labkit.campaign.reprocess", "labkit.recon.pipeline", "labkit.analysis.runs")


@dataclass
class Job:
    """The frames of one recording of one session that a reprocess call would (re)do, and how."""

    session: Path
    rec_id: str
    header: Path
    spec: Any                       # labkit.analysis.runs.RunSpec: names the run
    options: Any                    # labkit.recon.options.ReconOptions
    model_path: Path
    frames: int                     # frames in the recording (or in the requested range)
    todo: list[int]                 # frame indices to (re)do
    partial: list[int] = field(default_factory=list)   # frames stored incompletely (to be redone)
    mesh_dir: Path | None = None
    first: int = 0                  # first frame of the requested range
    calibration: Any = None         # analysis.session_ops.Calibration: scale, crosstalk, sources
    dark_source: str = ""
    model: Any = field(default=None, repr=False, compare=False)  # the plan's loaded model (not sent to workers)

    @property
    def run(self) -> str:
        return self.spec.name

    @property
    def variant(self) -> str:
        return self.spec.variant

    @property
    def where(self) -> str:
        return f"reconstruction/{self.rec_id}/{self.run}"


@dataclass
class ReprocessResult:
    jobs: list[Job]
    stored: int                      # frames stored by this call
    seconds: float                   # wall time of this call
    summaries: dict[str, dict[str, dict]]   # session path -> rec_id -> run summary (runs.summarize_run)
    workers: int
    notes: list[str] = field(default_factory=list)  # runs started beside runs of other settings
    # time.time() at which each worker process (by pid) began the frames of its first task: what
    # the call spent before is start-up (plan, processes, torch, model)
    first_started: dict[int, float] = field(default_factory=dict)


def plan(sessions: list[str | Path], model: str | Path | None = None, variant: str | None = None,
         resolution: int = 128, frames: tuple[int, int] | None = None, mesh_root: str | Path | None = "auto",
         repair: bool = False, carve: bool = True, scale_free: bool = True,
         mesh_format: str = "ply") -> list[Job]:
    """What a reprocess of `sessions` would do: one Job per recording, with the frames left.

    Each recording is reconstructed as `labkit reconstruct` would: `variant` None picks E for a
    mono recording and C for a colour one (runs.default_variant); its stored settings (scale,
    dark level, substrate kind and line, liquid) and `carve`/`scale_free` make the run's spec,
    which names the run. `mesh_root` "auto": meshes go to SESSION_STEM.meshes/<rec_id>/<run>/
    beside each session file; None: no meshes. With `repair`, partial frames are dropped from the
    files now (one transaction per run); without, they are only counted (a dry run changes
    nothing: settings are resolved without being stored).
    """
    from ..analysis.reconstruct import check_frames
    from ..analysis.runs import RunSpec, default_variant
    from ..analysis.session_ops import inputs_for, named, open_export
    from ..recon.infer import load_model
    from ..recon.levels import is_mono
    from ..recon.options import check_resolution

    check_resolution(resolution)
    models: dict[str, Any] = {}
    jobs = []
    for sp in sessions:
        s = Session(sp)
        recs = s.recordings()
        if not recs:
            raise SessionError(f"{s.path}: no recordings registered; run 'labkit session ingest' first")
        for r in recs:
            rid = r["id"]
            try:
                rec = open_export(s, rid)
                n = len(rec)
                check_frames(frames, n, rid)
                inp = inputs_for(s, rid, "reprocess")  # checked before anything is computed
                v = variant or (None if model is not None else default_variant(rec))
                key = f"{model}|{v}"
                if key not in models:
                    models[key] = load_model(model, v or "C")
                m = models[key]
                options = inp.options(resolution, carve, scale_free, mesh_format)
                spec = RunSpec.build(m, options, inp.calibration, is_mono(rec), inp.dark_source,
                                     relpath=s.relpath)
            except LabkitError as exc:
                raise named(exc, rid) from None
            a, b = frames or (0, n)
            b = min(b, n)
            where = f"reconstruction/{rid}/{spec.name}"
            st = s.frame_status(where)
            partial = sorted(st.partial)
            if repair and not st.clean:
                s.repair_run(where)
            todo = [i for i in range(a, b) if i not in st.complete]
            mesh_dir = None
            if mesh_root == "auto":
                mesh_dir = s.path.with_suffix(".meshes") / rid / spec.name
            elif mesh_root is not None:
                mesh_dir = Path(mesh_root) / s.path.stem / rid / spec.name
            jobs.append(Job(s.path, rid, Path(rec.header_path), spec, options, Path(m.path), b - a, todo, partial,
                            mesh_dir, a, inp.calibration, inp.dark_source, m))
    return jobs


def estimate(jobs: list[Job], resolution: int, workers: int, where: str = "pool") -> dict[str, float]:
    """Rough wall time of a plan on `workers` workers, from the scaling model of
    benchmarks/bench_reprocess.py: the start-up once (`STARTUP_S[where]`, `where` one of
    "in_process", "pool", "cluster": the model's load alone when the tasks run in process), then
    per frame the larger of a worker's share (s/frame / workers) and the single writer's cost
    (`WRITER_SECONDS_PER_FRAME`).
    s/frame is the median of earlier ok frames at this resolution, else a default.

    Returns {"seconds_per_frame", "frames", "seconds", "source", "writer_bound"}; flagged frames
    cost far less than reconstructed ones, so this is an upper estimate when many are flagged.
    """
    seen = []
    for path in sorted({j.session for j in jobs}):
        s = Session(path)
        with s.read() as f:
            for j in (j for j in jobs if j.session == path):
                g = f.get(j.where)
                if g is not None and "seconds" in g and "ok" in g:
                    ok = g["ok"][()].astype(bool)
                    seen.extend(g["seconds"][()][ok].tolist())
    if seen:
        spf, source = float(np.median(seen)), f"median of {len(seen)} earlier frames"
    else:
        spf, source = DEFAULT_SECONDS_PER_FRAME_128 * (resolution / 128) ** 2, "default for this resolution"
    n = sum(len(j.todo) for j in jobs)
    share = spf / max(workers, 1)
    per_frame = max(share, WRITER_SECONDS_PER_FRAME)
    if where not in STARTUP_S:
        raise ValueError(f"where must be one of {', '.join(STARTUP_S)}, got {where!r}")
    startup = STARTUP_S[where]
    return {"seconds_per_frame": spf, "frames": n, "seconds": (startup + n * per_frame) if n else 0.0,
            "source": source, "writer_bound": share < WRITER_SECONDS_PER_FRAME}


# ------------------------------------------------------------------ worker side
_MODELS: dict[tuple[str, str], Any] = {}
_PREPARED: dict[tuple, Any] = {}  # the last few prepared sequences of this worker, by what decides them
_PREPARED_KEEP = 4


def _prepared_key(header: str, model, options, mm_per_px: float, crosstalk) -> tuple:
    """What a prepared sequence depends on: the export (path, size and time of its header file),
    the model's digest, the options, the scale and the crosstalk matrix."""
    st = os.stat(header)
    ct = None if crosstalk is None else np.asarray(crosstalk, dtype=float).tobytes()
    return (os.path.realpath(header), st.st_size, st.st_mtime_ns, model.sha256, repr(options), float(mm_per_px), ct)


def _worker_model(path: str, variant: str, threads: int):
    """The model, loaded once per worker process (keyed by path and variant); torch set to
    `threads` threads for the task that asks; the process's allocator tuned (`roomy_malloc`)."""
    import torch

    from ..recon.device import roomy_malloc

    roomy_malloc()

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    key = (path, variant)
    if key not in _MODELS:
        from ..recon.infer import load_model

        _MODELS[key] = load_model(path, variant)
    return _MODELS[key]


def reconstruct_chunk(header: str, model_path: str, variant: str, options, mm_per_px: float,
                      crosstalk: np.ndarray | None, frames: list[int], mesh_dir: str | None,
                      threads: int = 1, alpha_deg: float | None = None, measure: bool = True) -> dict[str, Any]:
    """Worker task: reconstruct `frames` (consecutive indices) of one export with `options`
    (labkit.recon.options.ReconOptions); returns plain results.

    Returns {"frames": [FrameResult, ...], "described": PreparedSequence.describe(), "pid": int,
    "started": time.time() when the frames' work began (the model loaded),
    "surfaces": {frame: FrameSurface or None}, "notes": [str]}: each frame's surface quantities
    measured here from its mesh (labkit.analysis.runs.measure_surface, `alpha_deg` the grooves'
    azimuth), exactly as `labkit reconstruct` measures them, so the single writer only stores.
    The sequence's preparation (calibration, drop measurement, view: about two frames' work) is
    kept per worker and reused by its next tasks of the same recording and settings. Writes
    nothing but the meshes under `mesh_dir` (one file per frame, named by frame, so a redone
    frame overwrites its own file); without `mesh_dir` no file at all (the frames are measured
    from their meshes in memory). With `measure` False the frames are not measured here:
    "surfaces" is absent and "meshes" holds {frame: trimesh.Trimesh}, for a client that
    measures them itself (beside a lone worker the client is otherwise idle).
    """
    from ..analysis.runs import measure_surface
    from ..recon.pipeline import reconstruct_recording

    model = _worker_model(model_path, variant, threads)
    started = time.time()  # the worker's start-up (interpreter, torch, model) is behind it
    a, b = min(frames), max(frames) + 1
    skip = set(range(a, b)) - set(frames)
    described: dict = {}
    surfaces: dict[int, Any] = {}
    meshes: dict[int, Any] = {}
    notes: list[str] = []
    key = _prepared_key(header, model, options, mm_per_px, crosstalk)

    def keep(prep):  # the next task of this recording on this worker skips the preparation
        described.update(prep.describe())
        _PREPARED.pop(key, None)
        _PREPARED[key] = prep
        while len(_PREPARED) > _PREPARED_KEEP:
            _PREPARED.pop(next(iter(_PREPARED)))

    def measured(fr):  # each frame's mesh is in memory during this call only
        if measure:
            surfaces[fr.index] = measure_surface(fr, fr.mesh, described.get("setup") or {}, options.resolution,
                                                 alpha_deg, notes)
        elif fr.mesh is not None and len(fr.mesh.faces):
            meshes[fr.index] = fr.mesh

    res = reconstruct_recording(header, model, mm_per_px, options, crosstalk=crosstalk, frames=(a, b),
                                out_dir=mesh_dir, done=skip, prepared=_PREPARED.get(key), on_setup=keep,
                                on_frame=measured)
    out = {"frames": res.frames, "described": described, "pid": os.getpid(), "notes": notes, "started": started}
    return {**out, "surfaces": surfaces} if measure else {**out, "meshes": meshes}


# ------------------------------------------------------------------ client side
def _chunks(todo: list[int], size: int) -> list[list[int]]:
    out, cur = [], []
    for i in todo:
        if cur and (len(cur) == size or i != cur[-1] + 1):
            out.append(cur)
            cur = []
        cur.append(i)
    return out + ([cur] if cur else [])


DASK_EXTRA = 'pip install "labkit[dask]"'


def require_distributed() -> None:
    """Raise a one-line LabkitError naming the extra to install when dask.distributed cannot be
    imported (the plain `pip install labkit` leaves it out): a reprocess on a scheduler needs it,
    local workers do not."""
    try:
        import distributed  # noqa: F401
    except ImportError as exc:
        if isinstance(exc, ModuleNotFoundError) and (exc.name or "").split(".")[0] in ("distributed", "dask"):
            raise LabkitError(f"labkit reprocess --scheduler needs Dask's distributed scheduler, which is not "
                              f"installed (the plain install leaves it out; local --workers do not need it): "
                              f"{DASK_EXTRA}") from None
        # installed but broken: a dependency missing, dask and distributed of different releases
        raise LabkitError(f"labkit reprocess: Dask's distributed does not import ({exc}); reinstall it: "
                          f"{DASK_EXTRA}") from None


def in_process(workers: int | None, scheduler: str | None, client=None) -> bool:
    """Whether a reprocess runs its tasks in the calling process: one local worker (`workers` 1, or
    None on a one-core machine) and no scheduler or client given. A cluster of one worker would
    only add its start-up (3-5 s: a scheduler, a nanny, a worker process importing torch) and
    its event loops, which interrupt a worker using every core; the tasks, the single writer and
    resuming are the same, and Dask is not needed."""
    return client is None and not scheduler and (workers or os.cpu_count() or 1) == 1


def needs_dask(scheduler: str | None, client=None) -> bool:
    """Whether a reprocess runs on Dask: on a scheduler's cluster, or on a client given. Local
    workers are a process pool (labkit.campaign.pool) and one local worker runs in process, so
    neither needs Dask installed."""
    return client is not None or bool(scheduler)


def _client(scheduler: str):
    """A Dask client of the running scheduler at `scheduler` (an address)."""
    require_distributed()
    from distributed import Client

    try:
        return Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise LabkitError(f"--scheduler {scheduler}: no Dask scheduler answers there ({exc})") from None


def local_cluster(workers: int):
    """(client, cluster): a Dask LocalCluster of `workers` one-thread processes on this machine,
    set up for reconstruction tasks; for trying the cluster path without a cluster (a client to
    pass to `reprocess`, benchmarks/bench_reprocess.py). `reprocess` itself runs local workers
    as a process pool."""
    require_distributed()
    import dask
    from distributed import Client, LocalCluster

    # a worker's statistical profiler takes the GIL every 10 ms to walk the task's stack: time taken
    # from a task that uses its core fully (the nannies pass this setting on to their workers)
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40, env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    return Client(cluster), cluster


def reprocess(sessions: list[str | Path], model: str | Path | None = None, variant: str | None = None,
              resolution: int = 128, workers: int | None = None, scheduler: str | None = None,
              frames: tuple[int, int] | None = None, chunk: int | None = None,
              mesh_root: str | Path | None = "auto", progress: Callable[[int, int], None] | None = None,
              client=None, carve: bool = True, scale_free: bool = True,
              mesh_format: str = "ply", threads: int | None = None) -> ReprocessResult:
    """Reconstruct every frame not yet stored in `sessions` (see the module docstring).

    Each run is stored through labkit.analysis.runs.RunWriter, as `labkit reconstruct` stores it:
    the same spec gives the same run, rows, attributes and summary. `progress(done, total)` is
    called as frames are stored (total over all sessions). `client`: an existing
    `distributed.Client` to use (then `workers`/`scheduler` are ignored and it is kept open).
    Ctrl-C stores what had arrived, writes every touched run's summary and raises
    labkit.analysis.reconstruct.RunInterrupted. On a scheduler without dask.distributed it raises a
    LabkitError naming the extra, before any work (local workers do not need it). `threads`:
    torch threads per task; by default local workers share this machine's cores (2 cores, 1
    worker: 2 threads, as `labkit reconstruct` uses them) and a given client or scheduler gets 1
    per task.
    """
    if needs_dask(scheduler, client):
        require_distributed()
    if threads is not None and threads < 1:
        raise LabkitError(f"threads {threads}: must be at least 1")
    with contextlib.ExitStack() as claims:  # a second reprocess of a session is refused, not run twice
        for p in sorted({Path(p).resolve() for p in sessions}):
            if p.exists():
                claims.enter_context(store.claim(p, "reprocess"))
        return _reprocess(sessions, model, variant, resolution, workers, scheduler, frames, chunk, mesh_root,
                          progress, client, carve, scale_free, mesh_format, threads)


def _reprocess(sessions, model, variant, resolution, workers, scheduler, frames, chunk, mesh_root, progress, client,
               carve, scale_free, mesh_format, threads) -> ReprocessResult:
    """`reprocess` with its sessions claimed."""
    from ..analysis.reconstruct import RunInterrupted
    from ..analysis.runs import RunWriter

    t0 = time.perf_counter()
    if client is None and not scheduler and not in_process(workers, scheduler, client):
        from .pool import start_server

        start_server(POOL_PRELOAD)  # the local pool's imports of torch run beside the plan
    jobs = plan(sessions, model, variant, resolution, frames, mesh_root, repair=True, carve=carve,
                scale_free=scale_free, mesh_format=mesh_format)
    total = sum(len(j.todo) for j in jobs)
    per_session = {p: Session(p) for p in {j.session for j in jobs}}
    writers: dict[int, RunWriter] = {}
    notes: list[str] = []
    for k, j in enumerate(jobs):
        if not j.todo:
            continue
        w = RunWriter(per_session[j.session], j.rec_id, j.spec, (j.first, j.first + j.frames))
        w.begin()
        notes += [f"{j.session.name} {j.rec_id}: {n}" for n in w.notes]
        writers[k] = w
    opened = []
    stored = 0
    described: set[int] = set()
    interrupted = False
    nworkers = workers or 1
    first_started: dict[int, float] = {}
    if progress:
        progress(0, total)

    def store_task(k: int, out: dict) -> None:
        nonlocal stored
        w = writers[k]
        if "started" in out:
            first_started[out["pid"]] = min(first_started.get(out["pid"], math.inf), out["started"])
        if k not in described:
            described.add(k)
            w.describe(out["described"])
        # buffered: committed with the frames of the last COMMIT_EVERY_S (a commit's fixed part,
        # 20-25 ms, would otherwise be paid per task), each frame whole, measured by the worker
        w.notes += out.get("notes") or []
        if "surfaces" in out:
            surfaces = [out["surfaces"].get(fr.index) for fr in out["frames"]]
        else:
            surfaces = [w.surface_of(fr, mesh=out["meshes"].get(fr.index)) for fr in out["frames"]]
        for fr, surface in zip(out["frames"], surfaces):
            w.add(fr, surface)
        stored += len(out["frames"])
        if progress:
            progress(stored, total)

    def tasks(size: int):
        for k, j in enumerate(jobs):
            cal = j.calibration
            ct = None if j.spec.crosstalk is None else cal.crosstalk
            for part in _chunks(j.todo, size):
                yield k, (str(j.header), str(j.model_path), j.variant, j.options, cal.mm_per_px, ct, part,
                          str(j.mesh_dir) if j.mesh_dir else None)

    try:
        if total and in_process(workers, scheduler, client):
            # one local worker: its tasks run here, one after the other, on every core
            threads = threads or os.cpu_count() or 1
            for j in jobs:  # the plan has loaded and checked the models: the tasks use them
                if j.model is not None:
                    _MODELS.setdefault((str(j.model_path), j.variant), j.model)
            for k, args in tasks(chunk or 16):
                store_task(k, reconstruct_chunk(*args, threads, writers[k].alpha_deg, True))
        elif total and client is None and not scheduler:
            # local workers: a pool of processes, each measuring its own frames (labkit.campaign.pool)
            from .pool import run_tasks

            nworkers = workers or os.cpu_count() or 1
            threads = threads or max(1, (os.cpu_count() or 1) // nworkers)
            size = chunk or max(1, min(16, math.ceil(total / (4 * nworkers))))
            todo = list(tasks(size))
            run_tasks(reconstruct_chunk, [(*args, threads, writers[k].alpha_deg, True) for k, args in todo], nworkers,
                      lambda i, out: store_task(todo[i][0], out), preload=POOL_PRELOAD)
        elif total:
            if client is None:
                client = _client(scheduler)
                opened = [client]
            nworkers = len(client.scheduler_info()["workers"]) or 1
            threads = threads or 1
            # the workers measure their frames' surfaces, so the single writer only stores; beside a
            # lone worker of fewer threads than this machine has cores the client has time to spare,
            # and measuring there runs in parallel (a lone worker given every core measures itself,
            # as `labkit reconstruct` does, rather than share its cores with the client)
            measure = nworkers > 1 or threads >= (os.cpu_count() or 1)
            from distributed import as_completed

            size = chunk or max(1, min(16, math.ceil(total / (4 * nworkers))))
            futures = {client.submit(reconstruct_chunk, *args, threads, writers[k].alpha_deg, measure, pure=False,
                                     retries=2): k for k, args in tasks(size)}
            for fut in as_completed(list(futures)):
                store_task(futures[fut], fut.result())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for obj in opened:
            try:
                obj.close()
            except Exception:  # noqa: BLE001  (closing a cluster after Ctrl-C may fail; the data is stored)
                pass
        summaries: dict[str, dict[str, dict]] = {}
        for k, j in enumerate(jobs):
            s = per_session[j.session]
            if k in writers:
                summary = writers[k].finish()
            else:
                try:
                    s.read_group(j.where)
                except SessionError:
                    continue
                from ..analysis.runs import summarize_run

                summary = summarize_run(s, j.where)
            summaries.setdefault(str(j.session), {})[j.rec_id] = summary
    if interrupted:
        raise RunInterrupted({f"{Path(sp).name} {rid}": d for sp, recs in summaries.items() for rid, d in recs.items()})
    return ReprocessResult(jobs, stored, time.perf_counter() - t0, summaries, nworkers, notes, first_started)
