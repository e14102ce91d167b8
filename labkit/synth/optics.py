"""The rig's optics as numbers: camera, lights, crosstalk and sensor, shared by renderer and tests.

Frames (DESIGN.md): world x right in the image, z up, y along the camera axis away from the
camera; the camera looks along +y, so the direction *to* the camera is -y. A light's direction is
the direction its light *travels*. The scattering angle theta is the angle between that direction
and the direction to the camera; the elevation Phi is the angle of the light's source above the
horizontal plane.

For a sphere of radius R the p=0 (reflected) glare point of a light lies R*cos(theta/2) from the
centre, towards the light (0.672 R at 95.6 deg).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .substrates import material

TO_CAMERA = np.array([0.0, -1.0, 0.0])


def light_direction(scattering_deg: float, elevation_deg: float, side: float) -> np.ndarray:
    """Unit travel direction of a lateral light.

    The source sits at elevation `elevation_deg` on the `side` (+1: +x, right; -1: left) and its
    travel direction makes `scattering_deg` with the direction to the camera.
    """
    sy = math.cos(math.radians(scattering_deg))  # source direction's y component
    sz = math.sin(math.radians(elevation_deg))
    sx2 = 1.0 - sy ** 2 - sz ** 2
    if sx2 < 0:
        raise ValueError(f"scattering {scattering_deg} deg and elevation {elevation_deg} deg are incompatible")
    source = np.array([side * math.sqrt(sx2), sy, sz])
    return -source


@dataclass
class Light:
    """A lateral LED: a disc emitter seen from the drop.

    `direction` is the light's unit travel direction; the emitter, of diameter `diameter_mm`, sits
    `distance_mm` from the drop against it, so the drop sees it as a disc of angular radius
    `angular_radius_deg`. `divergence_deg` is the beam's full divergence (the paper's 4 deg): the
    drop sits on the beam's axis and the 5 mm field is lit evenly, so it does not weight the image.
    `intensity` is relative: at 1 the LED's radiance is set so that its reflected energy matches
    the rig's empirical brightness (glare points that clip the sensor, as in the rig's images).
    """

    name: str
    direction: tuple[float, float, float]
    divergence_deg: float = 4.0
    intensity: float = 1.0
    distance_mm: float = 1000.0
    diameter_mm: float = 35.0

    @property
    def angular_radius_deg(self) -> float:
        """Angular radius (deg) of the emitter as seen from the drop."""
        return math.degrees(math.atan2(0.5 * self.diameter_mm, self.distance_mm))


@dataclass
class Camera:
    """Orthographic camera: a width x height pixel grid over the x-z plane.

    Pixel (row r, col c) looks along +y through x = x0_mm + (c + 0.5) * mm_per_px and
    z = z1_mm - (r + 0.5) * mm_per_px (rows grow downwards). `focus_y_mm` is the plane in focus;
    `blur_px_per_mm` the defocus blur radius per mm off that plane. `acceptance_deg` is the
    half-angle of the cone of rays the lens accepts from one object point, as a disc of the
    aperture's area: the paper's pentagon of 10.6 mm circumdiameter at a 120 mm working distance
    (60 mm lens at 1:1) spans 2.53 deg to its corners, 2.2 deg as the disc of equal area. A
    light's specular image is seen where this cone overlaps the light's disc
    (`labkit.synth.render.disc_overlap`).
    """

    width: int = 256
    height: int = 256
    mm_per_px: float = 4.8 / 256
    x0_mm: float = -2.4
    z1_mm: float = 4.5
    focus_y_mm: float = 0.0
    blur_px_per_mm: float = 0.0
    acceptance_deg: float = 2.2

    @classmethod
    def square(cls, size_px: int, fov_mm: float = 4.8, z_bottom_mm: float = -0.3, **kw) -> "Camera":
        """A square view of side `fov_mm` centred on x = 0 with its bottom at `z_bottom_mm`."""
        return cls(size_px, size_px, fov_mm / size_px, -fov_mm / 2, z_bottom_mm + fov_mm, **kw)

    def pixel_of(self, x_mm, z_mm):
        """(col, row) pixel coordinates (continuous; pixel centres at integers) of world x, z."""
        return (np.asarray(x_mm) - self.x0_mm) / self.mm_per_px - 0.5, (self.z1_mm - np.asarray(z_mm)) / self.mm_per_px - 0.5

    def world_of(self, col, row):
        """World (x, z) in mm of continuous pixel coordinates."""
        return self.x0_mm + (np.asarray(col) + 0.5) * self.mm_per_px, self.z1_mm - (np.asarray(row) + 0.5) * self.mm_per_px


@dataclass
class Sensor:
    """Camera sensor: crosstalk, gain, noise, bit depth.

    `crosstalk[i, k]` is camera channel i's response to light k (k: red LED, green LED, blue
    backlight); `full_scale` maps irradiance 1.0 to that many counts before clipping at
    2^bits - 1; shot noise uses `electrons_per_count`; read noise is in counts.
    """

    crosstalk: np.ndarray = field(default_factory=lambda: np.array(
        [[1.00, 0.10, 0.02], [0.12, 1.00, 0.11], [0.02, 0.09, 1.00]]))
    bits: int = 12
    full_scale: float = 0.8 * 4095
    electrons_per_count: float = 4.0
    read_noise_counts: float = 2.0
    dark_counts: float = 20.0


@dataclass
class RigOptics:
    """The whole optical setup: camera, lateral lights, backlight, sensor, substrate.

    The substrate (when `substrate` is set) is an opaque solid below z = 0 that hides the
    backlight there, over |y| <= `substrate_half_length_mm`. Its top is an optical interface of
    the material `substrate_material` (labkit.synth.substrates: complex index, source): its dry
    top reflects by Fresnel's equations for air over the material, the wetted base of a drop for
    the liquid over it; the transmitted rest is absorbed. `substrate_index` overrides the
    material's index; `substrate_reflectance`, when set, replaces Fresnel by a constant specular
    reflectance at both (a measured value, or a test's). `max_bounces` bounds the internal
    reflections traced inside the drop. The backlight is parallel: a disc of angular radius
    `backlight_radius_deg` about the camera axis as seen from the drop (a diffuser behind a
    collimator), of radiance `backlight`. `backlight_through` scales the backlight seen through
    the drop (1: a parallel backlight's bright centre and glow; 0: a diffuse backlight's uniformly
    dark silhouette).
    """

    camera: Camera = field(default_factory=Camera)
    lights: list = field(default_factory=list)
    backlight: float = 0.85
    sensor: Sensor = field(default_factory=Sensor)
    refractive_index: float = 1.333
    substrate: bool = True
    groove_pitch_mm: float = 0.0
    groove_depth_mm: float = 0.0
    alpha_deg: float = 0.0
    substrate_material: str = "black"
    substrate_index: complex | None = None
    substrate_reflectance: float | None = None
    substrate_half_length_mm: float = 10.0
    max_bounces: int = 10
    backlight_through: float = 1.0
    backlight_radius_deg: float = 3.0

    def __post_init__(self):
        material(self.substrate_material)  # an unknown name fails here, naming the known ones

    @property
    def substrate_n(self) -> complex:
        """Complex refractive index of the substrate (the override, or the material's)."""
        if self.substrate_index is not None:
            return complex(self.substrate_index)
        return material(self.substrate_material).index

    @classmethod
    def paper(cls, camera: Camera | None = None, lateral: bool = True, scattering_deg: float = 95.6,
              elevation_deg: float = 45.0, **kw) -> "RigOptics":
        """The paper's rig: red LED on the right, green on the left, both at theta, Phi; blue backlight."""
        lights = []
        if lateral:
            lights = [Light("red", tuple(light_direction(scattering_deg, elevation_deg, +1.0))),
                      Light("green", tuple(light_direction(scattering_deg, elevation_deg, -1.0)))]
        return cls(camera=camera or Camera(), lights=lights, **kw)

    def describe(self) -> dict:
        """JSON-ready description (the render sidecar), so anyone can check the optics."""
        cam = asdict(self.camera)
        cam["world_origin_px"] = [float(v) for v in self.camera.pixel_of(0.0, 0.0)]
        return {
            "camera": cam,
            "lights": [asdict(light) for light in self.lights],
            "backlight": self.backlight,
            "refractive_index": self.refractive_index,
            "sensor": {**{k: v for k, v in asdict(self.sensor).items() if k != "crosstalk"},
                       "crosstalk": np.asarray(self.sensor.crosstalk).tolist()},
            "substrate": self.substrate, "groove_pitch_mm": self.groove_pitch_mm,
            "groove_depth_mm": self.groove_depth_mm, "alpha_deg": self.alpha_deg,
            "substrate_material": self.substrate_material,
            "substrate_index": [self.substrate_n.real, self.substrate_n.imag],
            "substrate_reflectance": self.substrate_reflectance,
            "substrate_half_length_mm": self.substrate_half_length_mm, "max_bounces": self.max_bounces,
            "backlight_through": self.backlight_through, "backlight_radius_deg": self.backlight_radius_deg,
            "frame": "x right, z up, y away from the camera; rows grow downwards",
        }
