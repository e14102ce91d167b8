"""Reprocess the recordings of many session files on a Dask cluster, frame by frame and resumably.

    result = reprocess(["a.h5", "b.h5"], model=None, variant="C", resolution=128, workers=2)

Workers read the exports and return per-frame results; the calling process (the Dask client) is
the only one that writes session files, one `Session.store_frames` transaction per finished task,
so HDF5 is never written concurrently and a frame is either wholly stored or not at all. What a session
holds complete is skipped (partial frames of format 1 files are dropped first and redone), so a
second call does nothing and an interrupted one continues where it stopped. A worker that dies
mid-task loses nothing: the scheduler hands its tasks to another worker and the client stores
each frame once when its result arrives (storing is idempotent besides).

Work is cut into tasks of `chunk` consecutive frames of one recording: each task calibrates the
sequence (substrate line, drop axis, crop: the same for every frame, as `reconstruct_recording`
does) and reconstructs its frames, so a larger chunk spends less on calibration and a smaller one
loses less when a worker dies.

The default cluster is a `distributed.LocalCluster` of `workers` processes with one thread each
(and one torch thread each). Any running scheduler works by address (`scheduler="tcp://host:8786"`),
e.g. one started by dask-jobqueue on a SLURM cluster (see notes/campaign.md); its workers must see
the exports, the model file and the mesh folder at the same paths.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import LabkitError, SessionError
from ..io.session import Session

DEFAULT_SECONDS_PER_FRAME_128 = 1.0  # s per frame at 128^3, one core, when no earlier run says better


@dataclass
class Job:
    """The frames of one recording of one session that a reprocess call would (re)do."""

    session: Path
    rec_id: str
    header: Path
    run: str
    frames: int                     # frames in the recording (or in the requested range)
    todo: list[int]                 # frame indices to (re)do
    partial: list[int] = field(default_factory=list)   # frames stored incompletely (to be redone)
    mesh_dir: Path | None = None
    first: int = 0                  # first frame of the requested range
    calibration: Any = None         # analysis.session_ops.Calibration: scale, crosstalk, dark level, sources
    settings: dict = field(default_factory=dict)  # the recording's stored options: substrate kind, line, liquid, dark

    @property
    def where(self) -> str:
        return f"reconstruction/{self.rec_id}/{self.run}"


@dataclass
class ReprocessResult:
    jobs: list[Job]
    stored: int                      # frames stored by this call
    seconds: float                   # wall time of this call
    summaries: dict[str, dict[str, dict]]   # session path -> rec_id -> sequence summary
    workers: int


def run_name(variant: str, model_sha256: str, resolution: int) -> str:
    """The run group's name, `VARIANT_MODELHASH_rRESOLUTION` (as `labkit reconstruct` names it)."""
    return f"{variant}_{model_sha256[:10]}_r{resolution}"


def plan(sessions: list[str | Path], model: str | Path | None = None, variant: str = "C", resolution: int = 128,
         frames: tuple[int, int] | None = None, mesh_root: str | Path | None = "auto",
         repair: bool = False) -> tuple[list[Job], Any]:
    """What a reprocess of `sessions` would do: one Job per recording with frames left; and the model.

    `mesh_root` "auto": meshes go to SESSION_STEM.meshes/<rec_id>/<run>/ beside each session file;
    None: no meshes. With `repair`, partial frames are dropped from the files now (one transaction
    per run); without, they are only counted (a dry run changes nothing).
    """
    from ..io import photron
    from ..recon.infer import load_model

    from ..analysis.reconstruct import check_resolution
    from ..analysis.session_ops import calibration_for, named

    check_resolution(resolution)
    m = load_model(model, variant)
    run = run_name(m.variant, m.sha256, resolution)
    jobs = []
    for sp in sessions:
        s = Session(sp)
        recs = s.recordings()
        if not recs:
            raise SessionError(f"{s.path}: no recordings registered; run 'labkit session ingest' first")
        for r in recs:
            header = s.export_path(r)
            try:
                n = len(photron.open(header))
            except LabkitError as exc:
                raise SessionError(f"{s.path}: {r['id']}: its export cannot be read ({exc})") from None
            a, b = frames or (0, n)
            if not 0 <= a < n or b <= a:
                raise LabkitError(f"{header}: frames {a}:{b} are outside the recording's {n} frames")
            b = min(b, n)
            try:
                cal = calibration_for(s, r["id"])  # checked before anything is computed
            except LabkitError as exc:
                raise named(exc, r["id"]) from None
            where = f"reconstruction/{r['id']}/{run}"
            st = s.frame_status(where)
            partial = sorted(st.partial)
            if repair and not st.clean:
                s.repair_run(where)
            todo = [i for i in range(a, b) if i not in st.complete]
            mesh_dir = None
            if mesh_root == "auto":
                mesh_dir = s.path.with_suffix(".meshes") / r["id"] / run
            elif mesh_root is not None:
                mesh_dir = Path(mesh_root) / s.path.stem / r["id"] / run
            jobs.append(Job(s.path, r["id"], header, run, b - a, todo, partial, mesh_dir, a, cal,
                            _worker_settings(s, r["id"], cal)))
    return jobs, m


