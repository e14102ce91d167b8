"""Evaluate a stored reconstruction run against a ground truth, after the fact.

    result = evaluate_run(session, "rec_00001", "drop.truth.json")      # one run of one recording
    result["mean_iou"], result["where"]                                  # /evaluation/<rec>/<run>

A truth file (labkit.recon.evaluate: format "labkit-truth") is checked against the recording
(frame count and frame times) before anything is computed. Per stored frame: the true volume, the
ratio of the reconstructed to the true volume, and, where the truth holds the exact shapes and
the frame's mesh file exists, the 3D-IoU of the mesh with the true shape on `samples`^3 voxel
centres of the run's view. Results go to /evaluation/<rec_id>/<run> (one row per frame: frame,
true_volume_mm3, volume_mm3, volume_ratio, iou; attributes: truth file, its sha256, samples,
mean_iou, mean_abs_volume_error, frames_evaluated); the run itself is not changed, so an
evaluation can be repeated with another truth or grid without touching the reconstruction.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import SessionError
from ..io.session import Session
from .runs import RUNS, read_run, runs_of

EVALUATION = "evaluation"


def evaluate_run(session: Session, rec_id: str, truth, run: str | None = None, samples: int = 48,
                 on_frame: Callable[[int, int], None] | None = None) -> dict:
    """Evaluate run `run` (default: the recording's only run) of `rec_id` against `truth` (a truth
    file path or a labkit.recon.evaluate.TruthFile); store and return the result (module docstring).

    `samples`: voxels per axis of the IoU grid (8 ... 256); `on_frame(done, total)` after each frame.
    """
    import trimesh

    from ..recon.data import View
    from ..recon.evaluate import FrameEvaluator, load_truth_file
    from .session_ops import open_export

    if not 8 <= int(samples) <= 256:
        raise SessionError(f"samples {samples}: expected 8 ... 256 voxels per axis")
    where_truth = str(truth) if isinstance(truth, (str, Path)) else "truth"
    tf = load_truth_file(truth) if isinstance(truth, (str, Path)) else truth
    digest = hashlib.sha256(Path(truth).read_bytes()).hexdigest() if isinstance(truth, (str, Path)) else ""
    rec = open_export(session, rec_id)
    ev = FrameEvaluator(tf, [rec.header.time_s(i) for i in range(len(rec))], where_truth)
    runs = runs_of(session, rec_id)
    if run is None and len(runs) != 1:
        raise SessionError(f"{session.path}: {rec_id} has {len(runs)} reconstruction runs "
                           f"({', '.join(runs) or 'none'}); name one with --run")
    run = run or runs[0]
    rows, _ = read_run(session, rec_id, run)
    _, attrs = session.read_group(f"{RUNS}/{rec_id}/{run}")
    view_d = attrs.get("view") or attrs.get("model_view")
    view = View(**(json.loads(view_d) if isinstance(view_d, str) else view_d)) if view_d else None
    frames = rows.get("frame", np.zeros(0, int)).astype(int)
    ok = rows.get("ok", np.zeros(len(frames), bool)).astype(bool)
    vols = rows.get("volume_mm3", np.full(len(frames), np.nan))
    meshes = {fr: session.resolve(m) for fr, m in session.section_meshes(f"{RUNS}/{rec_id}/{run}").items()}
    true_v = np.array([ev.true_volume_mm3(i) for i in frames], float)
    iou = np.full(len(frames), np.nan)
    no_mesh = 0
    for k, (i, good) in enumerate(zip(frames, ok)):
        if good and ev.has_shapes and view is not None:
            path = meshes.get(int(i))
            if path is not None and path.is_file():
                mesh = trimesh.load(path, force="mesh")
                iou[k] = ev.iou_of_mesh(int(i), mesh, view, samples)
            else:
                no_mesh += 1
        if on_frame:
            on_frame(k + 1, len(frames))
    ratio = np.where(ok, vols / true_v, np.nan)
    finite_iou = iou[np.isfinite(iou)]
    finite_ratio = ratio[np.isfinite(ratio)]
    out_where = f"{EVALUATION}/{rec_id}/{run}"
    result = {"where": out_where, "run": run, "truth": where_truth, "truth_sha256": digest, "samples": int(samples),
              "frames": int(len(frames)), "frames_with_truth": int(np.isfinite(true_v).sum()),
              "frames_evaluated": int(len(finite_iou)), "frames_without_mesh": no_mesh,
              "has_shapes": ev.has_shapes,
              "mean_iou": float(finite_iou.mean()) if len(finite_iou) else None,
              "mean_abs_volume_error": float(np.abs(finite_ratio - 1).mean()) if len(finite_ratio) else None}
    session.write_group(out_where, {"frame": frames, "true_volume_mm3": true_v, "volume_mm3": vols,
                                    "volume_ratio": ratio, "iou": iou},
                        {k: v for k, v in result.items() if v is not None and k != "where"})
    return result




def read_evaluation(session: Session, rec_id: str, run: str) -> tuple[dict, dict] | None:
    """(rows, attrs) of a stored evaluation of a run, None if it has none."""
    try:
        return session.read_group(f"{EVALUATION}/{rec_id}/{run}")
    except SessionError:
        return None


def _finite(v) -> bool:
    return v is not None and math.isfinite(float(v))
