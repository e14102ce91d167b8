"""Reconstruct a recorded impact frame by frame, in named parts.

    result = reconstruct_recording(rec, model, mm_per_px, ReconOptions(resolution=128), out_dir=...)

The parts, each in its own module:

- preparing the sequence (labkit.recon.sequence): camera levels, substrate line, drop
  measurement, the scale-free view and its crop, standing on the substrate line, and for each
  frame whose drop is in free flight a view of its own, centred on the drop;
- gating a frame (labkit.recon.gating): no drop in the view, drop touching the border or leaving
  the camera frame, saturated glare: flagged with the reason, not reconstructed;
- reconstructing a frame (`reconstruct_frame` here): network input, occupancy (carved to the
  silhouette's cylinder: orthographic camera, nothing lies outside it), narrow-band extraction,
  marching cubes, volume, area and sections;
- checking it against what the camera saw (labkit.recon.checks): silhouette reprojection, depth
  extent, volume against V_GT; a failed check marks the frame suspect but keeps its volume;
- evaluating against a ground truth (labkit.recon.evaluate), only when one is given explicitly.

Writing results is the caller's: labkit.analysis.runs stores them in a session. Per frame:
volume (uL), surface area (mm^2), in-plane (x-z) and out-of-plane (y-z) sections, and the mesh
in mm (camera frame: x right, y away from the camera, z up from the substrate). Per sequence:
V_GT from the falling drop, bias delta_V = |V_GT - mean V| / V_GT and uncertainty
sigma_V = std(V) / V_GT as the paper defines them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..calib.drop import DropMeasurement
from ..calib.substrate import SubstrateLine
from ..errors import LabkitError, ModelError
from . import families
from .checks import CHECK_BITS, MAX_DEPTH_RATIO, MAX_VOLUME_ERROR, MIN_REPROJECTION_IOU, check_frame  # noqa: F401
from .data import View
from .evaluate import FrameEvaluator
from .gating import SATURATION_MARGIN, gate_frame
from .infer import BUNDLED, LoadedModel, carve_field, contours, extract_narrow_band, mesh_from_field, mesh_volume, \
    network_field, occupancy_iou, silhouette_field
from .levels import TRAINING_BACKGROUND, CameraLevels, camera_levels, estimate_dark, is_mono  # noqa: F401
from .options import ReconOptions
from .preprocess import input_options, network_input, unmix
from .sequence import (FLIGHT_GAP_D0, MIN_DROP_PX, Crop, Flight, Placement, PreparedSequence,  # noqa: F401
                       SequenceCalibration, calibrate, calibrate_sequence, extent_D0_mm, find_flight, flight_view,
                       make_crop, prepare_sequence, scaled_view, size_problem, training_D0_mm)

#: the version of the reconstruction code's results: part of every run's spec, raised whenever a
#: change here, in the model input or in the extraction changes what a frame gives
RECON_CODE_VERSION = 5


@dataclass
class FrameResult:
    index: int
    t_s: float
    ok: bool
    reason: str = ""
    volume_mm3: float = float("nan")
    area_mm2: float = float("nan")
    iou: float = float("nan")
    true_volume_mm3: float = float("nan")
    queries: int = 0
    seconds: float = 0.0
    mesh_path: str = ""
    contours: dict = field(default_factory=dict)
    checks: int = 0  # CHECK_BITS of the failed checks (0: the reconstruction agrees with the camera)
    checks_values: dict = field(default_factory=dict)  # reproj_iou, depth_ratio, volume_ratio
    # the frame's mesh (trimesh, world mm) while `reconstruct_recording`'s on_frame runs; None
    # after it, so a recording's meshes are never all held, and never stored or sent anywhere
    mesh: Any = field(default=None, repr=False, compare=False)


@dataclass
class SequenceResult:
    frames: list
    measurement: DropMeasurement | None
    line: SubstrateLine
    model_sha256: str
    resolution: int
    delta_V: float = float("nan")
    sigma_V: float = float("nan")
    mean_iou: float = float("nan")
    crop: Crop | None = None  # the sequence's view-to-frame map (for overlays of contours on frames)
    view: View | None = None
    levels: object = None
    setup: dict = field(default_factory=dict)

    def summary(self) -> dict:
        ok = [f for f in self.frames if f.ok]
        return {"frames": len(self.frames), "reconstructed": len(ok), "flagged": len(self.frames) - len(ok),
                "suspect": sum(1 for f in ok if f.checks),
                "V_GT_mm3": self.measurement.V_GT_mm3 if self.measurement else float("nan"),
                "delta_V": self.delta_V, "sigma_V": self.sigma_V, "mean_iou": self.mean_iou,
                "seconds_per_frame": float(np.mean([f.seconds for f in ok])) if ok else float("nan"),
                "queries_per_frame": float(np.mean([f.queries for f in ok])) if ok else float("nan"),
                "model_sha256": self.model_sha256, "resolution": self.resolution,
                "substrate_line": self.line.to_dict(), "setup": self.setup}


def reconstruct_frame(raw: np.ndarray, prep: PreparedSequence, model: LoadedModel, options: ReconOptions,
                      fr: "FrameResult", evaluator: FrameEvaluator | None = None,
                      mesh_path: Path | None = None) -> None:
    """Gate and reconstruct one camera frame `raw` ((H, W) or (H, W, 3) counts) into `fr` (in place).

    The frame is cropped to its placement (`PreparedSequence.placement(fr.index)`: the standing
    view, or a drop in free flight's own); the mesh is in world mm either way.
    """
    lv, place = prep.levels, prep.placement(fr.index)
    view, S = place.view, place.view.size_px
    cropped = place.crop.apply(raw.astype(np.float32), S)
    if lv.mono:
        sat = cropped >= lv.saturation * SATURATION_MARGIN
        lights = np.zeros(cropped.shape + (3,), np.float32)
        lights[..., 2] = cropped - float(np.mean(lv.dark))
    else:
        lights, sat = unmix(cropped, prep.crosstalk, lv.dark, saturation=lv.saturation * SATURATION_MARGIN)
    blue = lights[..., 2]
    mask, bg, fr.reason = gate_frame(blue, sat, place.inside_frame, view.substrate_row)
    if fr.reason:
        return
    x = network_input(lights, mask, model.variant, lv.gain, **input_options(model.meta["preprocess"]))
    sil = silhouette_field(blue, bg, mask, view.substrate_row)
    field_fn = network_field(model, x)
    if options.carve:
        field_fn = carve_field(field_fn, sil)
    res = extract_narrow_band(field_fn, options.resolution, coarse=min(options.coarse, options.resolution))
    mesh = mesh_from_field(res, view)
    if place.x_mm and len(mesh.faces):
        mesh.apply_translation((place.x_mm, 0.0, 0.0))  # the view's centre is off the axis
    fr.ok = True
    fr.queries = res.queries
    fr.volume_mm3 = mesh_volume(mesh)
    fr.area_mm2 = float(mesh.area) if len(mesh.faces) else 0.0
    fr.contours = contours(mesh)
    fr.checks_values, fr.checks, fr.reason = check_frame(res, mesh, sil, prep.V_GT_mm3, fr.volume_mm3)
    fr.mesh = mesh
    if evaluator is not None:
        fr.true_volume_mm3 = evaluator.true_volume_mm3(fr.index)
        inside = evaluator.contains(fr.index) if place.x_mm else None
        if inside is not None:  # the truth is in world mm, the grid in the view's: move it by x_mm
            fr.iou = occupancy_iou(res, view, lambda p: inside(np.asarray(p) + (place.x_mm, 0.0, 0.0)))
        else:
            fr.iou = evaluator.iou(fr.index, res, view)
    if mesh_path is not None and len(mesh.faces):
        mesh.export(mesh_path)
        fr.mesh_path = str(mesh_path)


def open_source(source):
    """An open recording from a recording object or a path (any format `labkit.io.recording` reads)."""
    if isinstance(source, (str, Path)):
        from ..io import recording

        return recording.open(source)
    return source


def reconstruct_recording(source, model: LoadedModel, mm_per_px: float, options: ReconOptions | None = None, *,
                          crosstalk: np.ndarray | None = None, frames: tuple[int, int] | None = None,
                          out_dir: str | Path | None = None, evaluator: FrameEvaluator | None = None,
                          done: set | None = None, on_frame: Callable[["FrameResult"], None] | None = None,
                          on_setup: Callable[[PreparedSequence], None] | None = None,
                          prepared: PreparedSequence | None = None) -> "SequenceResult":
    """Reconstruct frames [a, b) of a recording (see the module docstring); `done` lists frames to skip.

    `source`: an open recording (labkit.io) or its path. `crosstalk`: (3, 3) matrix the frames
    are unmixed with (None: the model's training matrix). `evaluator`: a ground truth to compare
    with (labkit.recon.evaluate), or None. `on_setup(PreparedSequence)` is called once the
    sequence is prepared, `on_frame(FrameResult)` after each frame, with the frame's mesh in
    `FrameResult.mesh` for that call only (to measure it without a file). `prepared`: the result of
    `prepare_sequence` for this recording, model, scale, crosstalk and options, made earlier
    (the caller vouches for that); the preparation is then skipped.
    """
    options = options or ReconOptions()
    rec = open_source(source)
    fam = families.get(model.variant)
    if fam.needs_colour and is_mono(rec):
        mono = ", ".join(f"{f.name} ({f.code})" for f in families.families().values() if not f.needs_colour)
        raise ModelError(f"{rec.header_path}: a {fam.name} ({fam.code}) model reads {fam.reads}, but this is a "
                         f"one-plane {rec.header.color} recording; use a model that reads mono frames: {mono} "
                         f"(--variant {families.default_for(False)})")
    a, b = frames or (0, len(rec))
    if not 0 <= a < len(rec) or b <= a:
        raise LabkitError(f"{rec.header_path}: frames {a}:{b} are outside the recording's {len(rec)} frames")
    b = min(b, len(rec))
    prep = prepared if prepared is not None else prepare_sequence(rec, model, mm_per_px, crosstalk, options)
    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    if on_setup:
        on_setup(prep)
    results = []
    for i in range(a, b):
        if done and i in done:
            continue
        t0 = time.perf_counter()
        fr = FrameResult(i, rec.header.time_s(i), False)
        if prep.size_problem:
            fr.reason = prep.size_problem
        else:
            path = out / f"frame_{i:05d}.{options.mesh_format}" if out is not None else None
            reconstruct_frame(rec[i], prep, model, options, fr, evaluator, path)
        fr.seconds = time.perf_counter() - t0
        results.append(fr)
        if on_frame:
            on_frame(fr)
        fr.mesh = None
    result = SequenceResult(results, prep.measurement, prep.line, model.sha256, options.resolution, crop=prep.crop,
                            view=prep.view, levels=prep.levels, setup=prep.setup)
    finish_metrics(result)
    return result


def finish_metrics(result: SequenceResult, all_frames: list | None = None) -> None:
    """delta_V and sigma_V over the reconstructed frames (the paper's definitions), mean IoU."""
    frames = all_frames if all_frames is not None else result.frames
    vols = np.array([f.volume_mm3 for f in frames if f.ok])
    if result.measurement is not None and len(vols):
        V = result.measurement.V_GT_mm3
        result.delta_V = float(abs(V - vols.mean()) / V)
        result.sigma_V = float(vols.std() / V)
    ious = [f.iou for f in frames if f.ok and np.isfinite(f.iou)]
    result.mean_iou = float(np.mean(ious)) if ious else float("nan")


def model_reference(path: str | Path, relpath: Callable[[Path], str] | None = None) -> str:
    """How a run names its model file: 'bundled:pifu_small_C.pt' for a model shipped with labkit
    (its place in site-packages means nothing on another machine; the sha256 pins it), otherwise
    the path, relative to the session file when `relpath` (a session's) is given."""
    p = Path(path).resolve()
    try:
        return f"bundled:{p.relative_to(BUNDLED.resolve()).as_posix()}"
    except ValueError:
        return Path(relpath(p)).as_posix() if relpath else str(p)  # '/' also on Windows: portable
