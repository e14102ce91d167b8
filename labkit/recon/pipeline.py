"""Reconstruct a recorded impact frame by frame: calibrate, crop, infer, mesh, measure, store.

    result = reconstruct_recording(header, model, mm_per_px=0.02, resolution=128, out_dir=...)

One crop and scale per sequence (the same for every frame, so volumes stay comparable): the
model's square view (fov_mm wide, its bottom z_bottom_mm below the substrate line) centred on the
drop's axis, found from the pre-impact frames; the substrate's tilt is rotated out. Frames the
network cannot be trusted on (no drop, drop touching the crop border, saturated glare) are
flagged with the reason and not reconstructed.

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
from ..calib.drop import DropMeasurement, measure_sequence
from ..calib.substrate import SubstrateLine, fit_substrate_line
from ..io import photron
from .data import View
from .infer import LoadedModel, contours, extract_narrow_band, mesh_from_field, network_field, occupancy_iou
from .preprocess import glare_options, network_input, shadow_mask, unmix


@dataclass
class Crop:
    """Affine map from the model view (S x S px) into a camera frame (col, row)."""

    matrix: np.ndarray  # (2, 3): frame (col, row) = M @ (u, v, 1)
    mm_per_px: float
    axis_col: float
    line: SubstrateLine

    def apply(self, frame: np.ndarray, size: int) -> np.ndarray:
        f = frame.astype(np.float32)
        scale = np.hypot(self.matrix[0, 0], self.matrix[1, 0])  # frame px per view px
        if scale > 1.2:  # anti-alias before downsampling
            f = cv2.GaussianBlur(f, (0, 0), 0.45 * scale)
        return cv2.warpAffine(f, self.matrix, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)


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

    def summary(self) -> dict:
        ok = [f for f in self.frames if f.ok]
        return {"frames": len(self.frames), "reconstructed": len(ok), "flagged": len(self.frames) - len(ok),
                "V_GT_mm3": self.measurement.V_GT_mm3 if self.measurement else float("nan"),
                "delta_V": self.delta_V, "sigma_V": self.sigma_V, "mean_iou": self.mean_iou,
                "seconds_per_frame": float(np.mean([f.seconds for f in ok])) if ok else float("nan"),
                "queries_per_frame": float(np.mean([f.queries for f in ok])) if ok else float("nan"),
                "model_sha256": self.model_sha256, "resolution": self.resolution,
                "substrate_line": self.line.to_dict()}


def _blue(frames: np.ndarray, T: np.ndarray, dark: float) -> np.ndarray:
    if frames.ndim == 3:  # mono camera: the backlight alone
        return frames.astype(np.float32) - dark
    lights, _ = unmix(frames, T, dark)
    return lights[..., 2]


def calibrate_sequence(rec, mm_per_px: float, crosstalk: np.ndarray, dark: float,
                       line: SubstrateLine | None = None, pre_frames: int = 11) -> tuple[SubstrateLine, DropMeasurement]:
    """Substrate line from the first frame (the drop not yet in view) and the drop measurements."""
    chunks = [_blue(block, crosstalk, dark) for _, block in rec.iter_chunks(frames=32)]
    blue = np.concatenate(chunks)
    if line is None:
        line = fit_substrate_line(blue[0])
    mid = blue.shape[2] / 2
    meas = measure_sequence(blue, float(line.row_at(mid)), mm_per_px, rec.header.fps, pre_frames=pre_frames)
    return line, meas


def reconstruct_recording(header: str | Path, model: LoadedModel, mm_per_px: float, resolution: int = 128,
                          frames: tuple[int, int] | None = None, out_dir: str | Path | None = None,
                          crosstalk: np.ndarray | None = None, dark: float | None = None,
                          truth: dict | None = None, done: set | None = None, coarse: int = 32,
                          on_frame: Callable[[FrameResult], None] | None = None,
                          mesh_format: str = "ply") -> SequenceResult:
    """Reconstruct frames [a, b) of an export (see module docstring). `done` lists frames to skip."""
    rec = photron.open(header)
    pre = model.meta["preprocess"]
    T = np.asarray(crosstalk if crosstalk is not None else pre["crosstalk"], float)
    dk = float(dark if dark is not None else pre["dark_counts"])
    gain = float(pre["gain"])
    line, meas = calibrate_sequence(rec, mm_per_px, T, dk)
    # the drop's axis: the ellipse centres of the pre-impact frames
    from ..calib.drop import drop_contour, fit_ellipse

    cols = []
    for i in meas.pre_impact_frames:
        b = _blue(rec[i][None], T, dk)[0]
        cols.append(fit_ellipse(drop_contour(b, float(np.percentile(b, 90)), float(line.row_at(b.shape[1] / 2)))).col)
    axis_col = float(np.mean(cols))
    crop = make_crop(model.view, mm_per_px, axis_col, line)
    view = model.view
    S = view.size_px
    a, b = frames or (0, len(rec))
    if not 0 <= a < len(rec) or b <= a:
        from ..errors import LabkitError

        raise LabkitError(f"{header}: frames {a}:{b} are outside the recording's {len(rec)} frames")
    b = min(b, len(rec))
    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    seq = None
    if truth is not None:
        from ..synth.camera import sequence_from_truth

        seq = sequence_from_truth(truth)
    sat_level = 2 ** int(pre.get("bits", 12)) - 1
    results = []
    for i in range(a, b):
        if done and i in done:
            continue
        t0 = time.perf_counter()
        t_s = rec.header.time_s(i)
        frame = rec[i].astype(np.float32)
        if frame.ndim == 2:
            frame = np.repeat(frame[..., None], 3, -1)
        cropped = crop.apply(frame, S)
        lights, sat = unmix(cropped, T, dk, saturation=sat_level * 0.999)
        blue = lights[..., 2]
        bg = float(np.percentile(blue, 95))
        mask = shadow_mask(blue, bg, substrate_row=view.substrate_row)
        fr = FrameResult(i, t_s, False)
        if not mask.any():
            fr.reason = "no drop in the view"
        elif mask[0].any() or mask[:, 0].any() or mask[:, -1].any():
            fr.reason = "drop touches the border of the view"
        elif (sat & mask).sum() > 0.05 * mask.sum():
            fr.reason = f"{100 * (sat & mask).sum() / mask.sum():.0f} % of the drop is saturated"
        else:
            x = network_input(lights, mask, model.variant, gain, **glare_options(pre))
            field_fn = network_field(model, x)
            res = extract_narrow_band(field_fn, resolution, coarse=min(coarse, resolution))
            mesh = mesh_from_field(res, view)
            fr.ok = True
            fr.queries = res.queries
            fr.volume_mm3 = float(mesh.volume) if len(mesh.faces) else 0.0
            fr.area_mm2 = float(mesh.area) if len(mesh.faces) else 0.0
            fr.contours = contours(mesh)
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


def provenance(model: LoadedModel, resolution: int) -> dict:
    return {"model_sha256": model.sha256, "model_path": str(model.path), "model_config": json.dumps(model.meta["config"]),
            "variant": model.variant, "resolution": resolution, "labkit_version": __version__,
            "view": json.dumps(model.view.to_dict())}

