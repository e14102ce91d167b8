"""Reconstruct a session's recordings frame by frame and store rows, contours and metrics in it.

    /reconstruction/<rec_id>/<run>            per frame (one atomic store per frame, resumable): frame, t_s,
                                              ok (bool), reason, volume_mm3, area_mm2, iou,
                                              true_volume_mm3, queries, seconds; attrs: geometry,
                                              frames_requested,
                                              provenance (model, resolution, labkit version), the
                                              calibration and its sources (mm_per_px, mm_per_px_source,
                                              crosstalk_source, dark_counts) and the sequence metrics
                                              (delta_V, sigma_V, mean_iou, V_GT_mm3, summary as JSON)
    /reconstruction/<rec_id>/<run>_contours/frame_NNNNN   the frame's in-plane and out-of-plane sections

`run` is `<variant>_<first 10 hex of the model's SHA-256>_r<resolution>`. Each row also holds the
checks against what the camera saw: reproj_iou, depth_ratio, volume_ratio and `checks` (bits of
labkit.recon.pipeline.CHECK_BITS; 0 = agrees); the reason of every flagged or suspect frame is in
its row's `reason`, and the run's set-up (the scale-free
view, camera levels, substrate line and liquid) in `setup` (JSON).

With no variant and no model, mono exports are reconstructed with the bundled E model and colour
ones with C (C needs the colour glare points, and is refused on a mono export).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from ..errors import LabkitError, SessionError
from .. import jsonutil
from ..io import photron
from ..io.session import Session, attrs_dict
from .session_ops import calibration_for, dark_level, liquid_of, named, open_export, store_settings

MAX_RESOLUTION = 1024


def check_resolution(resolution: int) -> int:
    """`resolution` if it is a grid the narrow-band extraction can refine to (32 times a power of
    two, at most MAX_RESOLUTION voxels per side); LabkitError otherwise."""
    r = int(resolution)
    if r < 32 or r > MAX_RESOLUTION or r & (r - 1):
        allowed = ", ".join(str(32 << k) for k in range((MAX_RESOLUTION // 32).bit_length()))
        raise LabkitError(f"resolution {resolution}: expected 32 x a power of two ({allowed})")
    return r


def check_frames(frames: tuple[int, int] | None, n_frames: int, where: str) -> None:
    """LabkitError unless `frames` (A, B) is a non-empty, forward range starting inside a
    recording of `n_frames` frames (B may run past the end: the recording's end is taken)."""
    if frames is None:
        return
    a, b = frames
    if b <= a:
        raise LabkitError(f"{where}: frames {a}:{b}: the range is {'empty' if a == b else 'reversed'}; "
                          "B must be greater than A")
    if not 0 <= a < n_frames:
        raise LabkitError(f"{where}: frames {a}:{b} are outside the recording's {n_frames} frames")


def count_frames(session: Session, rec_ids: list[str], frames: tuple[int, int] | None = None) -> int:
    """How many frames `reconstruct` will visit: all of each recording, or those of `frames` (A, B)
    in it; a LabkitError naming the recording if `frames` does not fit one."""
    total = 0
    for rid in rec_ids:
        n = len(open_export(session, rid))
        check_frames(frames, n, rid)
        total += len(range(frames[0], min(frames[1], n))) if frames else n
    return total


def reconstruct(session: Session, rec_ids: list[str], model_name=None, variant: str | None = None,
                resolution: int = 128, frames: tuple[int, int] | None = None, out_dir: str | Path | None = None,
                mm_per_px: float | None = None, evaluate: bool = True,
                on_frame: Callable | None = None, mesh_format: str = "ply", plots: bool = False,
                substrate_kind: str | None = None, line_row: float | None = None, liquid=None,
                dark: float | None = None, carve: bool = True, scale_free: bool = True) -> dict[str, dict]:
    """Reconstruct recordings frame by frame; resumable (frames already in the run are skipped).

    `model_name`: a model file, "bundled-C"/"bundled-E", a LoadedModel, or None (bundled of
    `variant`); `frames`: (A, B), frames A to B-1, or None for all; `out_dir`: meshes go to
    out_dir/<rec_id>/ (none written without it); `on_frame(rec_id, FrameResult)` after each frame;
    `plots`: with out_dir, also the volume and contour plots out_dir/<rec_id>_{volume,contours}.png
    (listed under "plots" in the summary). Every recording's frame range, the resolution and the
    calibration are checked before anything is computed; an error names the recording.
    `variant` None (and no model): E for a mono export, C for colour. `substrate_kind`, `line_row`,
    `liquid` are stored as the recording's settings (session_ops); `dark` in counts (default:
    calibrated, else from the data); `carve`, `scale_free`: see
    labkit.recon.pipeline.reconstruct_recording.
    Returns {rec_id: summary} (the summary covers every frame of the run, this call's and earlier;
    it names the calibration's sources, the session, the group `where` and the mesh folder).
    """
    from ..recon.infer import load_model
    from ..recon.pipeline import FrameResult, finish_metrics, provenance, reconstruct_recording
    from ..synth.camera import load_truth

    check_resolution(resolution)
    count_frames(session, rec_ids, frames)  # every recording's range checked before anything runs
    from ..recon.pipeline import is_mono

    cals = {rid: calibration_for(session, rid, mm_per_px) for rid in rec_ids}
    models = {}
    summaries = {}
    for rid in rec_ids:
        v = variant or (None if model_name is not None else ("E" if is_mono(open_export(session, rid)) else "C"))
        if (str(model_name), v) not in models:
            models[(str(model_name), v)] = load_model(model_name, v or "C")
        model = models[(str(model_name), v)]
        run = f"{model.variant}_{model.sha256[:10]}_r{resolution}"
        opts = {"substrate_kind": substrate_kind, "line_row": line_row, "liquid": liquid, "dark": dark,
                "carve": carve, "scale_free": scale_free}
        try:
            summaries[rid] = _reconstruct_one(session, rid, model, run, cals[rid], resolution, frames, out_dir,
                                              evaluate, on_frame, mesh_format, **opts)
        except LabkitError as exc:
            raise named(exc, rid) from None
    if plots and out_dir:
        from ..plotting import reconstruction_plots

        reconstruction_plots(session, summaries, out_dir)
    return summaries


def _reconstruct_one(session, rid, model, run, cal, resolution, frames, out_dir, evaluate, on_frame,
                     mesh_format, substrate_kind=None, line_row=None, liquid=None, dark=None, carve=True,
                     scale_free=True) -> dict:
    from ..campaign.reprocess import crop_geometry, frame_row
    from ..recon.pipeline import FrameResult, finish_metrics, provenance, reconstruct_recording
    from ..synth.camera import load_truth

    st = store_settings(session, rid, substrate_kind=substrate_kind, line_row=line_row,
                        liquid=liquid.to_dict() if liquid is not None else None)
    liq = liquid_of(session, rid, liquid)
    dk, dk_src = dark_level(cal, dark)
    rec = open_export(session, rid)
    header = session.export_path(session.recording(rid))
    where = f"reconstruction/{rid}/{run}"
    # complete frames are skipped; partial ones (a format 1 file killed between row and
    # contours) and duplicates are dropped first, so that they are redone
    session.repair_run(where)
    done = session.frame_status(where).complete
    truth = load_truth(header) if evaluate and header.is_file() else None
    mesh_dir = Path(out_dir) / rid if out_dir else None
    run_attrs = {**provenance(model, resolution, relpath=session.relpath), **cal.to_dict(), "dark_source": dk_src}

    def setup(d):
        run_attrs["view"] = json.dumps(d["view"])
        run_attrs["setup"] = json.dumps(d, default=str)
        if dk is None:
            run_attrs["dark_counts"] = float(sum(d["levels"]["dark"]) / 3 if isinstance(d["levels"]["dark"], list)
                                             else d["levels"]["dark"])
            run_attrs["dark_source"] = d["levels"]["source"].get("dark", dk_src)

    def store(fr, rid=rid, where=where):
        # one transaction: the row (with its checks and reason), the contours and the mesh
        # reference land together or not at all
        session.store_frame(where, frame_row(fr), fr.contours if fr.ok else None, mesh=fr.mesh_path or None,
                            run_attrs=run_attrs)
        if on_frame:
            on_frame(rid, fr)

    res = reconstruct_recording(header, model, cal.mm_per_px, resolution, frames, mesh_dir, cal.crosstalk,
                                dk, truth=truth, done=done, on_frame=store, mesh_format=mesh_format,
                                substrate_kind=st.get("substrate_kind", "auto"), line_row=st.get("line_row"),
                                carve=carve, scale_free=scale_free, liquid=liq, rec=rec, on_setup=setup)
    # metrics over every frame of the run, including those from an earlier, interrupted call
    arrays, _ = session.read_group(where)
    chk = arrays.get("checks", [0] * len(arrays["frame"]))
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
    summary.update(cal.to_dict())
    summary["dark_counts"] = run_attrs.get("dark_counts", cal.dark_counts)
    summary["meshes"] = str(mesh_dir) if mesh_dir else None
    summary["session"] = str(session.path)
    summary["where"] = where
    summary["variant"] = model.variant
    summary["dark_source"] = run_attrs["dark_source"]
    summary["flag_reasons"] = {f.index: f.reason for f in this_call if not f.ok}
    summary["check_reasons"] = {f.index: f.reason for f in this_call if f.ok and f.checks}
    with session.transaction() as f:
        g = f[where]
        for k in ("delta_V", "sigma_V", "mean_iou", "V_GT_mm3"):
            g.attrs[k] = summary[k]
        g.attrs["summary"] = jsonutil.dumps(summary)
        if res.crop is not None:  # where the contours lie in the camera frames (report overlays)
            g.attrs["geometry"] = "json:" + jsonutil.dumps(crop_geometry(res.crop))
        n = len(photron.open(header))
        a, b = frames or (0, n)
        before = attrs_dict(g).get("frames_requested")
        if before:  # the span of every call so far: a gap between two calls' ranges is incomplete
            a, b = min(a, int(before[0])), max(b, int(before[1]))
        g.attrs["frames_requested"] = "json:" + jsonutil.dumps([a, min(b, n)])
    return summary


def runs_of(session: Session, rec_id: str) -> list[str]:
    """The reconstruction runs stored for a recording, sorted by name."""
    with session.read() as f:
        g = f.get(f"reconstruction/{rec_id}")
        return sorted(k for k in g if not k.endswith("_contours")) if g is not None else []


def read_reconstruction(session: Session, rec_id: str, run: str | None = None) -> tuple[dict, dict]:
    """(rows, summary) of a recording's reconstruction run (default: the only run there is).

    rows: {column: (n,) array}, one entry per frame in the order stored: frame, t_s, ok,
    volume_mm3, area_mm2, iou, true_volume_mm3, queries, seconds. summary: as `reconstruct` returned it.
    """
    runs = runs_of(session, rec_id)
    if run is None:
        if len(runs) != 1:
            raise SessionError(f"{session.path}: {rec_id} has {len(runs)} reconstruction runs "
                               f"({', '.join(runs) or 'none'}); name one")
        run = runs[0]
    elif run not in runs:
        raise SessionError(f"{session.path}: {rec_id} has no reconstruction run {run!r} "
                           f"(stored: {', '.join(runs) or 'none'})")
    rows, attrs = session.read_group(f"reconstruction/{rec_id}/{run}")
    return rows, json.loads(attrs.get("summary", "{}"))
