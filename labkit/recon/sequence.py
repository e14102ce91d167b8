"""Preparing a recorded sequence for reconstruction: calibration, drop size, view and crop.

    prep = prepare_sequence(rec, model, mm_per_px, crosstalk, options)
    prep.crop, prep.view, prep.levels, prep.line, prep.measurement, prep.setup

One scale per sequence (the same for every frame, so volumes stay comparable): the model's
square view, scaled with the drop (scale-free: side fov_mm x D0 / D0_train, so that the drop
fills the input as the training drops filled theirs, whatever its size and the pixel scale),
its bottom below the substrate line, centred on the drop's axis found from the pre-impact frames;
the substrate's tilt is rotated out. D0 is the measured one, or (no falling drop in the clip) the
equivalent diameter of the first complete silhouette. A drop with fewer than MIN_DROP_PX camera
pixels across, or larger than the frame, is named in `size_problem` (every frame is then flagged).

That view standing on the substrate line reaches about 2.1 D0 above it, so a drop in free flight
higher up would leave it. A frame whose drop is in free flight (its whole silhouette in the
camera frame, its lowest point more than FLIGHT_GAP_D0 x D0 above the substrate line) gets a
view of its own (`PreparedSequence.placement`): the same size, centred across on the
silhouette's bounding box and moved up the frame so that the box's centre lies
(FLIGHT_GAP_D0 + 1/2) D0 above the view's z = 0 row, where the training views' pre-contact drops
are. World coordinates stay the sequence's (x along the substrate from the axis, z up from it),
so the mesh comes out at the drop's true height; once the view's bottom is above the substrate
(z_bottom_mm > 0) no rows are masked as substrate. A drop on the substrate or within
FLIGHT_GAP_D0 x D0 of it, and every frame with the model's fixed view, keep the standing view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage

from ..calib.drop import DropMeasurement, drop_contour, filled_silhouette, fit_ellipse, measure_sequence
from ..calib.substrate import SubstrateLine, detect_substrate_line
from ..errors import CalibrationError
from ..liquids import WATER, Liquid
from .data import View
from .infer import LoadedModel
from .levels import CameraLevels, backlight_signal, camera_levels
from .options import ReconOptions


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


def crop_geometry(crop: Crop) -> dict[str, float]:
    """Where the model's world (x, z) in mm lies in a camera frame (a run's `geometry` attribute).

    frame (col, row) = (axis_col, row0) + [[cos t, sin t], [sin t, -cos t]] @ (x, z) / mm_per_px,
    t = atan(slope) of the substrate line (x along it, z up from it).
    """
    return {"axis_col": float(crop.axis_col), "row0": float(crop.line.row_at(crop.axis_col)),
            "slope": float(crop.line.slope), "mm_per_px": float(crop.mm_per_px)}


def world_to_frame(geometry: dict[str, float], xz_mm: np.ndarray) -> np.ndarray:
    """(k, 2) world (x, z) mm -> (k, 2) frame (col, row) px with a run's `geometry` attribute."""
    t = math.atan(geometry["slope"])
    c, si = math.cos(t), math.sin(t)
    A = np.array([[c, si], [si, -c]]) / geometry["mm_per_px"]
    return np.asarray(xz_mm, float) @ A.T + np.array([geometry["axis_col"], geometry["row0"]])


def make_crop(view: View, mm_per_px: float, axis_col: float, line: SubstrateLine, x_mm: float = 0.0) -> Crop:
    """The view's square in a frame: side fov_mm, bottom at z_bottom_mm (mm above the line; negative:
    below it), its centre at world x = `x_mm` (mm along the line from the axis column)."""
    theta = math.atan(line.slope)
    c, si = math.cos(theta), math.sin(theta)
    row0 = line.row_at(axis_col)
    # view pixel (u, v) centre -> world (x, z) -> frame (col, row) along the tilted line
    x0 = x_mm - view.half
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
class SequenceCalibration:
    """What a sequence's first pass gives: substrate line, drop measurement (None if none), levels."""

    line: SubstrateLine
    measurement: DropMeasurement | None
    levels: CameraLevels
    signal: np.ndarray  # (n, H, W) float32 backlight signal of every frame
    measure_error: str = ""


def calibrate(rec, mm_per_px: float, crosstalk: np.ndarray, dark: float | None = None,
              line: SubstrateLine | None = None, pre_frames: int = 11, substrate_kind: str = "auto",
              line_row: float | None = None, liquid: Liquid = WATER, gain: float | None = None,
              require_measurement: bool = True) -> SequenceCalibration:
    """Levels, substrate line (kind detected unless given) and the drop measurement of a recording.

    With `require_measurement=False` a sequence without enough pre-impact frames still calibrates
    (measurement None, the reason in `measure_error`).
    """
    levels = camera_levels(rec, crosstalk, dark, gain)
    chunks = [backlight_signal(block, crosstalk, levels.dark, levels.mono) for _, block in rec.iter_chunks(frames=32, reuse=True)]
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
    return SequenceCalibration(line, meas, levels, blue, why)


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


