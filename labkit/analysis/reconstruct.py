"""Reconstruct a session's recordings frame by frame and store rows, contours and metrics in it.

    /reconstruction/<rec_id>/<run>            per frame (appended, resumable): frame, t_s, ok, volume_mm3,
                                              area_mm2, iou, true_volume_mm3, queries, seconds; attrs:
                                              provenance and the sequence metrics (delta_V, sigma_V,
                                              mean_iou, V_GT_mm3, summary as JSON)
    /reconstruction/<rec_id>/<run>_contours/frame_NNNNN   the frame's in-plane and out-of-plane sections

`run` is `<variant>_<first 10 hex of the model's SHA-256>_r<resolution>`. Each row also holds the
checks against what the camera saw: reproj_iou, depth_ratio, volume_ratio and `checks` (bits of
labkit.recon.pipeline.CHECK_BITS; 0 = agrees); the reason of every flagged or suspect frame is in
the run's attribute `frame_reasons` (JSON {frame: reason}), and the run's set-up (the scale-free
view, camera levels, substrate line and liquid) in `setup` (JSON).

With no variant and no model, mono exports are reconstructed with the bundled E model and colour
ones with C (C needs the colour glare points, and is refused on a mono export).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from ..errors import SessionError
from ..io.session import Session
from .session_ops import (calibrated_crosstalk, liquid_of, open_export, recording_settings, scale_of,
                          store_settings)


def count_frames(session: Session, rec_ids: list[str], frames: tuple[int, int] | None = None) -> int:
    """How many frames `reconstruct` will visit: all of each recording, or those of `frames` (A, B) in it."""
    total = 0
    for rid in rec_ids:
        n = len(open_export(session, rid))
        total += len(range(frames[0], min(frames[1], n))) if frames else n
    return total


def reconstruct(session: Session, rec_ids: list[str], model_name=None, variant: str | None = None,
                resolution: int = 128, frames: tuple[int, int] | None = None, out_dir: str | Path | None = None,
                mm_per_px: float | None = None, evaluate: bool = True,
                on_frame: Callable | None = None, mesh_format: str = "ply", substrate_kind: str | None = None,
                line_row: float | None = None, liquid=None, dark: float | None = None, carve: bool = True,
                scale_free: bool = True) -> dict[str, dict]:
    """Reconstruct recordings frame by frame; resumable (frames already in the run are skipped).

    `model_name`: a model file, "bundled-C"/"bundled-E", a LoadedModel, or None (bundled of
    `variant`; no variant either: E for a mono export, C for colour); `frames`: (A, B), frames A to
    B-1, or None for all; `out_dir`: meshes go to out_dir/<rec_id>/ (none written without it);
    `on_frame(rec_id, FrameResult)` after each frame. `substrate_kind`, `line_row`, `liquid` are
    stored as the recording's settings (see session_ops); `dark` in counts (default: from the data);
    `carve`, `scale_free`: see labkit.recon.pipeline.reconstruct_recording.
    Returns {rec_id: summary} (the summary covers every frame of the run, this call's and earlier).
    """
    from ..recon.infer import load_model
    from ..recon.pipeline import FrameResult, finish_metrics, is_mono, provenance, reconstruct_recording
    from ..synth.camera import load_truth

    summaries = {}
    models = {}
    for rid in rec_ids:
        rec = open_export(session, rid)
        v = variant or (None if model_name is not None else ("E" if is_mono(rec) else "C"))
        key = (str(model_name), v)
        if key not in models:
            models[key] = load_model(model_name, v or "C")
        model = models[key]
        scale = scale_of(session, mm_per_px, rid)
        st = store_settings(session, rid, substrate_kind=substrate_kind, line_row=line_row,
                            liquid=liquid.to_dict() if liquid is not None else None)
        liq = liquid_of(session, rid, liquid)
        run = f"{model.variant}_{model.sha256[:10]}_r{resolution}"
        header = session.export_path(session.recording(rid))
        where = f"reconstruction/{rid}/{run}"
        done: set[int] = set()
        reasons: dict[str, str] = {}
        try:
            arrays, attrs = session.read_group(where)
            done = set(int(i) for i in arrays.get("frame", []))
            reasons = json.loads(attrs.get("frame_reasons") or "{}")
        except SessionError:
            pass
        truth = load_truth(header) if evaluate and header.is_file() else None
        mesh_dir = Path(out_dir) / rid if out_dir else None
        run_attrs = dict(provenance(model, resolution))

        def setup(d, run_attrs=run_attrs):
            run_attrs["view"] = json.dumps(d["view"])
            run_attrs["setup"] = json.dumps(d, default=str)

        def store(fr, rid=rid, where=where, run_attrs=run_attrs, reasons=reasons):
            row = {"frame": fr.index, "t_s": fr.t_s, "ok": int(fr.ok), "volume_mm3": fr.volume_mm3,
                   "area_mm2": fr.area_mm2, "iou": fr.iou, "true_volume_mm3": fr.true_volume_mm3,
                   "queries": fr.queries, "seconds": fr.seconds, "checks": int(fr.checks),
                   **{k: float(fr.checks_values.get(k, float("nan")))
                      for k in ("reproj_iou", "depth_ratio", "volume_ratio")}}
            if fr.reason:
                reasons[str(fr.index)] = fr.reason
            session.append_rows(where, row, {**run_attrs, "frame_reasons": json.dumps(reasons)})
            if fr.ok:
                session.write_group(f"{where}_contours/frame_{fr.index:05d}",
                                    {k: v for k, v in fr.contours.items()}, {"mesh": fr.mesh_path, "reason": fr.reason})
            if on_frame:
                on_frame(rid, fr)

        res = reconstruct_recording(header, model, scale, resolution, frames, mesh_dir, calibrated_crosstalk(session),
                                    dark=dark, truth=truth, done=done, on_frame=store, mesh_format=mesh_format,
                                    substrate_kind=st.get("substrate_kind", "auto"), line_row=st.get("line_row"),
                                    carve=carve, scale_free=scale_free, liquid=liq, rec=rec, on_setup=setup)
        # metrics over every frame of the run, including those from an earlier, interrupted call
        arrays, _ = session.read_group(where)
        n = len(arrays["frame"])
        chk = arrays.get("checks", [0] * n)
        all_frames = [FrameResult(int(i), float(t), bool(ok), volume_mm3=float(v), iou=float(u), queries=int(q),
                                  seconds=float(sec), checks=int(c))
                      for i, t, ok, v, u, q, sec, c in zip(arrays["frame"], arrays["t_s"], arrays["ok"],
                                                           arrays["volume_mm3"], arrays["iou"], arrays["queries"],
                                                           arrays["seconds"], chk)]
        finish_metrics(res, all_frames)
        this_call = res.frames
        res.frames = sorted(all_frames, key=lambda f: f.index)  # the summary covers the whole run
        summary = res.summary()
        summary["run"] = run
        summary["variant"] = model.variant
        summary["flag_reasons"] = {f.index: f.reason for f in this_call if not f.ok}
        summary["check_reasons"] = {f.index: f.reason for f in this_call if f.ok and f.checks}
        with session.transaction() as f:
            g = f[where]
            for k in ("delta_V", "sigma_V", "mean_iou", "V_GT_mm3"):
                g.attrs[k] = summary[k]
            g.attrs["summary"] = json.dumps(summary, default=str)
        summaries[rid] = summary
    return summaries


__all__ = ["count_frames", "reconstruct", "recording_settings"]
