"""Reconstruct a recorded impact frame by frame: calibrate, crop, infer, mesh, measure, store.

    result = reconstruct_recording(header, model, mm_per_px=0.02, resolution=128, out_dir=...)

One crop and scale per sequence (the same for every frame, so volumes stay comparable): the
model's square view, scaled with the drop (scale-free: side fov_mm x D0 / D0_train, so that the
drop fills the input as the training drops filled theirs, whatever its size and the pixel scale),
its bottom below the substrate line, centred on the drop's axis found from the pre-impact frames;
the substrate's tilt is rotated out. D0 is the measured one, or (no falling drop in the clip) the
equivalent diameter of the first complete silhouette. A drop with fewer than MIN_DROP_PX camera
pixels across, or larger than the frame, is flagged by name on every frame and not reconstructed.

Camera levels come from the recording (`camera_levels`): its own bit depth's saturation, the
dark level of its darkest region (or given), and a gain that puts its background where the
training images' was; mono exports are reconstructed from their one plane (E models only).
The substrate line's kind (dark band, grey edge, mirror) is detected (labkit.calib.substrate).

Frames the network cannot be trusted on (no drop, drop touching the crop border or leaving the
camera frame, saturated glare) are flagged with the reason and not reconstructed. The occupancy
is carved to the silhouette's cylinder (orthographic camera: nothing lies outside it), and each
reconstruction is checked against what the camera saw (silhouette reprojection IoU, depth extent
against the in-plane width, volume against V_GT); a failed check marks the frame suspect, with
the reason, but keeps its volume.

Per frame: volume (uL), surface area (mm^2), in-plane (x-z) and out-of-plane (y-z) contours, and
the mesh in mm (camera frame: x right, y away from the camera, z up from the substrate). Per
sequence: V_GT from the falling drop, bias delta_V = |V_GT - mean V| / V_GT and uncertainty
sigma_V = std(V) / V_GT as the paper defines them; 3D-IoU when a ground-truth sidecar exists
(evaluation only: reconstruction itself never reads it).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .. import __version__
from scipy import ndimage

from ..calib.drop import DropMeasurement, measure_sequence
from ..calib.substrate import SubstrateLine, detect_substrate_line
from ..errors import CalibrationError
from ..io import photron
from ..liquids import WATER, Liquid
from .data import View
from .infer import (BUNDLED, LoadedModel, carve_field, contours, extract_narrow_band, mesh_from_field, network_field,
                    occupancy_iou, silhouette_field)
from .preprocess import input_options, network_input, shadow_mask, unmix


@dataclass
class Crop:
    """Affine map from the model view (S x S px) into a camera frame (col, row)."""

    matrix: np.ndarray  # (2, 3): frame (col, row) = M @ (u, v, 1)
    mm_per_px: float
    axis_col: float
    line: SubstrateLine

    def apply(self, frame: np.ndarray, size: int, border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
        f = frame.astype(np.float32)
        scale = np.hypot(self.matrix[0, 0], self.matrix[1, 0])  # frame px per view px
        if scale > 1.2:  # anti-alias before downsampling
            f = cv2.GaussianBlur(f, (0, 0), 0.45 * scale)
        return cv2.warpAffine(f, self.matrix, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=border)


def make_crop(view: View, mm_per_px: float, axis_col: float, line: SubstrateLine) -> Crop:
    """The view's square in a frame: side fov_mm, bottom z_bottom_mm below the line, centred on the axis."""
    theta = math.atan(line.slope)
    c, si = math.cos(theta), math.sin(theta)
    row0 = line.row_at(axis_col)
    # view pixel (u, v) centre -> world (x, z) -> frame (col, row) along the tilted line
    x0 = -view.half
    z1 = view.z_bottom_mm + view.fov_mm
    # view pixel (u, v) -> world x = x0 + (u + 0.5) px_v, z = z1 - (v + 0.5) px_v (mm) -> frame pixels:
    # +x runs along the line (c, si), +z (up) across it (si, -c), in (col, row)
    px_v = view.fov_mm / view.size_px
    A = np.array([[c, si], [si, -c]]) / mm_per_px  # (x, z) mm -> (dcol, drow) px
    lin = A @ np.array([[px_v, 0.0], [0.0, -px_v]])
    off = A @ np.array([x0 + 0.5 * px_v, z1 - 0.5 * px_v]) + np.array([axis_col, row0])
    M = np.concatenate([lin, off[:, None]], 1)
    return Crop(M, mm_per_px, axis_col, line)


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


