"""`labkit evaluate`: compare a stored reconstruction run with a ground-truth file."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, fmt, plain, print_json, progress_bar


@click.command("evaluate")
@click.argument("session_path", metavar="SESSION", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--truth", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The ground-truth file (format labkit-truth: true volume per frame, optionally the exact "
              "shape sequence), e.g. the NAME.truth.json labkit's simulated camera writes.")
@click.option("--recording", "recording", help="Recording id (default: the session's only recording).")
@click.option("--run", "run", help="Run name (default: the recording's only run).")
@click.option("--samples", type=click.IntRange(8, 256), default=48, show_default=True,
              help="Voxels per axis of the 3D-IoU grid over the run's view.")
@click.option("--json", "as_json", is_flag=True)
def evaluate_cmd(session_path, truth, recording, run, samples, as_json):
    """Evaluate a reconstruction run of SESSION against a ground truth: volume error and 3D-IoU per frame.

    The truth is checked against the recording (frame count, frame times) first; results go to
    /evaluation/<recording>/<run> in the session, the run itself is left as it is. 3D-IoU needs
    the run's meshes (labkit reconstruct --out DIR) and a truth that holds the shapes.
    """
    from ..analysis.evaluate import evaluate_run
    from ..errors import SessionError
    from ..io.session import Session

    s = Session(session_path)
    recs = s.recordings()
    if recording:
        rid = s.recording(recording)["id"]
    elif len(recs) == 1:
        rid = recs[0]["id"]
    else:
        raise SessionError(f"{s.path}: {len(recs)} recordings; name one with --recording "
                           f"({', '.join(r['id'] for r in recs[:6]) or 'none'})")
    with progress_bar() as bar:
        task = bar.add_task("evaluate", total=None)
        res = evaluate_run(s, rid, truth, run, samples, on_frame=lambda d, n: bar.update(task, completed=d, total=n))
    if as_json:
        print_json(res)
        return
    t = Table(title=plain(f"{rid}: {res['run']} against {Path(res['truth']).name}"))
    t.add_column("metric")
    t.add_column("value")
    for k, v in (("frames in the run", str(res["frames"])), ("frames with a true volume", str(res["frames_with_truth"])),
                 ("mean |V / V_true - 1|", fmt(res["mean_abs_volume_error"], ".2f", 100, " %")),
                 ("mean 3D-IoU", fmt(res["mean_iou"], ".4f") + f" over {res['frames_evaluated']} frame(s), "
                                 f"{samples}^3 voxels"),):
        t.add_row(k, plain(v))
    console.print(t)
    if not res["has_shapes"]:
        console.print("no 3D-IoU: the truth file holds volumes only (no 'sequence')")
    elif res["frames_without_mesh"]:
        console.print(f"{res['frames_without_mesh']} reconstructed frame(s) have no mesh file: 3D-IoU needs the "
                      "meshes (labkit reconstruct --out DIR)")
    console.print(f"stored: {plain(s.path)} under /{plain(res['where'])}", soft_wrap=True)