def _worker_settings(s: Session, rec_id: str, cal) -> dict[str, Any]:
    """What `labkit reconstruct` would use for this recording beyond the calibration: the stored
    substrate kind and line row (--substrate-kind/--line-row), its liquid, and the dark level."""
    from ..analysis.session_ops import dark_level, liquid_of, recording_settings

    st = recording_settings(s, rec_id)
    dark, _ = dark_level(cal)
    line_row = st.get("line_row")
    return {"substrate_kind": st.get("substrate_kind") or "auto",
            "line_row": None if line_row is None or not math.isfinite(float(line_row)) else float(line_row),
            "liquid": liquid_of(s, rec_id).to_dict(), "dark": dark}


def estimate(jobs: list[Job], resolution: int, workers: int) -> dict[str, float]:
    """Rough wall time of a plan: median s/frame of earlier ok frames at this resolution, else a default.

    Returns {"seconds_per_frame", "frames", "seconds", "source"}; flagged frames cost far less
    than reconstructed ones, so this is an upper estimate when many frames are flagged.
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
    return {"seconds_per_frame": spf, "frames": n, "seconds": n * spf / max(workers, 1), "source": source}


# ------------------------------------------------------------------ worker side
_MODELS: dict[tuple[str, str], Any] = {}


def _worker_model(path: str, variant: str, threads: int):
    """The model, loaded once per worker process (keyed by path and variant)."""
    key = (path, variant)
    if key not in _MODELS:
        import torch

        torch.set_num_threads(threads)
        from ..recon.infer import load_model

        _MODELS[key] = load_model(path, variant)
    return _MODELS[key]


def reconstruct_chunk(header: str, model_path: str, variant: str, resolution: int, mm_per_px: float,
                      crosstalk: np.ndarray, dark: float, frames: list[int], mesh_dir: str | None,
                      evaluate: bool = True, threads: int = 1, mesh_format: str = "ply",
                      settings: dict | None = None) -> dict[str, Any]:
    """Worker task: reconstruct `frames` (consecutive indices) of one export; returns plain results.

    Returns {"frames": [FrameResult, ...], "V_GT_mm3": float, "pid": int}. Writes nothing but the
    meshes (one file per frame, named by frame, so a redone frame overwrites its own file).
    `settings`: the recording's substrate_kind, line_row, liquid (dict) and dark (None: from the data).
    """
    from ..liquids import Liquid
    from ..recon.pipeline import reconstruct_recording
    from ..synth.camera import load_truth

    st = dict(settings or {})
    if "dark" in st:
        dark = st["dark"]

    model = _worker_model(model_path, variant, threads)
    a, b = min(frames), max(frames) + 1
    skip = set(range(a, b)) - set(frames)
    truth = load_truth(header) if evaluate and Path(header).is_file() else None
    res = reconstruct_recording(header, model, mm_per_px, resolution, (a, b), mesh_dir, crosstalk, dark,
                                truth=truth, done=skip, mesh_format=mesh_format,
                                substrate_kind=st.get("substrate_kind", "auto"), line_row=st.get("line_row"),
                                **({"liquid": Liquid(**st["liquid"])} if st.get("liquid") else {}))
    meas = res.measurement.to_dict() if res.measurement else {}
    return {"frames": res.frames, "V_GT_mm3": meas.get("V_GT_mm3", float("nan")), "measurement": meas,
            "geometry": crop_geometry(res.crop) if res.crop is not None else {}, "pid": os.getpid()}


def crop_geometry(crop) -> dict[str, float]:
    """Where the model's world (x, z) in mm lies in a camera frame: the run attribute `geometry`.

    frame (col, row) = (axis_col, row0) + [[cos t, sin t], [sin t, -cos t]] @ (x, z) / mm_per_px,
    t = atan(slope) of the substrate line (x along it, z up from it).
    """
    return {"axis_col": float(crop.axis_col), "row0": float(crop.line.row_at(crop.axis_col)),
            "slope": float(crop.line.slope), "mm_per_px": float(crop.mm_per_px)}


def world_to_frame(geometry: dict[str, float], xz_mm: np.ndarray) -> np.ndarray:
    """(k, 2) world (x, z) mm -> (k, 2) frame (col, row) px with a run's `geometry` attribute."""
    t = math.atan(geometry["slope"])
    c, si = math.cos(t), math.sin(t)
    A = np.array([[c, si], [si, -c]]) / geometry["mm_per_px"]
    return np.asarray(xz_mm, float) @ A.T + np.array([geometry["axis_col"], geometry["row0"]])


