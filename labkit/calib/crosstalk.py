"""Crosstalk matrix of a colour camera from single-light calibration recordings.

Record each light alone (red LED, green LED, blue backlight) and a dark frame. Column k of the
3x3 matrix T is the camera's RGB response to light k: a robust high percentile over the lit
pixels, saturated pixels left out, the dark frame subtracted. Frames are then unmixed with T^-1
(labkit.recon.preprocess.unmix) at a fixed gain, never rescaled per frame. The published rig
shows 8-13 % crosstalk between neighbouring channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CalibrationError

LIGHTS = ("red", "green", "blue")
MAX_CONDITION = 100.0  # the published rig's 8-13 % crosstalk gives about 1.3; 100 amplifies noise 100x


def check_conditioning(matrix, where: str = "crosstalk matrix", max_condition: float = MAX_CONDITION) -> float:
    """The condition number of T; CalibrationError if T is singular or worse than `max_condition`.

    Unmixing multiplies by T^-1, which amplifies noise by up to the condition number: a singular
    matrix (two lights seen alike) cannot be unmixed at all.
    """
    T = np.asarray(matrix, float)
    if T.shape != (3, 3) or not np.isfinite(T).all():
        raise CalibrationError(f"{where}: expected a finite 3x3 matrix, got shape {T.shape}")
    cond = float(np.linalg.cond(T))
    if not np.isfinite(cond) or cond > max_condition:
        raise CalibrationError(f"{where}: {'singular' if not np.isfinite(cond) or cond > 1e12 else 'ill-conditioned'} "
                               f"(condition number {cond:.3g} > {max_condition:g}): two lights look alike to the "
                               "camera; re-record each light alone (check the LED filters and that only one light "
                               "was on)")
    return cond


@dataclass
class Crosstalk:
    """T (3, 3): T[i, k] = channel i's response to light k, normalised so that T[k, k] = 1."""

    matrix: np.ndarray
    gains: np.ndarray  # (3,) counts of each light in its own channel (the normalisation)
    condition: float
    lit_pixels: np.ndarray  # (3,) pixels used per light

    def to_dict(self) -> dict:
        return {"matrix": self.matrix.tolist(), "gains": self.gains.tolist(), "condition": self.condition,
                "lit_pixels": self.lit_pixels.tolist()}


def estimate_crosstalk(single: dict[str, np.ndarray], dark: np.ndarray | float = 0.0, saturation: float = 4095,
                       percentile: float = 90.0, lit_fraction: float = 0.25) -> Crosstalk:
    """Estimate T from frames of each light alone.

    Parameters
    ----------
    single : {"red": frames, "green": frames, "blue": frames}
        (H, W, 3) or (n, H, W, 3) camera counts with only that light on.
    dark : (H, W, 3) array or float
        Dark frame (or level) in counts.
    saturation : float
        Count at which a channel clips; pixels with any channel at or above it are left out.
    percentile : float
        Robust high percentile of each channel over the lit pixels.
    lit_fraction : float
        A pixel is lit if its own channel exceeds this fraction of that channel's 99th percentile.
    """
    missing = [k for k in LIGHTS if k not in single]
    if missing:
        raise CalibrationError(f"crosstalk needs one recording per light; missing: {', '.join(missing)}")
    T = np.zeros((3, 3))
    npx = np.zeros(3, int)
    for k, name in enumerate(LIGHTS):
        f = np.asarray(single[name], np.float64)
        if f.ndim == 3:
            f = f[None]
        if f.shape[-1] != 3:
            raise CalibrationError(f"{name} recording: expected RGB frames (..., 3), got shape {f.shape}")
        sat = (f >= saturation).any(-1)
        sig = f - dark
        own = sig[..., k]
        top = np.percentile(own[~sat], 99) if (~sat).any() else 0.0
        lit = (~sat) & (own > lit_fraction * top)
        npx[k] = int(lit.sum())
        if npx[k] < 50:
            raise CalibrationError(f"{name} recording: only {npx[k]} lit, unsaturated pixels; "
                                   "expose so that the light shows without clipping")
        T[:, k] = [np.percentile(sig[..., i][lit], percentile) for i in range(3)]
    gains = np.diag(T).copy()
    if np.any(gains <= 0):
        raise CalibrationError("a light gives no signal in its own channel; check the LED wiring and filters")
    Tn = T / gains[None, :]
    cond = check_conditioning(Tn, "estimated crosstalk matrix")
    return Crosstalk(Tn, gains, cond, npx)
