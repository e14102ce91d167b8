"""A drop judged at the rig: a quick measurement and the checks an experimenter makes by eye.

    v = judge_recording(session, "rec_00003")       # reads ~30 frames of the registered export
    v.ok, v.reasons, v.line()                       # ("satellite",), one line for the run's log
    store_verdict(session, "rec_00003", v)          # attributes judge_* (and judged_bad) on the recording
    v = judge_frames(frames, mm_per_px=0.02, fps=7500)   # (n, H, W) backlight signal, dark subtracted

The measurement, from a few pre-impact frames (at most `Thresholds.pre_frames`, default 5) and
the contact frame:

- contact frame: the first frame whose drop silhouette (darker than half the background, holes
  filled: `labkit.calib.drop.filled_silhouette`) reaches the row just above the substrate line,
  the rule `labkit.calib.drop.measure_sequence` uses. Recordings of up to 64 frames are scanned
  whole; longer ones are sampled at 32 frames and the first touch is bisected between the last
  sample without contact and the first with it (about 40 frames read in all);
- D0 (mm), V_GT (uL = mm^3): Taubin ellipse fits of the pre-impact contours, V = 4/3 pi a^2 b
  averaged, D0 = 2 (a^2 b)^(1/3) as in `measure_sequence`;
- U0 (m/s): the centroid heights of those frames with gravity fixed (h + g t^2 / 2 linear in t);
  needs two frames;
- We: rho U0^2 D0 / sigma of the recording's liquid (`labkit.liquids.dimensionless`).

The checks, each failing with a named reason (`REASONS`), thresholds in `Thresholds`:

- "no_drop": no blob of at least `min_drop_px` px in any frame read (missed trigger, empty clip);
- "no_contact": a drop but it never reaches the substrate line (triggered early or clip too short);
- "late_trigger": contact within the first `min_pre_frames` (3) frames: too few frames before it;
- "out_of_frame": in the last frame before contact the drop touches the top, left or right image
  border, so it was never wholly in view before contact;
- "satellite": more than one blob of at least `satellite_px` (4) px above the line in a frame of
  the pre-impact window or the contact frame (a blob that frame 0 already shows in the same place
  and size, such as a cannula tip or dust on the window, is not counted when frame 0 lies before
  the window);
- "motion_blur": edge width across the contour at the drop's top and bottom (along the fall)
  minus that at its sides exceeds `max_blur_px` (2 px). The edge width is the contrast divided by
  the steepest gradient along the contour normal (px): about 1 px for a step edge, L px for a
  smear of L px, 2.5 sigma for a Gaussian blur of sigma px. A smear shows along the motion only,
  so the side edges are the reference for the sharp contour;
- "out_of_focus": edge width at the drop's sides exceeds `max_edge_px` (5 px, a Gaussian blur of
  sigma 2 px): contour gradient too shallow, whatever the motion.

The thresholds are optical, not fitted to labkit's simulated camera. A focused shadowgraph edge
spans one to three pixels (a refracting drop's shadow does not end in a step; the optics add
their own blur); five, a Gaussian blur of sigma 2 px, is the soft edge an experimenter sees as
out of focus. A smear is the drop's travel during the exposure (U0 x LED pulse / pixel size: 0.7
m/s x 30 us at 0.02 mm/px is 1 px); more than 2 px beyond the sharp edge means the pulse is too
long for that speed, and the top and bottom of the contour are no longer where the drop was.

Frames are the backlight signal: a mono recording's plane, or a colour recording's blue light
unmixed with its crosstalk calibration (or the simulated camera's sensor); a colour recording
without one is judged on its raw blue plane (said in `backlight_source`). Without a pixel scale
the checks still run and D0, U0, We and V_GT are NaN.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage
from skimage import measure

from ..calib.drop import filled_silhouette, fit_ellipse
from ..errors import CalibrationError, LabkitError, SessionError
from ..liquids import G, WATER, Liquid, dimensionless

#: every reason a drop can fail with, in the order they are checked and reported
REASONS = ("no_drop", "no_contact", "late_trigger", "out_of_frame", "satellite", "motion_blur", "out_of_focus")

#: recordings of at most this many frames are scanned whole; longer ones are sampled and bisected
SCAN_ALL_FRAMES = 64
SAMPLE_FRAMES = 32
#: a blob whose centroid is within this many px of one in frame 0, of the same size (15 %), is static
STATIC_PX = 1.0
#: margin around the drop of the crop its contour and edges are measured in, px
CROP_PX = 8


@dataclass(frozen=True)
class Thresholds:
    """Limits of the checks (px are camera pixels; see the module docstring)."""

    pre_frames: int = 5  # pre-impact frames measured (the last ones before contact)
    min_pre_frames: int = 3  # fewer frames before contact than this: late trigger
    min_drop_px: int = 12  # smallest blob that counts as a drop, px area
    satellite_px: int = 4  # smallest second blob that counts as a satellite, px area
    max_blur_px: float = 2.0  # edge width along the fall minus across it, px
    max_edge_px: float = 5.0  # edge width across the fall (sides), px


@dataclass
class Verdict:
    """The quick measurement and the checks of one drop (units in the names; NaN: not measured)."""

    D0_mm: float = float("nan")
    U0_m_s: float = float("nan")
    We: float = float("nan")
    V_GT_uL: float = float("nan")
    contact_frame: int = -1  # index into the recording; -1: no contact
    pre_frames_used: int = 0  # complete pre-impact frames measured
    satellites: int = 0  # most extra blobs in one frame of the window
    edge_side_px: float = float("nan")  # edge width at the drop's sides (focus)
    edge_motion_px: float = float("nan")  # edge width at its top and bottom (along the fall)
    blur_px: float = float("nan")  # edge_motion_px - edge_side_px
    line_row: float = float("nan")  # substrate line row used, px
    reasons: list = field(default_factory=list)  # names from REASONS, in that order
    details: dict = field(default_factory=dict)  # reason -> what was seen
    notes: list = field(default_factory=list)  # what limited the measurement (no scale, no line...)
    frames_read: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.reasons

    @property
    def reason(self) -> str:
        """The reasons as one label ("" when good), e.g. "satellite" or "motion_blur,out_of_focus"."""
        return ",".join(self.reasons)

    def line(self, what: str = "drop") -> str:
        """One line for the run's log: the numbers, then ok or each failed check."""
        def num(v, fmt):
            return "-" if v != v else format(v, fmt)
        vol = ("-" if self.V_GT_uL != self.V_GT_uL else
               f"{self.V_GT_uL:.2f} uL" if self.V_GT_uL >= 0.1 else f"{self.V_GT_uL * 1e3:.1f} nL")
        head = (f"{what}: D0 {num(self.D0_mm, '.3f')} mm, U0 {num(self.U0_m_s, '.3f')} m/s, We {num(self.We, '.1f')}, "
                f"V_GT {vol}, contact frame {self.contact_frame if self.contact_frame >= 0 else '-'}")
        note = f" [{self.notes[0][:60]}{'...' if len(self.notes[0]) > 60 else ''}]" if self.notes else ""
        if self.ok:
            return f"{head}: ok ({self.seconds:.2f} s){note}"
        shown = "; ".join(f"{r} ({self.details[r]})" if r in self.details else r for r in self.reasons)
        return f"{head}: BAD {shown}{note}"

    def attrs(self) -> dict:
        """What is stored with the recording: judge_<name> attributes (units in the names),
        judge_verdict "good"/"bad", and judged_bad (the reason) on a bad drop only."""
        d = asdict(self)
        out = {f"judge_{k}": v for k, v in d.items() if k not in ("reasons", "details", "notes")}
        out["judge_reasons"] = list(self.reasons)
        out["judge_details"] = dict(self.details)
        out["judge_notes"] = list(self.notes)
        out["judge_verdict"] = "good" if self.ok else "bad"
        out["judge_units"] = {"D0_mm": "mm", "U0_m_s": "m/s", "We": "1", "V_GT_uL": "uL (mm^3)",
                              "contact_frame": "frame index", "edge_side_px": "px", "edge_motion_px": "px",
                              "blur_px": "px", "line_row": "px", "seconds": "s"}
        if not self.ok:
            out["judged_bad"] = self.reason
        return out


