"""Session store: commit time per frame as a run grows, against the copy-on-commit reference.

    python benchmarks/bench_store.py                      # 10 ... 50,000 frames, prints a table
    python benchmarks/bench_store.py --sizes 10 1000      # quicker

For each size N a run is filled with N frames (each a copy of a frame reconstructed at the start
with the bundled C: its row of every surface quantity and its four sections, as `labkit
reconstruct` stores them; built in batches of 1,000 frames per commit), then `--commits`
single-frame commits are timed (`Session.store_frame`: one transaction each, fsync included).
The reference in the same run is what labkit did before the page journal: copy the whole file,
change the copy, fsync, rename over the original; its time is measured on the same file right
after. Then `--batch-commits` commits of k frames each are timed, k the frames `labkit
reconstruct` gathers into one commit (labkit.analysis.runs.COMMIT_EVERY_S over the measured time
of reconstructing one frame at 128^3 with the bundled C model on this machine). The store's share
of a run at 20,000 frames: commit time over the frames' reconstruction time, for one commit per
frame, for the batched commits and for `labkit reprocess`'s commits of one task (16 frames).
Writes benchmarks/results/store.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

HERE = Path(__file__).resolve().parent
WHERE = "reconstruction/rec_00001/C_bench_r128"
#: frames per task of `labkit reprocess` on a recording of 20,000 frames (its chunk rule's cap)
REPROCESS_TASK = 16


#: a frame as labkit stores it, filled in by `_recon_seconds_per_frame` from a real reconstruction
#: (its row with every surface quantity, and its four sections); the synthetic stand-in below is
#: used only when that frame has no mesh to measure
_TEMPLATE: dict = {}
#: where the template's frames say their meshes are (a path of a real run's length; not written)
_MESHES = Path(tempfile.gettempdir()) / "labkit_bench_store" / "meshes" / "rec_00001"


def _frame(i: int):
    """Frame i: the template frame's row and sections, with i as its index and a jittered volume."""
    rng = np.random.default_rng(i)
    if _TEMPLATE:
        row = dict(_TEMPLATE["row"], frame=i, t_s=i / 7500,
                   volume_mm3=_TEMPLATE["row"]["volume_mm3"] * (1 + 1e-3 * rng.standard_normal()))
        return row, dict(_TEMPLATE["contours"]), _MESHES / f"frame_{i:05d}.ply"
    row = {"frame": i, "t_s": i / 7500, "ok": True, "reason": "", "volume_mm3": 4.7 + 0.01 * rng.standard_normal(),
           "area_mm2": 14.0, "iou": np.nan, "true_volume_mm3": np.nan, "queries": 145000, "seconds": 1.4,
           "checks": 0, "reproj_iou": 0.97, "depth_ratio": 1.0, "volume_ratio": 1.0}
    contours = {"in_plane_xz": rng.random((80, 2)), "out_of_plane_yz": rng.random((80, 2))}
    return row, contours, None