# ---------------------------------------------------------------- camera levels

#: the training images' background: 95th percentile of the unmixed blue channel of a view rendered
#: with the rig's optics (labkit.synth), divided by the model's gain (measured: 0.8625-0.8627 on
#: falling, spreading and sessile views, with and without the lateral LEDs; the demo export's first
#: frame gives 0.8630). A camera's own gain is set so that its background lands here too.
TRAINING_BACKGROUND = 0.8626


@dataclass
class CameraLevels:
    """Dark level, saturation and gain of one recording, in its own counts, and where each came from."""

    dark: float | np.ndarray  # counts (scalar, or (3,) per colour channel)
    saturation: float  # counts at which a channel clips
    gain: float  # counts of light signal that the network sees as 1.0
    bits: int  # significant bits per channel
    mono: bool
    source: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"dark": np.asarray(self.dark, float).tolist(), "saturation": self.saturation, "gain": self.gain,
                "bits": self.bits, "mono": self.mono, "source": self.source}


def is_mono(rec) -> bool:
    """A recording whose frames are one plane (mono, or an undemosaiced Raw/Bayer CFA plane)."""
    return len(rec.frame_shape) == 2


def _significant_bits(rec) -> tuple[int, int]:
    h = rec.header
    stored = h.channel_bits
    eff = int(h.effective_bit_depth or stored)
    return min(eff, stored) if eff else stored, stored


def estimate_dark(frames: np.ndarray) -> tuple[float | np.ndarray, str]:
    """Dark level (counts) from the darkest extended region of some frames (n, H, W[, 3]).

    The darkest pixels (within 5 % of the background-to-darkest range above the 0.5th percentile)
    are a dark substrate band or the silhouette of a diffusely backlit drop: the level the 50 %
    contour should sit halfway above. Their median is the dark level (per colour channel). A
    sequence with no region darker than 30 % of its background has none to offer: 0 is returned and
    the source says so.
    """
    f = np.asarray(frames, np.float64)
    b = f[..., 2] if f.ndim == 4 else f
    bg = float(np.percentile(b, 90))
    lo = float(np.percentile(b, 0.5))
    sel = b <= lo + 0.05 * (bg - lo)
    if sel.sum() < 50 or np.median(b[sel]) > 0.3 * bg:
        return 0.0, "no dark region in the data (nothing below 30 % of the background): 0 assumed"
    dark = np.median(f[sel], axis=0)
    return (float(dark) if np.ndim(dark) == 0 else dark), f"from the data: median of the darkest {int(sel.sum())} px"


def _signal(frames: np.ndarray, T: np.ndarray, dark, mono: bool) -> np.ndarray:
    """Backlight signal (n, H, W) float32, dark subtracted: the mono plane, or the unmixed blue."""
    if mono:
        return np.asarray(frames, np.float32) - np.float32(np.asarray(dark, np.float32).mean())
    lights, _ = unmix(frames, T, dark)
    return lights[..., 2]