# ---------------------------------------------------------------- frames


class _Frames:
    """Frames read on demand and kept: `get(i)` -> (H, W) float64 backlight signal."""

    def __init__(self, read, n: int):
        self.read, self.n, self.cache = read, n, {}

    def get(self, i: int) -> np.ndarray:
        if i not in self.cache:
            self.cache[i] = np.asarray(self.read(i), np.float64)
        return self.cache[i]


def _bg(g: np.ndarray) -> float:
    """The background level: 90th percentile of the frame (of every 4th pixel of a large one)."""
    sub = g[::4, ::4] if g.size > 65536 else g
    return float(np.percentile(sub, 90))


def _blobs(g: np.ndarray, line_row: float) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """(labels, count, sizes px, silhouette) of the dark blobs above the row just above the line:
    `filled_silhouette`, its holes filled within the bounding box of the dark pixels (the same
    result, at the cost of that box rather than the frame)."""
    H, W = g.shape
    cut = max(0, int(math.floor(line_row)) - 1)
    sil = np.zeros((H, W), bool)
    lab = np.zeros((H, W), np.int32)
    bg = _bg(g)
    dark = g[:cut] < 0.5 * bg
    rows, cols = np.flatnonzero(dark.any(1)), np.flatnonzero(dark.any(0))
    if not len(rows):
        return lab, 0, np.zeros(0), sil
    r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, cut)
    c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, W)
    sub = filled_silhouette(g[r0:r1, c0:c1], bg)
    sil[r0:r1, c0:c1] = sub
    lab[r0:r1, c0:c1], n = ndimage.label(sub)
    sizes = ndimage.sum(sub, lab[r0:r1, c0:c1], np.arange(1, n + 1)) if n else np.zeros(0)
    return lab, n, np.asarray(sizes, float), sil