def _copy_commit(path: Path, i: int, where: str = WHERE) -> None:
    """The reference: one frame committed by copying the whole file (labkit's earlier transaction),
    the frame written by the same calls as `Session.store_frames`."""
    from labkit.io.session import _put_rows, _put_sections

    tmp = path.with_name(f".{path.name}.txn")
    shutil.copyfile(path, tmp)
    with h5py.File(tmp, "r+") as f:
        row, contours, mesh = _frame(i)
        _put_rows(f.require_group(where), [row])
        _put_sections(where, f.require_group(f"{where}_contours"), [(i, contours, str(mesh or ""))])
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _recon_seconds_per_frame() -> float:
    """Seconds to reconstruct one frame at 128^3 with the bundled C model (median of 3 frames)."""
    from labkit.recon.infer import load_model
    from labkit.recon.options import ReconOptions
    from labkit.recon.pipeline import reconstruct_recording
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    tmp = Path(tempfile.mkdtemp(prefix="labkit_bench_store_recon_"))
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=55, pre_trigger_frames=50)
    hp = record_impact(tmp / "drop", sequence_for("flat"), st, seed=1)
    res = reconstruct_recording(hp, load_model(None, "C"), st.mm_per_px, ReconOptions(resolution=128), frames=(51, 55),
                                out_dir=tmp / "meshes")
    secs = [f.seconds for f in res.frames if f.ok][1:]  # the first one warms up
    from labkit.analysis.runs import frame_row, measure_surface

    fr = [f for f in res.frames if f.ok][-1]
    surf = measure_surface(fr, None, res.setup, 128, None)
    if surf is not None:
        _TEMPLATE.update(row=frame_row(fr, surf.row()), contours={**fr.contours, **surf.tables()})
    shutil.rmtree(tmp, ignore_errors=True)
    return statistics.median(secs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 1000, 10000, 20000, 50000])
    ap.add_argument("--commits", type=int, default=20, help="Single-frame commits timed per size.")
    ap.add_argument("--reference-commits", type=int, default=5, help="Copy-on-commit commits timed per size.")
    ap.add_argument("--batch-commits", type=int, default=10, help="Commits of k frames (reconstruct's) timed per size.")
    ap.add_argument("--run-frames", type=int, default=0,
                    help="Spread the frames over runs of this many frames each, as a campaign of many recordings "
                         "does (default 0: all in one run, the worst case).")
    a = ap.parse_args()
    from labkit.analysis.runs import COMMIT_EVERY_S
    from labkit.io.session import Session

    recon = _recon_seconds_per_frame()
    k_batch = max(1, round(COMMIT_EVERY_S / recon))
    print(f"reconstruction at 128^3: {recon:.2f} s/frame; reconstruct commits {k_batch} frames at a time "
          f"(COMMIT_EVERY_S {COMMIT_EVERY_S:g} s)", flush=True)
    row0, cont0, _ = _frame(0)
    stored_frame = {"columns": len(row0), "sections": {k: len(v) for k, v in cont0.items()},
                    "from_reconstruction": bool(_TEMPLATE)}
    print(f"a frame: {len(row0)} columns, sections " + ", ".join(f"{k} {n}" for k, n in stored_frame["sections"].items())
          + ("" if _TEMPLATE else " (synthetic: the reconstructed frame had no surface)"), flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="labkit_bench_store_"))
    s = Session.create(tmp / "s.h5")
    s.store_frames(WHERE, [], run_attrs={"variant": "C", "resolution": 128})

    def where(i: int) -> str:
        return WHERE if not a.run_frames else f"reconstruction/rec_{i // a.run_frames + 1:05d}/C_bench_r128"

    stored, rows = 0, []
    for n in sorted(a.sizes):
        while stored < n:  # fill in batches (one commit per 1,000 frames, or per run)
            k = min(1000, n - stored, (a.run_frames - stored % a.run_frames) if a.run_frames else 1000)
            s.store_frames(where(stored), [_frame(i) for i in range(stored, stored + k)])
            stored += k
        times = []
        for j in range(a.commits):
            t0 = time.perf_counter()
            s.store_frame(where(stored), *_frame(stored))
            times.append(time.perf_counter() - t0)
            stored += 1
        batch = []
        for j in range(a.batch_commits):
            t0 = time.perf_counter()
            s.store_frames(where(stored), [_frame(i) for i in range(stored, stored + k_batch)])
            batch.append(time.perf_counter() - t0)
            stored += k_batch
        task = []  # labkit reprocess: one commit per task, REPROCESS_TASK frames at 20,000 frames
        for j in range(a.batch_commits if n == 20000 else 0):
            t0 = time.perf_counter()
            s.store_frames(where(stored), [_frame(i) for i in range(stored, stored + REPROCESS_TASK)])
            task.append(time.perf_counter() - t0)
            stored += REPROCESS_TASK
        ref = []
        for j in range(a.reference_commits):
            t0 = time.perf_counter()
            _copy_commit(s.path, stored, where(stored))
            ref.append(time.perf_counter() - t0)
            stored += 1
        size = s.path.stat().st_size
        rows.append({"frames": n, "commit_ms": 1e3 * statistics.median(times), "commit_ms_max": 1e3 * max(times),
                     "batch_commit_ms": 1e3 * statistics.median(batch) if batch else None,
                     "task_commit_ms": 1e3 * statistics.median(task) if task else None,
                     "copy_commit_ms": 1e3 * statistics.median(ref), "file_MB": size / 1e6})
        r = rows[-1]
        print(f"{n:>7} frames: commit {r['commit_ms']:7.2f} ms (max {r['commit_ms_max']:6.1f}), "
              + (f"{k_batch} frames {r['batch_commit_ms']:7.2f} ms, " if batch else "") + "copy-on-commit "
              f"{r['copy_commit_ms']:8.1f} ms, file {r['file_MB']:7.1f} MB", flush=True)
    assert s.frame_status(where(stored - 1)).clean
    before, after = s.compact()
    base = rows[0]["commit_ms"]
    at = {r["frames"]: r for r in rows}
    share = at[20000]["commit_ms"] / 1e3 / recon if 20000 in at else None
    share_batch = (at[20000]["batch_commit_ms"] / 1e3 / (k_batch * recon)
                   if 20000 in at and at[20000]["batch_commit_ms"] is not None else None)
    share_task = (at[20000]["task_commit_ms"] / 1e3 / (REPROCESS_TASK * recon)
                  if 20000 in at and at[20000]["task_commit_ms"] is not None else None)
    print()
    bbase = rows[0]["batch_commit_ms"]
    print(f"{'frames':>7} {'commit ms':>10} {'x of 10':>8} {f'{k_batch} frames ms':>13} {'x of 10':>8} "
          f"{'copy ms':>9} {'copy / journal':>15} {'file MB':>8}")
    for r in rows:
        bm = r["batch_commit_ms"]
        print(f"{r['frames']:>7} {r['commit_ms']:>10.2f} {r['commit_ms'] / base:>8.2f} "
              + (f"{bm:>13.2f} {bm / bbase:>8.2f} " if bm is not None else f"{'-':>13} {'-':>8} ")
              + f"{r['copy_commit_ms']:>9.1f} {r['copy_commit_ms'] / r['commit_ms']:>15.1f} {r['file_MB']:>8.1f}")
    print(f"compact: {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB; reconstruction at 128^3: {recon:.2f} s/frame"
          + (f"; store's share at 20,000 frames: {100 * share:.2f} % committing each frame" if share is not None else "")
          + (f", {100 * share_batch:.2f} % committing {k_batch} at a time" if share_batch is not None else "")
          + (f", {100 * share_task:.2f} % committing reprocess's tasks of {REPROCESS_TASK} frames"
             f" ({at[20000]['task_commit_ms']:.1f} ms each)" if share_task is not None else ""))
    out = {"rows": rows, "compact_MB": [before / 1e6, after / 1e6], "recon_s_per_frame_128": recon,
           "store_share_at_20000": share, "store_share_at_20000_batched": share_batch,
           "store_share_at_20000_reprocess_task": share_task, "reprocess_task_frames": REPROCESS_TASK, "batch_frames": k_batch,
           "commit_every_s": COMMIT_EVERY_S, "flat_ratio_max_over_10": max(r["commit_ms"] for r in rows) / base,
           "run_frames": a.run_frames, "stored_frame": stored_frame, "machine": f"{os.cpu_count()} cores, shared (ratios only)"}
    (HERE / "results").mkdir(exist_ok=True)
    name = f"store_runs{a.run_frames}.json" if a.run_frames else "store.json"
    (HERE / "results" / name).write_text(json.dumps(out, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