def camera_levels(rec, crosstalk: np.ndarray, dark: float | None = None, gain: float | None = None,
                  sample: int = 8) -> CameraLevels:
    """Dark level, saturation and gain of a recording: given, else from the data (never the renders' constants).

    Saturation is the recording's own full scale (2^bits - 1 of its significant bits, shifted up
    when the header puts them on the "Higher" side). The gain puts the recording's background
    (95th percentile of frame 0's backlight signal) where the training images' was
    (TRAINING_BACKGROUND), so a glare point is as bright against it as in training.
    """
    mono = is_mono(rec)
    bits, stored = _significant_bits(rec)
    sat = float(2 ** bits - 1)
    if rec.header.effective_bit_side.lower().startswith("h") and stored > bits:
        sat = float((2 ** bits - 1) << (stored - bits))
    src = {"saturation": f"{bits}-bit data: {sat:g} counts"}
    if dark is None:
        idx = np.unique(np.linspace(0, len(rec) - 1, min(sample, len(rec))).astype(int))
        dark, src["dark"] = estimate_dark(np.stack([rec[int(i)] for i in idx]))
    else:
        src["dark"] = "given"
    if gain is None:
        bg = float(np.percentile(_signal(rec[0][None], crosstalk, dark, mono)[0], 95))
        if bg <= 0:
            raise CalibrationError(f"{rec.header_path}: frame 0 shows no backlight above the dark level")
        gain = bg / TRAINING_BACKGROUND
        src["gain"] = f"from the data: frame 0's background {bg:.1f} counts = {TRAINING_BACKGROUND} of full scale"
    else:
        src["gain"] = "given"
    if not mono:
        src["crosstalk"] = "as given (calibration or the model's training matrix; see the caller)"
    return CameraLevels(dark, sat, float(gain), bits, mono, src)


# ---------------------------------------------------------------- calibration of a sequence

@dataclass
class Calibration:
    """What a sequence's first pass gives: substrate line, drop measurement (None if none), levels."""

    line: SubstrateLine
    measurement: DropMeasurement | None
    levels: CameraLevels
    signal: np.ndarray  # (n, H, W) float32 backlight signal of every frame
    measure_error: str = ""


def calibrate(rec, mm_per_px: float, crosstalk: np.ndarray, dark: float | None = None,
              line: SubstrateLine | None = None, pre_frames: int = 11, substrate_kind: str = "auto",
              line_row: float | None = None, liquid: Liquid = WATER, gain: float | None = None,
              require_measurement: bool = True) -> Calibration:
    """Levels, substrate line (kind detected unless given) and the drop measurement of a recording.

    With `require_measurement=False` a sequence without enough pre-impact frames still calibrates
    (measurement None, the reason in `measure_error`).
    """
    levels = camera_levels(rec, crosstalk, dark, gain)
    chunks = [_signal(block, crosstalk, levels.dark, levels.mono) for _, block in rec.iter_chunks(frames=32, reuse=True)]
    blue = np.concatenate(chunks)
    if line is None:
        line = detect_substrate_line(blue, substrate_kind, line_row)
    mid = blue.shape[2] / 2
    meas, why = None, ""
    try:
        meas = measure_sequence(blue, float(line.row_at(mid)), mm_per_px, rec.header.fps, liquid=liquid,
                                pre_frames=pre_frames)
    except CalibrationError as exc:
        if require_measurement:
            raise
        why = str(exc)
    return Calibration(line, meas, levels, blue, why)


def calibrate_sequence(rec, mm_per_px: float, crosstalk: np.ndarray, dark: float | None = None,
                       line: SubstrateLine | None = None, pre_frames: int = 11, **kw
                       ) -> tuple[SubstrateLine, DropMeasurement]:
    """(substrate line, drop measurement) of a recording; see `calibrate` (dark None: from the data)."""
    cal = calibrate(rec, mm_per_px, crosstalk, dark, line, pre_frames, **kw)
    return cal.line, cal.measurement


# ---------------------------------------------------------------- the scale-free view

#: fewest camera pixels across D0 (the model sees D0 as about 56 of its 128 px; below half that,
#: the crop would invent detail by upsampling more than 2x)
MIN_DROP_PX = 28.0


def training_D0_mm(model: LoadedModel) -> float:
    """Drop diameter (mm) the model's training sequences had (labkit.synth's default unless stored)."""
    dc = model.meta.get("dataset_config") or {}
    if "D0_mm" in dc:
        return float(dc["D0_mm"])
    from ..synth.impact import ImpactSequence

    return float(ImpactSequence.__dataclass_fields__["D0_mm"].default)


def scaled_view(view: View, D0_mm: float, D0_train_mm: float) -> View:
    """The model's view scaled so a drop of D0_mm fills it as the training drop filled the model's."""
    s = D0_mm / D0_train_mm
    return View(view.fov_mm * s, view.z_bottom_mm * s, view.size_px)


