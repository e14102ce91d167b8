"""A recording's camera levels: dark level, saturation and gain, in its own counts.

    lv = camera_levels(rec, crosstalk)       # from the data unless given
    lv.dark, lv.saturation, lv.gain, lv.source

Never the renderer's constants: a real camera's levels come from its own frames (or are given),
and each value says where it came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CalibrationError
from .preprocess import unmix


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


def significant_bits(rec) -> tuple[int, int]:
    """(significant bits, stored bits per channel) of a recording's header."""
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


def backlight_signal(frames: np.ndarray, T: np.ndarray, dark, mono: bool) -> np.ndarray:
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
    bits, stored = significant_bits(rec)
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
        bg = float(np.percentile(backlight_signal(rec[0][None], crosstalk, dark, mono)[0], 95))
        if bg <= 0:
            raise CalibrationError(f"{rec.header_path}: frame 0 shows no backlight above the dark level")
        gain = bg / TRAINING_BACKGROUND
        src["gain"] = f"from the data: frame 0's background {bg:.1f} counts = {TRAINING_BACKGROUND} of full scale"
    else:
        src["gain"] = "given"
    if not mono:
        src["crosstalk"] = "as given (calibration or the model's training matrix; see the caller)"
    return CameraLevels(dark, sat, float(gain), bits, mono, src)
