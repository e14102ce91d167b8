"""Reconstruct a session's recordings frame by frame and store rows, contours and metrics in it.

    /reconstruction/<rec_id>/<run>            per frame (appended, resumable): frame, t_s, ok, volume_mm3,
                                              area_mm2, iou, true_volume_mm3, queries, seconds; attrs:
                                              provenance and the sequence metrics (delta_V, sigma_V,
                                              mean_iou, V_GT_mm3, summary as JSON)
    /reconstruction/<rec_id>/<run>_contours/frame_NNNNN   the frame's in-plane and out-of-plane sections

`run` is `<variant>_<first 10 hex of the model's SHA-256>_r<resolution>`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from ..errors import SessionError
from ..io import photron
from ..io.session import Session
from .session_ops import crosstalk_of, scale_of


def count_frames(session: Session, rec_ids: list[str], frames: tuple[int, int] | None = None) -> int:
    """How many frames `reconstruct` will visit: all of each recording, or those of `frames` (A, B) in it."""
    total = 0
    for rid in rec_ids:
        n = len(photron.open(session.export_path(session.recording(rid))))
        total += len(range(frames[0], min(frames[1], n))) if frames else n
    return total


def reconstruct(session: Session, rec_ids: list[str], model_name=None, variant: str = "C", resolution: int = 128,
                frames: tuple[int, int] | None = None, out_dir: str | Path | None = None,
                mm_per_px: float | None = None, evaluate: bool = True,
                on_frame: Callable | None = None, mesh_format: str = "ply") -> dict[str, dict]:
    """Reconstruct recordings frame by frame; resumable (frames already in the run are skipped).

    `model_name`: a model file, "bundled-C"/"bundled-E", a LoadedModel, or None (bundled of
    `variant`); `frames`: (A, B), frames A to B-1, or None for all; `out_dir`: meshes go to
    out_dir/<rec_id>/ (none written without it); `on_frame(rec_id, FrameResult)` after each frame.
    Returns {rec_id: summary} (the summary covers every frame of the run, this call's and earlier).
    """
    from ..recon.infer import load_model
    from ..recon.pipeline import FrameResult, finish_metrics, provenance, reconstruct_recording
    from ..synth.camera import load_truth

    model = load_model(model_name, variant)
    scale = scale_of(session, mm_per_px)
    run = f"{model.variant}_{model.sha256[:10]}_r{resolution}"
    summaries = {}
    for rid in rec_ids:
        header = session.export_path(session.recording(rid))
        where = f"reconstruction/{rid}/{run}"
        done: set[int] = set()
        try:
            arrays, _ = session.read_group(where)
            done = set(int(i) for i in arrays.get("frame", []))
        except SessionError:
            pass
        truth = load_truth(header) if evaluate else None
        mesh_dir = Path(out_dir) / rid if out_dir else None

        def store(fr, rid=rid, where=where):
            row = {"frame": fr.index, "t_s": fr.t_s, "ok": int(fr.ok), "volume_mm3": fr.volume_mm3,
                   "area_mm2": fr.area_mm2, "iou": fr.iou, "true_volume_mm3": fr.true_volume_mm3,
                   "queries": fr.queries, "seconds": fr.seconds}
            session.append_rows(where, row, provenance(model, resolution))
            if fr.ok:
                session.write_group(f"{where}_contours/frame_{fr.index:05d}",
                                    {k: v for k, v in fr.contours.items()}, {"mesh": fr.mesh_path, "reason": fr.reason})
            if on_frame:
                on_frame(rid, fr)

        res = reconstruct_recording(header, model, scale, resolution, frames, mesh_dir, crosstalk_of(session),
                                    truth=truth, done=done, on_frame=store, mesh_format=mesh_format)
        # metrics over every frame of the run, including those from an earlier, interrupted call
        arrays, _ = session.read_group(where)
        all_frames = [FrameResult(int(i), float(t), bool(ok), volume_mm3=float(v), iou=float(u), queries=int(q),
                                  seconds=float(sec))
                      for i, t, ok, v, u, q, sec in zip(arrays["frame"], arrays["t_s"], arrays["ok"],
                                                        arrays["volume_mm3"], arrays["iou"], arrays["queries"],
                                                        arrays["seconds"])]
        finish_metrics(res, all_frames)
        this_call = res.frames
        res.frames = sorted(all_frames, key=lambda f: f.index)  # the summary covers the whole run
        summary = res.summary()
        summary["run"] = run
        summary["flag_reasons"] = {f.index: f.reason for f in this_call if not f.ok}
        with session.transaction() as f:
            g = f[where]
            for k in ("delta_V", "sigma_V", "mean_iou", "V_GT_mm3"):
                g.attrs[k] = summary[k]
            g.attrs["summary"] = json.dumps(summary, default=str)
        summaries[rid] = summary
    return summaries