def extent_D0_mm(blue: np.ndarray, line_row: float, mm_per_px: float) -> float | None:
    """Equivalent diameter (mm) of the first complete silhouette: its body of revolution's volume."""
    from ..calib.drop import filled_silhouette

    for g in blue:
        sil = filled_silhouette(g, float(np.percentile(g, 90)))
        sil[int(math.floor(line_row)):] = False
        lab, n = ndimage.label(sil)
        if not n:
            continue
        sizes = ndimage.sum(sil, lab, np.arange(1, n + 1))
        body = lab == int(np.argmax(sizes)) + 1
        if body.sum() < 20 or body[0].any() or body[:, 0].any() or body[:, -1].any():
            continue
        w = body.sum(1).astype(float)  # width per row, px
        V = float(np.sum(math.pi * (w / 2) ** 2)) * mm_per_px ** 3
        return (6 * V / math.pi) ** (1 / 3)
    return None


def size_problem(D0_mm: float, mm_per_px: float, frame_shape: tuple) -> str:
    """Why a drop of D0_mm cannot be reconstructed at this pixel scale and frame size ('' if it can)."""
    d_px = D0_mm / mm_per_px
    if d_px < MIN_DROP_PX:
        return (f"drop too small: D0 {D0_mm:.3f} mm spans {d_px:.1f} camera px at {mm_per_px:g} mm/px; "
                f"the model needs at least {MIN_DROP_PX:g} px across")
    H, W = frame_shape[:2]
    if d_px > min(H, W):
        return (f"drop too large: D0 {D0_mm:.3f} mm spans {d_px:.0f} px, more than the {W}x{H} px frame holds")
    return ""


# ---------------------------------------------------------------- checks against what the camera saw

#: a frame is suspect when its reconstruction's silhouette overlaps the camera's by less than this
MIN_REPROJECTION_IOU = 0.9
#: ... when its depth (y) extent is this far from its in-plane (x) width (ratio or its inverse)
MAX_DEPTH_RATIO = 1.7
#: ... when its volume is this far from V_GT (relative)
MAX_VOLUME_ERROR = 0.15

CHECK_BITS = {"reprojection": 1, "depth": 2, "volume": 4}


def check_frame(res, mesh, sil_field: Callable, V_GT: float | None) -> tuple[dict, int, str]:
    """Reprojection IoU, depth/width ratio and V/V_GT of one reconstruction; (values, check bits, reason)."""
    occ = res.values > 0.5
    proj = occ.any(axis=1)  # (x, z) nodes: anything along the camera axis
    n = res.resolution
    ax = np.arange(n + 1) / n * 2.0 - 1.0
    X, Z = np.meshgrid(ax, ax, indexing="ij")
    seen = sil_field(np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)).reshape(X.shape) > 0.5
    union = (proj | seen).sum()
    iou = float((proj & seen).sum() / union) if union else 1.0
    vals = {"reproj_iou": iou, "depth_ratio": float("nan"), "volume_ratio": float("nan")}
    bits, why = 0, []
    if iou < MIN_REPROJECTION_IOU:
        bits |= CHECK_BITS["reprojection"]
        why.append(f"silhouette reprojection IoU {iou:.2f} < {MIN_REPROJECTION_IOU}")
    if len(mesh.faces):
        ext = mesh.bounds[1] - mesh.bounds[0]
        if ext[0] > 0:
            r = float(ext[1] / ext[0])
            vals["depth_ratio"] = r
            if not 1 / MAX_DEPTH_RATIO <= r <= MAX_DEPTH_RATIO:
                bits |= CHECK_BITS["depth"]
                why.append(f"depth extent {ext[1]:.2f} mm vs in-plane width {ext[0]:.2f} mm (ratio {r:.2f})")
    if V_GT and np.isfinite(V_GT) and len(mesh.faces):
        q = float(mesh.volume) / V_GT
        vals["volume_ratio"] = q
        if abs(q - 1) > MAX_VOLUME_ERROR:
            bits |= CHECK_BITS["volume"]
            why.append(f"volume {100 * (q - 1):+.0f} % off V_GT")
    return vals, bits, "; ".join(why)


