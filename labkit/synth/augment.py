"""Dataset augmentation: what real rigs vary, drawn per image from a seed.

`Augment` holds ranges; `Augment.draw(rng)` picks one image's settings; `apply_optics` and
`camera_counts` turn them into the renderer's optics and the camera's counts. Everything is
reproducible from the generator's seed, and `Augment()` (every range a single value) leaves
renders exactly as without augmentation.

What varies (ranges are uniform unless said; `D0_mm` log-uniform):

- backlight level: factor on the backlight's radiance (a dimmer or a saturating lamp);
- backlight profile: a smooth fall-off of the backlight across the view, up to `backlight_profile`
  (relative) at the far corner, in a random direction, quadratic (vignetting, an off-centre lamp);
- blur: Gaussian blur of sigma `blur_px` (px) on top of the defocus (focus, motion, optics);
- noise: factor on read noise, and on shot noise (electrons per count / factor^2);
- bit depth: one of `bits` (8, 10, 12, 16), with the matching dark level and read noise
  (the 12-bit values x 2^(bits - 12)) and full scale; the counts are then stored on the 12-bit
  scale the training code reads (`to_reference_counts`), so they keep the quantisation steps of
  their own depth;
- diffuse backlight: a share `diffuse_fraction` of the images sees no backlight through the drop
  (a uniformly dark silhouette, as with diffuse backlights);
- substrate index: the refractive index of a dielectric substrate (PLA, PDMS, glass, a black
  support: labkit.synth.substrates), drawn over `substrate_index` in place of the material's; a
  mirror-like substrate (a wafer) keeps its own. `substrate_reflectance`, when its range is not
  (0, 0), replaces Fresnel reflection at the substrate by a constant (RigOptics);
- drop size: D0 (mm) of the simulated drop; the view follows the drop (labkit.recon.pipeline's
  scale-free view: side fov_mm x D0 / D0_ref), so the shard stores the drop rendered and sampled
  in the reference view, scaled by D0_ref / D0, with `view_scale` = D0 / D0_ref;
- mono: a share `mono_fraction` of the images comes from a mono camera: its one plane holds every
  light (backlight and, where lit, the LEDs' glare points); it is stored as the E image's
  backlight plane (the mono camera's only plane, as the reconstruction reads mono exports); the C
  image stays colour (C models refuse mono exports).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from ..errors import ModelError
from .optics import RigOptics, Sensor
from .substrates import material

BITS = (8, 10, 12, 16)


@dataclass
class Augment:
    """Ranges of the augmentations (see the module docstring). Pairs are (low, high)."""

    backlight_level: tuple = (1.0, 1.0)
    backlight_profile: float = 0.0
    blur_px: tuple = (0.0, 0.0)
    noise: tuple = (1.0, 1.0)
    bits: tuple = (12,)
    diffuse_fraction: float = 0.0
    substrate_reflectance: tuple = (0.0, 0.0)
    D0_mm: tuple | None = None
    mono_fraction: float = 0.0
    substrate_index: tuple = (0.0, 0.0)

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "augment") -> "Augment":
        """Validated from a mapping (a manifest's or a YAML file's); unknown keys are refused."""
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ModelError(f"{where}: unknown keys {sorted(unknown)}; allowed: {', '.join(sorted(names))}")
        for k, v in d.items():
            if isinstance(v, list):
                d[k] = tuple(v)
        aug = cls(**d)
        aug.check(where)
        return aug

    def to_dict(self) -> dict:
        return json_ready(asdict(self))

    def check(self, where: str = "augment") -> None:
        def pair(name, lo_ok, hi_ok=None):
            v = getattr(self, name)
            if not (isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)):
                raise ModelError(f"{where}: {name} = {v!r}; expected a pair (low, high)")
            if v[0] > v[1] or not lo_ok(v[0]) or not (hi_ok or lo_ok)(v[1]):
                raise ModelError(f"{where}: {name} = {list(v)} is out of range")

        pair("backlight_level", lambda x: 0.05 <= x <= 2.0)
        pair("blur_px", lambda x: 0.0 <= x <= 10.0)
        pair("noise", lambda x: 0.0 <= x <= 20.0)
        pair("substrate_reflectance", lambda x: 0.0 <= x <= 1.0)
        if tuple(self.substrate_index) != (0.0, 0.0):
            pair("substrate_index", lambda x: 1.0 <= x <= 2.5)
        if self.D0_mm is not None:
            pair("D0_mm", lambda x: 0.1 <= x <= 10.0)
        if not 0.0 <= self.backlight_profile <= 0.9:
            raise ModelError(f"{where}: backlight_profile = {self.backlight_profile}; expected 0..0.9")
        for name in ("diffuse_fraction", "mono_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ModelError(f"{where}: {name} = {getattr(self, name)}; expected a share 0..1")
        if not self.bits or any(b not in BITS for b in self.bits):
            raise ModelError(f"{where}: bits = {list(self.bits)}; expected some of {list(BITS)}")

    def draw_D0(self, rng: np.random.Generator, default: float) -> float:
        """One shard's drop diameter (mm), log-uniform over the range."""
        if self.D0_mm is None:
            return float(default)
        lo, hi = self.D0_mm
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) if hi > lo else float(lo)

    def draw(self, rng: np.random.Generator) -> dict:
        """One image's settings. Always draws the same numbers from `rng`, whatever the ranges."""
        u = rng.uniform(size=10)

        def lerp(v, t):
            return float(v[0] + (v[1] - v[0]) * t)

        return {
            "backlight_level": lerp(self.backlight_level, u[0]),
            "profile_depth": float(self.backlight_profile * u[1]),
            "profile_angle_deg": float(360.0 * u[2]),
            "blur_px": lerp(self.blur_px, u[3]),
            "noise": lerp(self.noise, u[4]),
            "bits": int(self.bits[min(int(u[5] * len(self.bits)), len(self.bits) - 1)]),
            "diffuse": bool(u[6] < self.diffuse_fraction),
            "substrate_reflectance": lerp(self.substrate_reflectance, u[7]),
            "mono": bool(u[8] < self.mono_fraction),
            "substrate_index": lerp(self.substrate_index, u[9]),
        }