# ------------------------------------------------------------------ client side
def _chunks(todo: list[int], size: int) -> list[list[int]]:
    out, cur = [], []
    for i in todo:
        if cur and (len(cur) == size or i != cur[-1] + 1):
            out.append(cur)
            cur = []
        cur.append(i)
    return out + ([cur] if cur else [])


def frame_row(fr) -> dict[str, Any]:
    """One FrameResult as the row stored in the session (units in the names; reason as text)."""
    return {"frame": int(fr.index), "t_s": float(fr.t_s), "ok": bool(fr.ok), "reason": str(fr.reason),
            "volume_mm3": float(fr.volume_mm3), "area_mm2": float(fr.area_mm2), "iou": float(fr.iou),
            "true_volume_mm3": float(fr.true_volume_mm3), "queries": int(fr.queries), "seconds": float(fr.seconds),
            "checks": int(fr.checks),
            **{k: float(fr.checks_values.get(k, float("nan"))) for k in ("reproj_iou", "depth_ratio", "volume_ratio")}}


def _store_measurement(session: Session, rec_id: str, meas: dict[str, Any], mm_per_px: float) -> None:
    """Write /measurements/<rec_id> from a worker's calibration when `labkit measure` has not."""
    if not meas:
        return
    try:
        session.read_group(f"measurements/{rec_id}")
        return
    except SessionError:
        pass
    arrays = {"beta": np.array(meas.get("beta", []), float).reshape(-1, 2),
              "contact_angles_deg": np.array(meas.get("contact_angles_deg", []), float).reshape(-1, 3)}
    attrs = {k: v for k, v in meas.items() if k not in ("beta", "contact_angles_deg")}
    attrs["mm_per_px"] = mm_per_px
    attrs["source"] = "labkit reprocess (calibration of the reconstruction)"
    session.write_group(f"measurements/{rec_id}", arrays, attrs)


def finish_run(session: Session, where: str, V_GT_mm3: float) -> dict[str, Any]:
    """Sequence metrics over every stored frame of a run, written to the run's attributes; returns them.

    delta_V = |V_GT - mean V| / V_GT and sigma_V = std(V) / V_GT over the reconstructed frames
    (the paper's definitions), mean 3D-IoU where truth existed.
    """
    from .. import jsonutil

    arrays, attrs = session.read_group(where)
    ok = arrays["ok"].astype(bool)
    vols = arrays["volume_mm3"][ok]
    V = float(V_GT_mm3) if V_GT_mm3 == V_GT_mm3 else float(attrs.get("V_GT_mm3", float("nan")))
    delta = float(abs(V - vols.mean()) / V) if len(vols) and np.isfinite(V) else float("nan")
    sigma = float(vols.std() / V) if len(vols) and np.isfinite(V) else float("nan")
    ious = arrays["iou"][ok] if "iou" in arrays else np.array([])
    ious = ious[np.isfinite(ious)]
    summary = {"frames": int(len(ok)), "reconstructed": int(ok.sum()), "flagged": int((~ok).sum()),
               "V_GT_mm3": V, "delta_V": delta, "sigma_V": sigma,
               "mean_iou": float(ious.mean()) if len(ious) else float("nan"),
               "seconds_per_frame": float(np.mean(arrays["seconds"][ok])) if ok.any() else float("nan")}
    with session.transaction() as f:
        g = f[where]
        for k in ("delta_V", "sigma_V", "mean_iou", "V_GT_mm3"):
            g.attrs[k] = summary[k]
        g.attrs["summary"] = jsonutil.dumps(summary)
    return summary


