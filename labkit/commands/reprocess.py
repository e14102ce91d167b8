"""`labkit reprocess`: reconstruct the frames of many sessions on local workers or a Dask cluster, resumably."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ..errors import LabkitError
from ._common import console, fmt, plain, print_json, progress_bar, report_interrupted
from .params import FRAME_RANGE, RESOLUTION, SCHEDULER, ModelFamily


@click.command("reprocess")
@click.argument("session_paths", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--workers", type=click.IntRange(1, 1024), help="Local worker processes (default: one per core); "
              "1 runs the tasks in this process on every core, without a pool (neither needs Dask).")
@click.option("--scheduler", type=SCHEDULER, help="A running Dask scheduler, e.g. tcp://host:8786 (instead of "
              "local workers).")
@click.option("--model", "model", help="Model file, or bundled-FAMILY (bundled-C = bundled-glare-points, bundled-E = "
              "bundled-silhouette; default: the bundled model of --variant).")
@click.option("--variant", type=ModelFamily(), default=None,
              help="Model family: C / glare-points or E / silhouette; default: E on mono, C on colour recordings, as "
              "labkit reconstruct.")
@click.option("--resolution", type=RESOLUTION, default=128, show_default=True,
              help="Grid resolution: 32 x a power of two (32 ... 1024).")
@click.option("--frames", type=FRAME_RANGE, help="A:B, frames A to B-1 of every recording (default: all).")
@click.option("--meshes", type=click.Path(file_okay=False, path_type=Path),
              help="Root folder for the meshes (default: SESSION.meshes/ beside each session).")
@click.option("--no-meshes", is_flag=True, help="Write no mesh files (no 3D view in the HTML report).")
@click.option("--format", "mesh_format", type=click.Choice(["ply", "stl", "obj", "glb"]), default="ply",
              show_default=True, help="Mesh file format.")
@click.option("--no-carve", is_flag=True, help="Do not cut the reconstruction to the silhouette's cylinder "
              "(a run of its own).")
@click.option("--fixed-view", is_flag=True, help="Use the model's fixed training view (mm) instead of one scaled to "
              "D0 (a run of its own).")
@click.option("--chunk", type=click.IntRange(1, 1000), help="Frames per task (default: about 4 tasks per worker, "
              "at most 16).")
@click.option("--threads", type=click.IntRange(1, 256), help="Torch threads per task (default: this machine's cores "
              "shared among the local workers, so one worker uses them all as labkit reconstruct does; 1 on a "
              "--scheduler).")
@click.option("--dry-run", is_flag=True, help="Say what would be (re)done and roughly how long; change nothing.")
@click.option("--json", "as_json", is_flag=True, help="Print the plan or the result as JSON.")
def reprocess_cmd(session_paths, workers, scheduler, model, variant, resolution, frames, meshes, no_meshes,
                  mesh_format, no_carve, fixed_view, chunk, threads, dry_run, as_json):
    """Reconstruct every frame of SESSION... not yet stored (resumable, idempotent, one writer per file).

    Each recording is reconstructed with its stored settings, exactly as `labkit reconstruct`
    would, into the same run. Local workers are processes of this machine (--workers 1: the tasks
    run in this process on every core) and work on the plain install; a --scheduler needs Dask's
    distributed scheduler (pip install "labkit[dask]").
    """
    from ..analysis.reconstruct import RunInterrupted
    from ..campaign.reprocess import estimate, in_process, plan, reprocess, require_distributed

    # before any work, the dry run included: its plan is for workers that could not be started
    if scheduler:
        require_distributed()
    if workers and scheduler:
        raise LabkitError("--workers and --scheduler exclude each other (the scheduler's cluster has its own workers)")
    mesh_root = None if no_meshes else (meshes or "auto")
    carve, scale_free = not no_carve, not fixed_view
    if dry_run:
        import os

        jobs = plan(list(session_paths), model, variant, resolution, frames, mesh_root, repair=False, carve=carve,
                    scale_free=scale_free, mesh_format=mesh_format)
        n_workers = workers or (os.cpu_count() or 1)
        est = estimate(jobs, resolution, n_workers,
                       "cluster" if scheduler else "in_process" if in_process(workers, scheduler) else "pool")
        if as_json:
            print_json({"jobs": [{"session": str(j.session), "recording": j.rec_id, "run": j.run, "frames": j.frames,
                                  "todo": len(j.todo), "partial": j.partial} for j in jobs], "estimate": est,
                        "workers": n_workers if not scheduler else None})
            return
        t = Table(title=f"reprocess plan ({resolution}^3)")
        for col in ("session", "recording", "run", "frames", "to (re)do", "partial"):
            t.add_column(col, overflow="fold")
        for j in jobs:
            t.add_row(plain(j.session.name), plain(j.rec_id), plain(j.run), str(j.frames), str(len(j.todo)),
                      str(len(j.partial)))
        console.print(t)
        where = f"scheduler {scheduler}" if scheduler else f"{n_workers} local worker(s)"
        console.print(f"dry run: {est['frames']} frame(s) of {sum(1 for j in jobs if j.todo)} recording(s) would be "
                      f"(re)done, roughly {est['seconds'] / 60:.1f} min on {where} "
                      f"({est['seconds_per_frame']:.2f} s per frame, {est['source']}"
                      + ("; bound by the single writer, more workers would not help" if est["writer_bound"] else "")
                      + "); nothing changed")
        return
    try:
        with progress_bar() as bar:
            task = bar.add_task("frames", total=None)
            res = reprocess(list(session_paths), model, variant, resolution, workers, scheduler, frames, chunk,
                            mesh_root, progress=lambda d, n: bar.update(task, completed=d, total=n), carve=carve,
                            scale_free=scale_free, mesh_format=mesh_format, threads=threads)
    except RunInterrupted as exc:
        report_interrupted(exc.kept, "run the same labkit reprocess command again (the frames stored are skipped)")
        raise
    if as_json:
        print_json({"stored": res.stored, "seconds": res.seconds, "workers": res.workers, "notes": res.notes,
                    "summaries": res.summaries})
        return
    t = Table(title=f"reprocessed {res.stored} frame(s) in {res.seconds:.1f} s on {res.workers} worker(s)")
    for col in ("session", "recording", "run", "frames", "flagged", "complete", "delta_V %", "sigma_V %", "3D-IoU"):
        t.add_column(col, overflow="fold")
    for sp, recs in res.summaries.items():
        for rid, d in recs.items():
            t.add_row(plain(Path(sp).name), plain(rid), plain(d["run"]), str(d["frames"]), str(d["flagged"]),
                      "yes" if d.get("complete") else f"no ({d.get('frames_missing')} missing)",
                      fmt(d.get("delta_V"), ".2f", 100), fmt(d.get("sigma_V"), ".2f", 100), fmt(d.get("mean_iou")))
    console.print(t)
    for note in res.notes:
        console.print(f"note: {plain(note)}", soft_wrap=True)