def _touching(g: np.ndarray, line_row: float) -> bool:
    """The drop reaches the substrate: dark pixels in the row just above the line and above it
    (measure_sequence's rule; filling the silhouette's holes changes neither, so it is not done)."""
    row = int(math.floor(line_row)) - 1
    if row < 0:
        return False
    level = 0.5 * _bg(g)
    return bool((g[row] < level).any() and (g[:row] < level).any())


def _find_contact(fr: _Frames, line_row: float) -> int | None:
    """Index of the first frame touching the line (module docstring), or None."""
    n = fr.n
    if n <= SCAN_ALL_FRAMES:
        return next((i for i in range(n) if _touching(fr.get(i), line_row)), None)
    idx = sorted({int(i) for i in np.linspace(0, n - 1, SAMPLE_FRAMES)})
    first = next((k for k, i in enumerate(idx) if _touching(fr.get(i), line_row)), None)
    if first is None:
        return None
    if first == 0:
        return idx[0]
    lo, hi = idx[first - 1], idx[first]  # lo: no contact, hi: contact
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if _touching(fr.get(mid), line_row):
            hi = mid
        else:
            lo = mid
    return hi


def _any_drop(fr: _Frames, line_row: float, min_px: int) -> bool:
    idx = range(fr.n) if fr.n <= SCAN_ALL_FRAMES else sorted({int(i) for i in np.linspace(0, fr.n - 1, SAMPLE_FRAMES)})
    for i in idx:
        _, n, sizes, _ = _blobs(fr.get(i), line_row)
        if n and sizes.max() >= min_px:
            return True
    return False


# ---------------------------------------------------------------- edges