def silhouette_axis(blue: np.ndarray, line_row: float) -> float:
    """Column of the drop's axis from the first frame with a silhouette above the line (its centroid)."""
    for g in blue:
        sil = filled_silhouette(g, float(np.percentile(g, 90)))
        sil[int(math.floor(line_row)):] = False
        if sil.sum() >= 20:
            return float(np.argwhere(sil)[:, 1].mean())
    raise CalibrationError("no drop silhouette above the substrate line in any frame")


# ---------------------------------------------------------------- the view of a drop in flight

#: the training views' pre-contact drops (t = -1 ms at 0.5 to 0.85 m/s, labkit.synth.dataset) have
#: their lowest point 0.24 to 0.40 D0 above the substrate, 1/3 D0 at 0.7 m/s. A drop clear of the
#: substrate line by more than this is in free flight and gets a view of its own, in which its
#: silhouette's centre lies where such a drop's is (FLIGHT_GAP_D0 + 1/2) D0 above z = 0; for a
#: sphere just at the threshold that view is the standing one, so the view moves continuously
FLIGHT_GAP_D0 = 1.0 / 3.0
#: fewest pixels a silhouette body needs to count as the drop (specks of noise are smaller)
MIN_BODY_PX = 20


@dataclass
class Flight:
    """Where a drop in free flight is in one frame: silhouette box centre and lowest point in world mm."""

    x_mm: float  # box centre along the substrate line, from the axis column
    z_mm: float  # box centre above the substrate line
    gap_mm: float  # lowest point of the silhouette above the substrate line


def frame_to_world(line: SubstrateLine, axis_col: float, mm_per_px: float, col, row) -> tuple:
    """Frame (col, row) px -> world (x, z) mm: x along the line from the axis column, z up from it."""
    t = math.atan(line.slope)
    c, si = math.cos(t), math.sin(t)
    dc = (np.asarray(col, float) - axis_col) * mm_per_px
    dr = (np.asarray(row, float) - line.row_at(axis_col)) * mm_per_px
    # inverse of (dcol, drow) = [[c, si], [si, -c]] @ (x, z): the matrix is its own inverse
    return c * dc + si * dr, si * dc - c * dr


def find_flight(signal: np.ndarray, line: SubstrateLine, axis_col: float, mm_per_px: float,
                D0_mm: float) -> Flight | None:
    """The drop of one frame's backlight signal (H, W) if it is in free flight, else None.

    The silhouette (darker than half the 90th percentile, glare points filled) above the line: its
    largest body clear of the frame's border (a needle or a drop only partly in the image is not
    taken); None when there is none, when that body holds less than a quarter of a D0 disc (not
    the drop) or when its lowest point is FLIGHT_GAP_D0 x D0 or less above the line.
    """
    H, W = signal.shape
    sil = filled_silhouette(signal, float(np.percentile(signal, 90)))
    rows = np.arange(H)[:, None] + 0.5  # bottom edge of each pixel row
    sil &= rows <= line.row_at(np.arange(W))[None, :]  # only pixels wholly above the line
    lab, n = ndimage.label(sil)
    if not n:
        return None
    edge = np.zeros_like(sil)
    edge[0], edge[-1], edge[:, 0], edge[:, -1] = True, True, True, True
    sizes = ndimage.sum(sil, lab, np.arange(1, n + 1))
    sizes[np.unique(lab[edge & sil]) - 1] = 0  # bodies touching the border
    k = int(np.argmax(sizes))
    if sizes[k] < max(MIN_BODY_PX, 0.25 * math.pi / 4 * (D0_mm / mm_per_px) ** 2):
        return None
    body = lab == k + 1
    r, cl = np.nonzero(body)
    # pixel corners: the silhouette's extent, its lowest point on the pixels' bottom edges
    corners_c = np.concatenate([cl - 0.5, cl + 0.5, cl - 0.5, cl + 0.5])
    corners_r = np.concatenate([r - 0.5, r - 0.5, r + 0.5, r + 0.5])
    x, z = frame_to_world(line, axis_col, mm_per_px, corners_c, corners_r)
    gap = float(z.min())
    if gap <= FLIGHT_GAP_D0 * D0_mm:
        return None
    return Flight(0.5 * float(x.min() + x.max()), 0.5 * float(z.min() + z.max()), gap)


def flight_view(view: View, D0_mm: float, flight: Flight) -> View:
    """The sequence's view lifted so the flying drop's centre is (FLIGHT_GAP_D0 + 1/2) D0 above its
    z = 0 (never lowered below the standing view), to the nearest whole view pixel: the substrate
    line then stays on a pixel row's edge, as in the standing view and the training views. (A
    line across the middle of a row left that row half dark; the drop's mask took it in and
    touched the view's sides, and such frames were flagged.)"""
    px = view.fov_mm / view.size_px
    lift = px * round(max(0.0, flight.z_mm - (FLIGHT_GAP_D0 + 0.5) * D0_mm) / px)
    return View(view.fov_mm, view.z_bottom_mm + lift, view.size_px)