def _client(workers: int | None, scheduler: str | None):
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise LabkitError(f"--scheduler {scheduler}: no Dask scheduler answers there ({exc})") from None
    n = workers or max(1, (os.cpu_count() or 1))
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=40, env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    return Client(cluster), cluster


def reprocess(sessions: list[str | Path], model: str | Path | None = None, variant: str = "C",
              resolution: int = 128, workers: int | None = None, scheduler: str | None = None,
              frames: tuple[int, int] | None = None, chunk: int | None = None,
              mesh_root: str | Path | None = "auto", evaluate: bool = True,
              progress: Callable[[int, int], None] | None = None, client=None) -> ReprocessResult:
    """Reconstruct every frame not yet stored in `sessions` on a Dask cluster (see the module docstring).

    `progress(done, total)` is called as frames are stored (total over all sessions). `client`: an
    existing `distributed.Client` to use (then `workers`/`scheduler` are ignored and it is kept open).
    """
    from distributed import as_completed

    t0 = time.perf_counter()
    jobs, m = plan(sessions, model, variant, resolution, frames, mesh_root, repair=True)
    total = sum(len(j.todo) for j in jobs)
    opened = []
    stored = 0
    v_gt: dict[tuple[Path, str], float] = {}
    measured: set[tuple[Path, str]] = set()
    if progress:
        progress(0, total)
    if total:
        if client is None:
            client, cluster = _client(workers, scheduler)
            opened = [client] + ([cluster] if cluster is not None else [])
        nworkers = len(client.scheduler_info()["workers"]) or 1
        size = chunk or max(1, min(16, math.ceil(total / (4 * nworkers))))
        per_session = {p: Session(p) for p in {j.session for j in jobs}}
        futures = {}
        try:
            for j in jobs:
                cal = j.calibration
                for part in _chunks(j.todo, size):
                    fut = client.submit(reconstruct_chunk, str(j.header), str(m.path), m.variant, resolution,
                                        cal.mm_per_px, cal.crosstalk, cal.dark_counts, part,
                                        str(j.mesh_dir) if j.mesh_dir else None, evaluate,
                                        settings=j.settings, pure=False, retries=2)
                    futures[fut] = j
            from ..recon.pipeline import provenance as run_provenance

            for fut in as_completed(list(futures)):
                j = futures[fut]
                out = fut.result()
                s = per_session[j.session]
                v_gt[(j.session, j.rec_id)] = out["V_GT_mm3"]
                if (j.session, j.rec_id) not in measured:
                    measured.add((j.session, j.rec_id))
                    _store_measurement(s, j.rec_id, out["measurement"], j.calibration.mm_per_px)
                attrs = {**run_provenance(m, resolution, relpath=s.relpath), **j.calibration.to_dict(),
                         "V_GT_mm3": out["V_GT_mm3"], "geometry": out["geometry"],
                         "frames_requested": [j.first, j.first + j.frames]}
                # one transaction for the task's frames: each frame whole, and one file copy per task
                s.store_frames(j.where, [(frame_row(fr), fr.contours if fr.ok else None, fr.mesh_path or None)
                                         for fr in out["frames"]], run_attrs=attrs)
                stored += len(out["frames"])
                if progress:
                    progress(stored, total)
        finally:
            for obj in opened:
                obj.close()
    else:
        nworkers = workers or 1
    summaries: dict[str, dict[str, dict]] = {}
    for j in jobs:
        s = Session(j.session)
        try:
            s.read_group(j.where)
        except SessionError:
            continue
        V = v_gt.get((j.session, j.rec_id), float("nan"))
        summaries.setdefault(str(j.session), {})[j.rec_id] = {"run": j.run, **finish_run(s, j.where, V)}
    return ReprocessResult(jobs, stored, time.perf_counter() - t0, summaries, nworkers)