def _edge_widths(g: np.ndarray, body: np.ndarray, contour: np.ndarray, line_row: float,
                 bg: float) -> tuple[float, float]:
    """(side, along-the-fall) edge widths in px: contrast / steepest gradient along the normal,
    sampled 4 px either side of the contour on the frame as it is (a glare-filled copy would put
    a step where the fill starts, inside a blurred edge)."""
    inner = ndimage.binary_erosion(body, iterations=2)
    dark = float(np.median(g[inner])) if inner.any() else float(g[body].min())
    contrast = bg - dark
    if contrast <= 0 or len(contour) < 8:
        return float("nan"), float("nan")
    centre = contour.mean(0)
    d = contour - centre
    nrm = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    s = np.arange(-4.0, 4.01, 0.25)
    cols = contour[:, :1] + nrm[:, :1] * s
    rows = contour[:, 1:] + nrm[:, 1:] * s
    prof = ndimage.map_coordinates(g, [rows.ravel(), cols.ravel()], order=1, mode="nearest").reshape(rows.shape)
    grad = np.abs(np.diff(prof, axis=1)).max(1) / 0.25
    width = contrast / np.maximum(grad, 1e-9)
    inside = (rows.max(1) < line_row - 1) & (rows.min(1) >= 0) & (cols.min(1) >= 0) & \
        (rows.max(1) <= g.shape[0] - 1) & (cols.max(1) <= g.shape[1] - 1)
    side = inside & (np.abs(nrm[:, 0]) >= 0.9)
    motion = inside & (np.abs(nrm[:, 1]) >= 0.9)
    return (float(np.median(width[side])) if side.any() else float("nan"),
            float(np.median(width[motion])) if motion.any() else float("nan"))


def _contour(g: np.ndarray, body: np.ndarray, bg: float) -> np.ndarray:
    """Subpixel 50 % contour (k, 2) as (col, row) of one blob (others masked out, glare filled)."""
    filled = g.copy()
    near = ndimage.binary_dilation(body, iterations=3)
    filled[~near] = bg
    filled[ndimage.binary_erosion(body, iterations=2)] = 0.0
    cs = measure.find_contours(filled, 0.5 * bg)
    if not cs:
        raise CalibrationError("no contour at the 50 % level")
    c = max(cs, key=len)
    return np.stack([c[:, 1], c[:, 0]], 1)


# ---------------------------------------------------------------- the judge


