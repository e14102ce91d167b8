"""Drop measurements from shadowgraph frames: contour, ellipse, reference volume, U0, contact.

- contour: subpixel, the 50 % intensity level between drop and background (scikit-image's
  marching squares), on the backlight channel with the glare points filled first;
- ellipse: Taubin's fit as OpenCV's `fitEllipseAMS` implements it (direct fits shrink on partial
  arcs); a the horizontal and b the vertical semi-axis;
- reference volume V_GT = 4/3 pi a^2 b averaged over the pre-impact frames, with its spread;
  D0 = 2 (a^2 b)^(1/3);
- U0 from a quadratic fit of the centroid height over the last pre-impact frames with gravity
  fixed; contact frame: the first whose silhouette reaches the substrate line;
- We, Re, Oh, Bo from the liquid (D0, not the radius).

Pixel coordinates: col right, row down; mm via `mm_per_px`, heights above the substrate line.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from skimage import measure

from ..errors import CalibrationError
from ..liquids import G, WATER, Liquid, dimensionless  # noqa: F401  (Liquid, dimensionless: re-exported)


@dataclass
class Ellipse:
    """Centre (col, row) px, semi-axes a (horizontal) and b (vertical) px, angle deg."""

    col: float
    row: float
    a: float
    b: float
    angle_deg: float

    def volume_mm3(self, mm_per_px: float) -> float:
        return 4.0 / 3.0 * math.pi * self.a ** 2 * self.b * mm_per_px ** 3


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """`scipy.ndimage.binary_fill_holes` of a 2-D mask with its default structure, in one labelling
    pass: background pixels not 4-connected to the image's border become foreground. (scipy's
    fills by repeated dilation from the border, about 5 ms for a 320 x 256 frame; this about 1.4 ms.)"""
    m = np.asarray(mask, bool)
    if m.ndim != 2:
        return ndimage.binary_fill_holes(m)
    lab, n = ndimage.label(~m)
    if not n:
        return m.copy()
    outside = np.zeros(n + 1, bool)
    outside[lab[0]] = outside[lab[-1]] = outside[lab[:, 0]] = outside[lab[:, -1]] = True
    outside[0] = False  # label 0: the mask itself
    return ~outside[lab]


def filled_silhouette(gray: np.ndarray, background: float, level: float = 0.5) -> np.ndarray:
    """Drop silhouette: darker than level x background, holes (glare points) filled."""
    return fill_holes(np.asarray(gray) < level * background)


def drop_contour(gray: np.ndarray, background: float, substrate_row: float | None = None,
                 level: float = 0.5) -> np.ndarray:
    """Largest subpixel contour (k, 2) as (col, row) of the drop, at `level` between dark and background.

    Glare points are filled before the contour is traced, so only the outer edge remains.
    """
    g = np.asarray(gray, np.float64)
    sil = filled_silhouette(g, background, level)
    if substrate_row is not None:
        sil[int(math.floor(substrate_row)):] = False
    lab, n = ndimage.label(sil)
    if n == 0:
        raise CalibrationError("no drop in the frame (nothing darker than half the background)")
    sizes = ndimage.sum(sil, lab, np.arange(1, n + 1))
    body = lab == (int(np.argmax(sizes)) + 1)
    if body[0].any() or body[-1].any() or body[:, 0].any() or body[:, -1].any():
        raise CalibrationError("the drop touches the frame border; its contour is incomplete")
    # glare-filled image: inside the body, force the dark level so glare points vanish
    filled = g.copy()
    filled[ndimage.binary_erosion(body, iterations=2)] = 0.0
    if substrate_row is not None:  # close the contour along the substrate line
        filled[int(math.ceil(substrate_row)):] = background
    cs = measure.find_contours(filled, level * background)
    if not cs:
        raise CalibrationError("no contour at the 50 % level")
    c = max(cs, key=len)
    return np.stack([c[:, 1], c[:, 0]], 1)


def fit_ellipse(contour: np.ndarray) -> Ellipse:
    """Taubin ellipse fit (OpenCV fitEllipseAMS) of a (k, 2) (col, row) contour."""
    if len(contour) < 6:
        raise CalibrationError(f"an ellipse fit needs at least 6 contour points, got {len(contour)}")
    (cx, cy), (w, h), ang = cv2.fitEllipseAMS(contour.astype(np.float32))
    # OpenCV: (w, h) full axes along the rotated frame; express as horizontal / vertical semi-axes
    t = math.radians(ang)
    ax1, ax2 = w / 2, h / 2
    if abs(math.cos(t)) >= abs(math.sin(t)):
        a, b = ax1, ax2
    else:
        a, b = ax2, ax1
    return Ellipse(float(cx), float(cy), float(a), float(b), float(ang))


@dataclass
class DropMeasurement:
    """Results of `measure_sequence` (mm, s, uL)."""

    V_GT_mm3: float
    V_GT_std_mm3: float
    D0_mm: float
    U0_m_s: float
    contact_frame: int
    pre_impact_frames: list
    We: float
    Re: float
    Oh: float
    Bo: float
    liftoff_frame: int = -1  # first frame after contact with no liquid on the substrate (-1: none)
    contact_time_s: float = float("nan")  # (liftoff - contact) / fps for a rebounding drop
    beta: list = field(default_factory=list)  # (frame, beta) after contact
    contact_angles_deg: list = field(default_factory=list)  # (frame, left, right)
    liquid: dict = field(default_factory=dict)  # the Liquid We/Re/Oh/Bo were computed with

    def to_dict(self) -> dict:
        return asdict(self)


def _contact_angles(contour: np.ndarray, line_row: float, n_px: float = 6.0) -> tuple[float, float]:
    """Left and right apparent contact angles (deg) from a local line fit near the contact points."""
    near = contour[(line_row - contour[:, 1] < n_px) & (line_row - contour[:, 1] > 0.5)]
    if len(near) < 4:
        return float("nan"), float("nan")
    mid = np.median(contour[:, 0])
    out = []
    for side in (-1, 1):
        pts = near[(near[:, 0] - mid) * side > 0]
        if len(pts) < 3:
            out.append(float("nan"))
            continue
        # col as a function of height above the line
        hgt = line_row - pts[:, 1]
        slope = np.polyfit(hgt, pts[:, 0], 1)[0]  # d col / d height
        ang = math.degrees(math.atan2(1.0, -side * slope))
        out.append(ang)
    return out[0], out[1]


def measure_sequence(frames_gray, substrate_row: float, mm_per_px: float, fps: float,
                     liquid: Liquid = WATER, pre_frames: int = 11, background: float | None = None
                     ) -> DropMeasurement:
    """Measure a backlit impact sequence.

    Parameters
    ----------
    frames_gray : sequence of (H, W) arrays
        Backlight channel of every frame, in time order.
    substrate_row : float
        Row of the substrate line (rows >= it are substrate), e.g. from `fit_substrate_line`.
    mm_per_px : float
        Object-side pixel size.
    fps : float
        Frame rate.
    pre_frames : int
        How many complete pre-impact frames to average for V_GT (the paper: about 11).
    """
    ells, frames_ok, contact, liftoff = [], [], None, None
    cont_frames = []
    for i, g in enumerate(frames_gray):
        g = np.asarray(g, np.float64)
        bg = background if background is not None else float(np.percentile(g, 90))
        sil = filled_silhouette(g, bg)
        above = sil[: int(math.floor(substrate_row)) - 1]
        if not above.any():
            continue
        # touching the substrate: dark pixels of the body reach the row just above the line
        touching = sil[int(math.floor(substrate_row)) - 1].any()
        if contact is None and touching:
            contact = i
        elif contact is not None and liftoff is None and not touching:
            liftoff = i
        if contact is None:
            try:
                c = drop_contour(g, bg, substrate_row)
            except CalibrationError:
                continue  # entering the frame: not yet complete
            ells.append(fit_ellipse(c))
            frames_ok.append(i)
        else:
            try:
                cont_frames.append((i, drop_contour(g, bg, substrate_row + 0.5)))
            except CalibrationError:
                pass
    if contact is None:
        raise CalibrationError("the drop never reaches the substrate line in these frames")
    if len(ells) < 3:
        raise CalibrationError(f"only {len(ells)} complete pre-impact frames; need at least 3 for V_GT and U0")
    use = ells[-pre_frames:]
    vols = np.array([e.volume_mm3(mm_per_px) for e in use])
    V = float(vols.mean())
    D0 = 2 * (3 * V / (4 * math.pi)) ** (1 / 3)
    # centroid height above the line (m) against time, gravity fixed, referred to the contact time:
    # h(t) = h_c - U0 (t - t_c) - g (t - t_c)^2 / 2, so h + g (t - t_c)^2 / 2 is linear with slope -U0
    fr = np.array(frames_ok[-pre_frames:], float)
    tt = (fr - contact) / fps
    h = np.array([(substrate_row - e.row) * mm_per_px * 1e-3 for e in use])
    slope = np.polyfit(tt, h + 0.5 * G * tt ** 2, 1)[0]
    U0 = float(-slope)
    beta, angles = [], []
    for i, c in cont_frames:
        width_px = c[:, 0].max() - c[:, 0].min()
        beta.append((i, float(width_px * mm_per_px / D0)))
        left, right = _contact_angles(c, substrate_row)
        angles.append((i, left, right))
    dims = dimensionless(D0, U0, liquid)
    return DropMeasurement(V, float(vols.std()), D0, U0, int(contact), [int(f) for f in frames_ok[-pre_frames:]],
                           dims["We"], dims["Re"], dims["Oh"], dims["Bo"],
                           int(liftoff) if liftoff is not None else -1,
                           (liftoff - contact) / fps if liftoff is not None else float("nan"), beta, angles,
                           liquid.to_dict())