def reconstruct_recording(header, model: LoadedModel, mm_per_px: float, resolution: int = 128,
                          frames: tuple[int, int] | None = None, out_dir: str | Path | None = None,
                          crosstalk: np.ndarray | None = None, dark: float | None = None,
                          truth: dict | None = None, done: set | None = None, coarse: int = 32,
                          on_frame: Callable[[FrameResult], None] | None = None,
                          mesh_format: str = "ply", substrate_kind: str = "auto",
                          line_row: float | None = None, carve: bool = True, scale_free: bool = True,
                          gain: float | None = None, liquid: Liquid = WATER, rec=None,
                          on_setup: Callable[[dict], None] | None = None) -> SequenceResult:
    """Reconstruct frames [a, b) of an export (see module docstring). `done` lists frames to skip.

    `header`: a Photron header path (or pass an open recording as `rec`, e.g. an images folder).
    `dark`, `gain`: camera counts; None takes them from the data (`camera_levels`). `carve`: cut
    the occupancy to the silhouette's cylinder. `scale_free`: the view follows the drop's D0 (False:
    the model's fixed training view in mm).
    """
    from ..errors import LabkitError, ModelError

    rec = rec if rec is not None else photron.open(header)
    if model.variant == "C" and is_mono(rec):
        raise ModelError(f"{header}: a C model needs the colour glare points (red and green LEDs), but this is a "
                         f"one-plane {rec.header.color} export; use an E model (--variant E)")
    pre = model.meta["preprocess"]
    T = np.asarray(crosstalk if crosstalk is not None else pre["crosstalk"], float)
    cal = calibrate(rec, mm_per_px, T, dark, None, substrate_kind=substrate_kind, line_row=line_row,
                    liquid=liquid, gain=gain, require_measurement=False)
    line, meas, lv = cal.line, cal.measurement, cal.levels
    if crosstalk is None and not lv.mono:
        lv.source["crosstalk"] = "the model's training matrix (no crosstalk calibration given)"
    row_mid = float(line.row_at(rec.frame_shape[1] / 2))
    from ..calib.drop import drop_contour, fit_ellipse

    if meas is not None:
        cols = []
        for i in meas.pre_impact_frames:
            b = cal.signal[i]
            cols.append(fit_ellipse(drop_contour(b, float(np.percentile(b, 90)), float(line.row_at(b.shape[1] / 2)))).col)
        axis_col = float(np.mean(cols))
        D0, size_from = meas.D0_mm, "measured D0"
    else:
        D0 = extent_D0_mm(cal.signal, row_mid, mm_per_px)
        if D0 is None:
            raise CalibrationError(f"{header}: no drop measurement ({cal.measure_error}) and no complete "
                                   "silhouette to size the view from")
        axis_col = _silhouette_axis(cal.signal, row_mid)
        size_from = f"silhouette extent (no D0: {cal.measure_error})"
    D0_train = training_D0_mm(model)
    view = scaled_view(model.view, D0, D0_train) if scale_free else model.view
    problem = size_problem(D0, mm_per_px, rec.frame_shape)
    crop = make_crop(view, mm_per_px, axis_col, line)
    S = view.size_px
    # which view pixels come from inside the camera frame (the rest is replicated border)
    inside_frame = crop.apply(np.ones(rec.frame_shape[:2], np.float32), S, border=cv2.BORDER_CONSTANT) > 0.99
    a, b = frames or (0, len(rec))
    if not 0 <= a < len(rec) or b <= a:
        raise LabkitError(f"{header}: frames {a}:{b} are outside the recording's {len(rec)} frames")
    b = min(b, len(rec))
    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    seq = None
    if truth is not None:
        from ..synth.camera import sequence_from_truth

        seq = sequence_from_truth(truth)
    V_GT = meas.V_GT_mm3 if meas is not None else None
    setup = {"view": view.to_dict(), "view_from": size_from, "D0_view_mm": D0, "D0_train_mm": D0_train,
             "scale_free": scale_free, "carve": carve, "size_problem": problem,
             "levels": lv.to_dict(), "substrate_line": line.to_dict(), "liquid": liquid.to_dict()}
    if on_setup:
        on_setup(setup)
    results = []
    for i in range(a, b):
        if done and i in done:
            continue
        t0 = time.perf_counter()
        t_s = rec.header.time_s(i)
        fr = FrameResult(i, t_s, False)
        if problem:
            fr.reason = problem
        else:
            raw = rec[i].astype(np.float32)
            if lv.mono:
                cropped = crop.apply(raw, S)
                sat = cropped >= lv.saturation * 0.999
                lights = np.zeros(cropped.shape + (3,), np.float32)
                lights[..., 2] = cropped - float(np.mean(lv.dark))
            else:
                cropped = crop.apply(raw, S)
                lights, sat = unmix(cropped, T, lv.dark, saturation=lv.saturation * 0.999)
            blue = lights[..., 2]
            bg = float(np.percentile(blue, 95))
            mask = shadow_mask(blue, bg, substrate_row=view.substrate_row)
            if not mask.any():
                fr.reason = "no drop in the view"
            elif mask[0].any() or mask[:, 0].any() or mask[:, -1].any():
                fr.reason = "drop touches the border of the view"
            elif (mask & ~ndimage.binary_erosion(inside_frame, iterations=1)).any():
                fr.reason = "drop leaves the camera frame"
            elif (sat & mask).sum() > 0.05 * mask.sum():
                fr.reason = f"{100 * (sat & mask).sum() / mask.sum():.0f} % of the drop is saturated"
            else:
                x = network_input(lights, mask, model.variant, lv.gain, **input_options(pre))
                sil = silhouette_field(blue, bg, mask, view.substrate_row)
                field_fn = network_field(model, x)
                if carve:
                    field_fn = carve_field(field_fn, sil)
                res = extract_narrow_band(field_fn, resolution, coarse=min(coarse, resolution))
                mesh = mesh_from_field(res, view)
                fr.ok = True
                fr.queries = res.queries
                fr.volume_mm3 = float(mesh.volume) if len(mesh.faces) else 0.0
                fr.area_mm2 = float(mesh.area) if len(mesh.faces) else 0.0
                fr.contours = contours(mesh)
                fr.checks_values, fr.checks, fr.reason = check_frame(res, mesh, sil, V_GT)
                if seq is not None:
                    shape = seq.shape_at(t_s)
                    fr.true_volume_mm3 = shape.volume_mm3
                    fr.iou = occupancy_iou(res, view, shape.contains)
                if out is not None and len(mesh.faces):
                    p = out / f"frame_{i:05d}.{mesh_format}"
                    mesh.export(p)
                    fr.mesh_path = str(p)
        fr.seconds = time.perf_counter() - t0
        results.append(fr)
        if on_frame:
            on_frame(fr)
    result = SequenceResult(results, meas, line, model.sha256, resolution, crop=crop)
    result.view = view
    result.levels = lv
    result.setup = setup
    finish_metrics(result)
    return result


def _silhouette_axis(blue: np.ndarray, line_row: float) -> float:
    """Column of the drop's axis from the first frame with a silhouette above the line (its centroid)."""
    from ..calib.drop import filled_silhouette

    for g in blue:
        sil = filled_silhouette(g, float(np.percentile(g, 90)))
        sil[int(math.floor(line_row)):] = False
        if sil.sum() >= 20:
            return float(np.argwhere(sil)[:, 1].mean())
    raise CalibrationError("no drop silhouette above the substrate line in any frame")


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


def provenance(model: LoadedModel, resolution: int, view: View | None = None,
               relpath: Callable[[Path], str] | None = None) -> dict:
    """Run attributes; `view` is the (scale-free) view the run used, the model's own if not given;
    `relpath`: the session's, to store a user's model file relative to the session file."""
    return {"model_sha256": model.sha256, "model_path": model_reference(model.path, relpath),
            "model_config": json.dumps(model.meta["config"]),
            "variant": model.variant, "resolution": resolution, "labkit_version": __version__,
            "view": json.dumps((view or model.view).to_dict()), "model_view": json.dumps(model.view.to_dict())}