def judge_frames(frames, mm_per_px: float | None, fps: float, liquid: Liquid = WATER,
                 line_row: float | None = None, thresholds: Thresholds = Thresholds()) -> Verdict:
    """Judge one drop from its backlight frames.

    `frames`: an (n, H, W) array, or (n, read) with read(i) -> (H, W) for frames read on demand;
    dark level subtracted (the drop dark, the background bright). `mm_per_px` None: no D0, U0,
    We, V_GT. `line_row`: the substrate line's row (px, rows >= it are substrate); None: the
    frame's bottom row, so contact is the drop reaching the frame's bottom.
    """
    t0 = time.perf_counter()
    if isinstance(frames, tuple):
        fr = _Frames(frames[1], int(frames[0]))
    else:
        arr = np.asarray(frames)
        if arr.ndim != 3:
            raise CalibrationError(f"frames must be (n, H, W), got shape {arr.shape}")
        fr = _Frames(lambda i: arr[i], len(arr))
    v = Verdict()
    if fr.n == 0:
        v.reasons, v.details = ["no_drop"], {"no_drop": "the recording has no frames"}
        return v
    H, W = fr.get(0).shape
    if line_row is None:
        line_row = float(H)
        v.notes.append("no substrate line: contact is the drop reaching the frame's bottom")
    v.line_row = float(line_row)
    th = thresholds
    contact = _find_contact(fr, line_row)
    if contact is None:
        if not _any_drop(fr, line_row, th.min_drop_px):
            v.reasons = ["no_drop"]
            v.details["no_drop"] = f"no blob of {th.min_drop_px} px or more in any frame read (missed trigger?)"
        else:
            v.reasons = ["no_contact"]
            v.details["no_contact"] = f"the drop never reaches the substrate line at row {line_row:.1f}"
        return _done(v, fr, t0)
    v.contact_frame = int(contact)
    if contact < th.min_pre_frames:
        v.reasons.append("late_trigger")
        v.details["late_trigger"] = (f"contact in frame {contact}: {contact} frame(s) before it, "
                                     f"fewer than {th.min_pre_frames}")
    start = max(0, contact - th.pre_frames)
    static = []  # (centroid row, col, size) of what frame 0 shows: cannula tip, dust on the window
    if start > 0:
        lab0, n0, sizes0, _ = _blobs(fr.get(0), line_row)
        if n0:
            cents = ndimage.center_of_mass(lab0 > 0, lab0, np.arange(1, n0 + 1))
            static = [(r, c, sz) for (r, c), sz in zip(cents, sizes0)]
    ells, frames_ok, side, motion, extra = [], [], [], [], 0
    for i in range(start, contact + 1):
        g = fr.get(i)
        lab, n, sizes, _ = _blobs(g, line_row)
        keep = []
        cents = ndimage.center_of_mass(lab > 0, lab, np.arange(1, n + 1)) if n and static else []
        for k in range(n):
            if static and any(abs(cents[k][0] - r) <= STATIC_PX and abs(cents[k][1] - c) <= STATIC_PX
                              and abs(sizes[k] - sz) <= 0.15 * sz for r, c, sz in static):
                continue  # the same blob, in the same place, as in frame 0: not moving, not a drop
            keep.append(k)
        if not keep and n:  # the drop sits where frame 0 showed something: keep it
            keep = list(range(n))
        if not keep:
            continue
        big = max(keep, key=lambda k: sizes[k])
        extra = max(extra, sum(1 for k in keep if k != big and sizes[k] >= th.satellite_px))
        if i == contact or sizes[big] < th.min_drop_px:
            continue
        body = lab == big + 1
        if i == contact - 1 and (body[0].any() or body[:, 0].any() or body[:, -1].any()):
            v.reasons.append("out_of_frame")
            where = [s for s, hit in (("top", body[0].any()), ("left", body[:, 0].any()),
                                      ("right", body[:, -1].any())) if hit]
            v.details["out_of_frame"] = f"the drop touches the {'/'.join(where)} border in frame {i}, before contact"
        if body[0].any() or body[:, 0].any() or body[:, -1].any():
            continue  # incomplete: not measured
        # the body's neighbourhood only: contour and edges cost the drop's size, not the frame's
        rr, cc = np.flatnonzero(body.any(1)), np.flatnonzero(body.any(0))
        r0, c0 = max(rr[0] - CROP_PX, 0), max(cc[0] - CROP_PX, 0)
        r1, c1 = rr[-1] + CROP_PX + 1, cc[-1] + CROP_PX + 1
        gc, bc, bg = g[r0:r1, c0:c1], body[r0:r1, c0:c1], _bg(g)
        try:
            c = _contour(gc, bc, bg)
            ells.append(fit_ellipse(c + (c0, r0)))
        except CalibrationError:
            continue
        frames_ok.append(i)
        s_w, m_w = _edge_widths(gc, bc, c, line_row - r0, bg)
        side.append(s_w)
        motion.append(m_w)
    if "out_of_frame" not in v.reasons and contact > 0 and not frames_ok and "late_trigger" not in v.reasons:
        v.reasons.append("out_of_frame")
        v.details["out_of_frame"] = "no frame before contact shows the whole drop"
    v.satellites = int(extra)
    if extra:
        v.reasons.append("satellite")
        v.details["satellite"] = f"{extra + 1} blobs of {th.satellite_px} px or more in one frame"
    v.pre_frames_used = len(frames_ok)
    side = [x for x in side if x == x]
    motion = [x for x in motion if x == x]
    if side:
        v.edge_side_px = float(np.median(side))
    if motion:
        v.edge_motion_px = float(np.median(motion))
    if side and motion:
        v.blur_px = v.edge_motion_px - v.edge_side_px
        if v.blur_px > th.max_blur_px:
            v.reasons.append("motion_blur")
            v.details["motion_blur"] = (f"edge {v.edge_motion_px:.1f} px along the fall vs {v.edge_side_px:.1f} px "
                                        f"across it: smeared by {v.blur_px:.1f} px > {th.max_blur_px:g}")
    if side and v.edge_side_px > th.max_edge_px:
        v.reasons.append("out_of_focus")
        v.details["out_of_focus"] = f"edge width {v.edge_side_px:.1f} px at the drop's sides > {th.max_edge_px:g}"
    if ells and mm_per_px:
        vols = np.array([4.0 / 3.0 * math.pi * e.a ** 2 * e.b * mm_per_px ** 3 for e in ells])
        v.V_GT_uL = float(vols.mean())
        v.D0_mm = float(2 * (3 * v.V_GT_uL / (4 * math.pi)) ** (1 / 3))
        if len(ells) >= 2:
            tt = (np.array(frames_ok, float) - contact) / fps
            h = np.array([(line_row - e.row) * mm_per_px * 1e-3 for e in ells])
            v.U0_m_s = float(-np.polyfit(tt, h + 0.5 * G * tt ** 2, 1)[0])
            v.We = float(dimensionless(v.D0_mm, v.U0_m_s, liquid)["We"])
        else:
            v.notes.append("one complete pre-impact frame: no U0, no We")
    elif not mm_per_px:
        v.notes.append("no pixel scale: D0, U0, We, V_GT not measured")
    v.reasons = [r for r in REASONS if r in v.reasons]
    return _done(v, fr, t0)