#: A starting point that covers the real frames of DESIGN.md (any of it can be changed).
PRESETS = {
    "none": Augment(),
    "real": Augment(backlight_level=(0.6, 1.1), backlight_profile=0.25, blur_px=(0.0, 1.2), noise=(0.7, 3.0),
                    bits=BITS, diffuse_fraction=0.15, substrate_index=(1.38, 1.60), D0_mm=(0.3, 4.0),
                    mono_fraction=0.25),
}


def json_ready(d: dict) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def apply_optics(optics: RigOptics, p: dict) -> RigOptics:
    """The optics of one image: backlight level, diffuse backlight, substrate index or reflectance."""
    optics.backlight = optics.backlight * p["backlight_level"]
    optics.backlight_through = 0.0 if p["diffuse"] else 1.0
    if p.get("substrate_reflectance", 0.0) > 0.0:
        optics.substrate_reflectance = p["substrate_reflectance"]
    if p.get("substrate_index", 0.0) > 0.0 and not material(optics.substrate_material).mirror_like:
        optics.substrate_index = complex(p["substrate_index"], 0.0)
    return optics


def sensor_for(p: dict, base: Sensor | None = None) -> Sensor:
    """The camera sensor of one image: bit depth with its own dark level, noise and full scale."""
    b = base or Sensor()
    f = 2.0 ** (p["bits"] - b.bits)
    top = 2 ** p["bits"] - 1
    return Sensor(crosstalk=np.asarray(b.crosstalk), bits=p["bits"], full_scale=b.full_scale / (2 ** b.bits - 1) * top,
                  electrons_per_count=b.electrons_per_count / f / max(p["noise"], 1e-6) ** 2,
                  read_noise_counts=b.read_noise_counts * f * p["noise"], dark_counts=b.dark_counts * f)


def backlight_profile(shape: tuple, p: dict) -> np.ndarray:
    """(H, W) factor on the backlight: 1 at one side, 1 - depth at the far corner, quadratic."""
    H, W = shape
    if p["profile_depth"] <= 0:
        return np.ones((H, W))
    a = math.radians(p["profile_angle_deg"])
    yy, xx = np.mgrid[0:H, 0:W]
    t = ((xx / max(W - 1, 1) - 0.5) * math.cos(a) + (yy / max(H - 1, 1) - 0.5) * math.sin(a))
    t = (t - t.min()) / max(t.max() - t.min(), 1e-12)
    return 1.0 - p["profile_depth"] * t ** 2


def radiance_for(radiance: np.ndarray, p: dict) -> np.ndarray:
    """Per-light radiance (H, W, 3) after the backlight profile and the extra blur."""
    out = radiance.astype(np.float32, copy=True)
    out[..., 2] *= backlight_profile(out.shape[:2], p).astype(np.float32)
    if p["blur_px"] > 0:
        out = cv2.GaussianBlur(out, (0, 0), p["blur_px"], borderType=cv2.BORDER_REPLICATE)
    return out


def to_reference_counts(counts: np.ndarray, sensor: Sensor, ref: Sensor | None = None) -> np.ndarray:
    """Counts of `sensor` re-expressed on the reference sensor's scale (12-bit, its dark level).

    The dark level is subtracted and the rest scaled by the ratio of full scales, as a camera's
    levels are measured and removed before the network sees a frame; the steps of the original
    bit depth stay in the values.
    """
    ref = ref or Sensor()
    g = ref.full_scale / sensor.full_scale
    out = (counts.astype(np.float64) - sensor.dark_counts) * g + ref.dark_counts
    return np.clip(np.rint(out), 0, 2 ** ref.bits - 1).astype(np.uint16)


def mono_radiance(radiance: np.ndarray) -> np.ndarray:
    """A mono camera's one plane (every light) put where the backlight's is; the others zero."""
    out = np.zeros_like(radiance)
    out[..., 2] = radiance.sum(-1)
    return out
