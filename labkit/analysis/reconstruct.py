"""Reconstruct a session's recordings frame by frame and store each run in the session.

    summaries = reconstruct(session, ["rec_00001"], "bundled-C", resolution=128)
    summaries["rec_00001"]["delta_V"], ...["run"], ...["complete"]

Each recording's run is written by labkit.analysis.runs.RunWriter (the layout is described
there and in the README): per frame one atomic store of its row (frame, t_s, ok, reason,
volume_mm3, area_mm2, iou, true_volume_mm3, queries, seconds, checks, reproj_iou, depth_ratio,
volume_ratio, and the surface quantities of labkit.analysis.surface: footprint, spreading ratios,
apex height, contact angles around the contact line, detached / break-up flags) and its in-plane
and out-of-plane sections, footprint and contact angle per azimuth; per run its spec, set-up,
geometry and summary (with the per-recording surface quantities: beta_max, t_max, contact-line
speed, advancing and receding angles, outcome, time to rest). The surface quantities are measured
on each frame's mesh in memory; without `out_dir` no mesh file is written.
The run is named by its spec, so resuming with other settings starts a new run.

What a command is given (`--mm-per-px`, `--dark`, substrate kind and line, liquid) is stored with
the recording first (labkit.analysis.session_ops.inputs_for), so later commands use it too.
With no variant and no model, a mono recording is reconstructed with the bundled E model and a
colour one with C (`runs.default_variant`, the rule `labkit reprocess` follows as well).

Ground truth is used only when given (`truth`: a truth file, labkit.recon.evaluate); nothing is
read from beside the export.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..errors import LabkitError
from ..io.session import Session
from .runs import RunSpec, RunWriter, default_variant, surface_frames
from .runs import read_run, runs_of  # noqa: F401  (API)
from .session_ops import inputs_for, named, open_export


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during a reconstruction, after what was done had been stored.

    `kept`: {rec_id: summary} of the runs touched so far (frames stored, complete or not).
    """

    def __init__(self, kept: dict[str, dict]):
        super().__init__("interrupted")
        self.kept = kept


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
                mm_per_px: float | None = None, truth=None,
                on_frame: Callable | None = None, mesh_format: str = "ply", plots: bool = False,
                substrate_kind: str | None = None, line_row: float | None = None, liquid=None,
                dark: float | None = None, carve: bool = True, scale_free: bool = True,
                command: str = "reconstruct") -> dict[str, dict]:
    """Reconstruct recordings frame by frame; resumable (frames already in the run are skipped).

    `model_name`: a model file, "bundled-C"/"bundled-E", a LoadedModel, or None (bundled of
    `variant`; None: `default_variant`); `frames`: (A, B), frames A to B-1, or None for all;
    `out_dir`: meshes go to out_dir/<rec_id>/ (none written without it); `truth`: a truth file
    (path or labkit.recon.evaluate.TruthFile) to evaluate against, only with one recording;
    `on_frame(rec_id, FrameResult)` after each frame; `plots`: with out_dir, also the volume and
    contour plots out_dir/<rec_id>_{volume,contours}.png. Every recording's frame range, the
    options and the calibration are checked before anything is computed; an error names the
    recording. `mm_per_px`, `dark` (counts), `substrate_kind`, `line_row`, `liquid` are stored as
    the recording's settings first; `carve`, `scale_free`: see labkit.recon.options.ReconOptions.
    Returns {rec_id: summary} (labkit.analysis.runs.summarize_run: the whole run, this call's
    frames and earlier ones, plus "meshes", "session" and "notes"). Ctrl-C stores what was done and
    raises RunInterrupted naming it.
    """
    from ..recon.infer import load_model
    from ..recon.options import check_resolution

    check_resolution(resolution)
    count_frames(session, rec_ids, frames)  # every recording's range checked before anything runs
    if truth is not None and len(rec_ids) != 1:
        raise LabkitError(f"a truth file belongs to one recording; {len(rec_ids)} were given (name one with "
                          "--recording, or use 'labkit evaluate' per recording)")
    models, chosen = {}, {}
    for rid in rec_ids:  # every model file validated before anything is stored or computed
        v = variant or (None if model_name is not None else default_variant(open_export(session, rid)))
        if (str(model_name), v) not in models:
            models[(str(model_name), v)] = load_model(model_name, v or "C")
        chosen[rid] = models[(str(model_name), v)]
    inputs = {}
    for rid in rec_ids:
        try:
            inputs[rid] = inputs_for(session, rid, command, mm_per_px, dark, substrate_kind, line_row, liquid)
        except LabkitError as exc:
            raise named(exc, rid) from None
    summaries: dict[str, dict] = {}
    for rid in rec_ids:
        rec = open_export(session, rid)
        model = chosen[rid]
        inp = inputs[rid]
        options = inp.options(resolution, carve, scale_free, mesh_format)
        try:
            summaries[rid] = _reconstruct_one(session, rid, rec, model, options, inp, frames, out_dir, truth,
                                              on_frame, summaries)
        except LabkitError as exc:
            raise named(exc, rid) from None
    if plots and out_dir:
        from ..plotting import reconstruction_plots

        reconstruction_plots(session, summaries, out_dir)
    return summaries


def _reconstruct_one(session, rid, rec, model, options, inp, frames, out_dir, truth, on_frame, summaries) -> dict:
    from ..recon.evaluate import FrameEvaluator, load_truth_file
    from ..recon.levels import is_mono
    from ..recon.pipeline import reconstruct_recording

    evaluator = None
    if truth is not None:
        tf = load_truth_file(truth) if isinstance(truth, (str, Path)) else truth
        times = [rec.header.time_s(i) for i in range(len(rec))]
        evaluator = FrameEvaluator(tf, times, str(truth) if isinstance(truth, (str, Path)) else "truth")
    spec = RunSpec.build(model, options, inp.calibration, is_mono(rec), inp.dark_source, relpath=session.relpath)
    n = len(rec)
    a, b = frames or (0, n)
    writer = RunWriter(session, rid, spec, (a, min(b, n)))
    done = writer.begin()
    mesh_dir = Path(out_dir) / rid if out_dir else None

    def store(fr):
        surface = writer.surface_of(fr, mesh=fr.mesh)  # the mesh in memory, written or not
        writer.add(fr, surface)  # committed with the frames of the last COMMIT_EVERY_S, each whole
        if on_frame:
            on_frame(rid, fr)

    interrupted = False
    try:
        reconstruct_recording(rec, model, inp.calibration.mm_per_px, options,
                              crosstalk=inp.calibration.crosstalk, frames=frames,
                              out_dir=mesh_dir, evaluator=evaluator, done=done, on_frame=store,
                              on_setup=lambda prep: writer.describe(prep.describe()))
    except KeyboardInterrupt:
        interrupted = True
    finally:  # the summary of what is stored, also after Ctrl-C
        summary = writer.finish()
    summary.update({"meshes": str(mesh_dir) if mesh_dir else None, "session": str(session.path),
                    "notes": writer.notes, "stored_now": writer.stored,
                    "surface_frames": surface_frames(session, writer.where)})
    if interrupted:
        raise RunInterrupted({**summaries, rid: summary})
    return summary