@dataclass
class Placement:
    """The view one frame is reconstructed in and its crop; `flight` None: the standing view."""

    view: View
    crop: Crop
    inside_frame: np.ndarray  # (S, S) bool: view pixels that come from inside the camera frame
    x_mm: float = 0.0  # world x of the view's centre (the mesh is moved by it)
    flight: Flight | None = None


def inside_of(crop: Crop, frame_shape: tuple, size_px: int) -> np.ndarray:
    """(S, S) bool: the view pixels of `crop` that come from inside a camera frame of `frame_shape`."""
    return crop.apply(np.ones(frame_shape[:2], np.float32), size_px, border=cv2.BORDER_CONSTANT) > 0.99


@dataclass
class PreparedSequence:
    """Everything a sequence's frames share: levels, substrate line, drop measurement, view and crop."""

    crop: Crop
    view: View
    levels: CameraLevels
    line: SubstrateLine
    measurement: DropMeasurement | None
    crosstalk: np.ndarray  # (3, 3) the matrix the frames are unmixed with
    inside_frame: np.ndarray  # (S, S) bool: view pixels that come from inside the camera frame
    size_problem: str  # why no frame can be reconstructed ('' when they can)
    setup: dict = field(default_factory=dict)  # the run's `setup` attribute (view, levels, line, liquid)
    flights: dict = field(default_factory=dict)  # frame index -> Flight, the frames whose drop flies
    frame_shape: tuple = ()  # (H, W) of the camera frames

    def placement(self, index: int) -> Placement:
        """The view and crop frame `index` is reconstructed in (module docstring): its own for a
        drop in free flight, the sequence's standing one otherwise."""
        fl = self.flights.get(int(index))
        if fl is None:
            return Placement(self.view, self.crop, self.inside_frame)
        D0 = float(self.setup["D0_view_mm"])
        view = flight_view(self.view, D0, fl)
        crop = make_crop(view, self.crop.mm_per_px, self.crop.axis_col, self.line, fl.x_mm)
        return Placement(view, crop, inside_of(crop, self.frame_shape, view.size_px), fl.x_mm, fl)

    @property
    def V_GT_mm3(self) -> float | None:
        return self.measurement.V_GT_mm3 if self.measurement is not None else None

    def describe(self) -> dict:
        """Plain data for the run that stores this sequence: `setup`, `geometry` (where the view lies
        in the frames, `crop_geometry`) and the drop measurement (dict, {} when none)."""
        return {"setup": self.setup, "geometry": crop_geometry(self.crop),
                "measurement": self.measurement.to_dict() if self.measurement is not None else {}}


def prepare_sequence(rec, model: LoadedModel, mm_per_px: float, crosstalk: np.ndarray | None,
                     options: ReconOptions) -> PreparedSequence:
    """Calibrate a recording and place the model's view in its frames (see the module docstring).

    `crosstalk` None: the model's training matrix (recorded so in the levels' sources).
    """
    T = np.asarray(crosstalk if crosstalk is not None else model.meta["preprocess"]["crosstalk"], float)
    cal = calibrate(rec, mm_per_px, T, options.dark, None, substrate_kind=options.substrate_kind,
                    line_row=options.line_row, liquid=options.liquid, gain=options.gain, require_measurement=False)
    line, meas, lv = cal.line, cal.measurement, cal.levels
    if crosstalk is None and not lv.mono:
        lv.source["crosstalk"] = "the model's training matrix (no crosstalk calibration given)"
    row_mid = float(line.row_at(rec.frame_shape[1] / 2))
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
            raise CalibrationError(f"{rec.header_path}: no drop measurement ({cal.measure_error}) and no complete "
                                   "silhouette to size the view from")
        axis_col = silhouette_axis(cal.signal, row_mid)
        size_from = f"silhouette extent (no D0: {cal.measure_error})"
    D0_train = training_D0_mm(model)
    view = scaled_view(model.view, D0, D0_train) if options.scale_free else model.view
    problem = size_problem(D0, mm_per_px, rec.frame_shape)
    crop = make_crop(view, mm_per_px, axis_col, line)
    inside = inside_of(crop, rec.frame_shape, view.size_px)
    flights = {}
    if options.scale_free and not problem:  # the model's fixed view stands on the substrate in every frame
        for i, g in enumerate(cal.signal):
            fl = find_flight(g, line, axis_col, mm_per_px, D0)
            if fl is not None:
                flights[i] = fl
    setup = {"view": view.to_dict(), "view_from": size_from, "D0_view_mm": D0, "D0_train_mm": D0_train,
             "scale_free": options.scale_free, "carve": options.carve, "size_problem": problem,
             "flight_gap_D0": FLIGHT_GAP_D0 if options.scale_free else None, "flight_frames": len(flights),
             "levels": lv.to_dict(), "substrate_line": line.to_dict(), "liquid": options.liquid.to_dict()}
    return PreparedSequence(crop, view, lv, line, meas, T, inside, problem, setup, flights, tuple(rec.frame_shape[:2]))