def _done(v: Verdict, fr: _Frames, t0: float) -> Verdict:
    v.frames_read = len(fr.cache)
    v.seconds = time.perf_counter() - t0
    return v


def judge_recording(session, rec_id: str, thresholds: Thresholds = Thresholds()) -> Verdict:
    """Judge a registered drop (`labkit.io.session.Session`, its recording id): frames read through
    `labkit.io.recording.open` on demand; the pixel scale, liquid, crosstalk and substrate line
    as the session's analysis takes them (the line: the stored line row, else detected on frame 0
    and sampled frames, else the frame's bottom)."""
    from ..analysis.session_ops import (crosstalk_with_source, liquid_of, open_export, recording_settings,
                                        scale_with_source)
    from ..calib.substrate import detect_substrate_line
    from ..recon.levels import backlight_signal, is_mono

    t0 = time.perf_counter()
    rec = open_export(session, rec_id)
    notes = []
    try:
        scale, _ = scale_with_source(session, None, rec_id)
    except CalibrationError as exc:
        scale = None
        notes.append(f"no pixel scale, D0, U0, We, V_GT not measured ({' '.join(str(exc).split())})")
    mono = is_mono(rec)
    if mono:  # no matrix needed: the dark level calibrated with the crosstalk, else 0 counts
        T, dark = np.eye(3), 0.0
        try:
            stored = session.read_group("calibration/crosstalk")[1].get("dark_counts", 0.0)
            dark = float(stored) if isinstance(stored, (int, float)) and not isinstance(stored, bool) else 0.0
        except SessionError:
            pass
    else:
        try:
            T, dark, _ = crosstalk_with_source(session, rec_id)
        except CalibrationError:
            T, dark = None, 0.0
            notes.append("backlight_source: raw blue plane (no crosstalk calibration)")

    def read(i: int) -> np.ndarray:
        f = rec[int(i)]
        if T is None:
            return np.asarray(f[..., 2], np.float64)
        return backlight_signal(f[None], T, dark, mono)[0]

    st = recording_settings(session, rec_id)
    liquid = liquid_of(session, rec_id)
    n = len(rec)
    fr = _Frames(read, n)
    line_row = st.get("line_row")
    if line_row is None:
        idx = sorted({int(i) for i in np.linspace(0, n - 1, min(n, 8))}) if n else []
        try:
            line = detect_substrate_line([fr.get(i) for i in idx], st.get("substrate_kind", "auto"))
            line_row = float(line.row_at(rec.frame_shape[1] / 2))
        except (CalibrationError, LabkitError, ValueError) as exc:
            notes.append(f"substrate line not found ({' '.join(str(exc).split())[:120]})")
    v = judge_frames((n, fr.get), scale, rec.header.fps, liquid, line_row, thresholds)
    v.notes = notes + [x for x in v.notes if not (scale is None and x.startswith("no pixel scale"))]
    v.frames_read = len(fr.cache)
    v.seconds = time.perf_counter() - t0
    return v


def store_verdict(session, rec_id: str, verdict: Verdict) -> None:
    """Write the verdict's attributes (`Verdict.attrs`) on /recordings/<rec_id>, in one transaction."""
    from ..io.session import _to_attr

    attrs = verdict.attrs()
    with session.transaction() as f:
        g = f["recordings"][rec_id]
        if "judged_bad" in g.attrs and "judged_bad" not in attrs:
            del g.attrs["judged_bad"]
        for k, val in attrs.items():
            g.attrs[k] = _to_attr(val)
