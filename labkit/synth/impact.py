"""Parametric droplet-impact sequences: falling drop -> spreading -> recoil -> sessile cap.

`ImpactSequence(D0_mm, U0_m_s, liquid, substrate).shape_at(t_s)` returns the droplet at time t
(t = 0 at first contact) with exactly the drop's volume. The model is kinematic, not a flow
solution; it reproduces what the reconstruction must cope with, at the scales of the paper's
cases (water, D0 ~ 2.1 mm, U0 0.45-0.9 m/s):

- t < 0: a spheroid falling at U0 (gravity included) with a damped Rayleigh mode-2 oscillation.
- 0 <= t < t_s: spreading; contact radius ~ sqrt(t) up to beta_max (Laan et al. 2014 scaling),
  a flattening profile with a rim at the lamella's edge.
- t >= t_s: recoil and damped oscillation of the contact radius towards the equilibrium cap of
  the substrate's contact angle, with decaying capillary waves on the surface.
- grooved substrates: an elliptic footprint (larger spreading along the grooves) whose axis
  turns with the orientation angle alpha; hydrophobic substrates: an optional Worthington-jet
  droplet and a partial rebound that pinches off an upper body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .shapes import RevolvedBody, Sphere, Spheroid, Union, spheroid_body, truncated_sphere

from ..liquids import G, WATER, Liquid  # noqa: F401  (one Liquid, one g for all of labkit)


@dataclass(frozen=True)
class Substrate:
    """Wetting of a substrate.

    Contact angles (deg) along and across the grooves; equal for a flat substrate. The paper's
    table gives PLA 63/76 and PDMS 97/107 deg (equilibrium); the lower angle and the larger
    spreading lie along the grooves.

    aspect_eq / aspect_spread: footprint length along / across the grooves of the resting drop and
    at maximum spreading. None (the default) derives them from the contact angles: the ratio of
    the two caps' contact radii at rest (1.10-1.11 for PLA and PDMS), 1.5x its excess while
    spreading (1.16). Pinning on the ridges can elongate drops more (1.2-1.5 is reported); set them
    to model that. The bundled models were trained on the default.
    """

    name: str
    theta_parallel_deg: float
    theta_transversal_deg: float
    grooved: bool = False
    groove_pitch_mm: float = 0.0
    groove_depth_mm: float = 0.0
    jet: bool = False
    aspect_eq: float | None = None
    aspect_spread: float | None = None

    @property
    def theta_eq_deg(self) -> float:
        return 0.5 * (self.theta_parallel_deg + self.theta_transversal_deg)


SUBSTRATES = {
    "SiOx": Substrate("SiOx", 45.0, 45.0),
    "PLA": Substrate("PLA", 63.0, 76.0, grooved=True, groove_pitch_mm=0.154, groove_depth_mm=0.06),
    "PDMS": Substrate("PDMS", 97.0, 107.0, grooved=True, groove_pitch_mm=0.12, groove_depth_mm=0.06,
                      jet=True),
}


def _cap_contact_radius(volume: float, theta_deg: float) -> float:
    th = math.radians(theta_deg)
    R = (3 * volume / (math.pi * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2)) ** (1 / 3)
    return R * math.sin(th)


@dataclass(frozen=True)
class ImpactSequence:
    """A drop of diameter D0 (mm) hitting a substrate at U0 (m/s); see the module docstring.

    alpha_deg is the angle between the grooves and the camera axis (0 = parallel).
    """

    D0_mm: float = 2.1
    U0_m_s: float = 0.7
    liquid: Liquid = WATER
    substrate: Substrate = SUBSTRATES["SiOx"]
    alpha_deg: float = 0.0
    oscillation: float = 0.03  # initial relative amplitude of the falling drop's mode-2 oscillation
    phase: float = 0.0  # rad, of that oscillation at t = 0

    # ---- dimensionless groups (D0, not the radius)
    @property
    def We(self) -> float:
        return self.liquid.rho * self.U0_m_s ** 2 * self.D0_mm * 1e-3 / self.liquid.sigma

    @property
    def Re(self) -> float:
        return self.liquid.rho * self.U0_m_s * self.D0_mm * 1e-3 / self.liquid.mu

    @property
    def volume_mm3(self) -> float:
        return math.pi / 6 * self.D0_mm ** 3

    @property
    def beta_max(self) -> float:
        """Maximum spreading ratio, Laan et al. (2014): Re^(1/5) P^(1/2) / (A + P^(1/2)), P = We Re^(-2/5)."""
        P = self.We * self.Re ** (-0.4)
        return self.Re ** 0.2 * math.sqrt(P) / (1.24 + math.sqrt(P))

    @property
    def t_spread_s(self) -> float:
        """Time to maximum spreading; ~ 0.8 D0/U0 at these We (inertial scaling), s."""
        return 0.8 * self.D0_mm * 1e-3 / self.U0_m_s

    @property
    def capillary_time_s(self) -> float:
        R = self.D0_mm * 5e-4
        return math.sqrt(self.liquid.rho * R ** 3 / self.liquid.sigma)

    # ---- anisotropy of a grooved substrate
    def _stretch(self, spreading: bool) -> float:
        s = self.substrate
        if not s.grooved:
            return 1.0
        ratio = s.aspect_spread if spreading else s.aspect_eq
        if ratio is None:
            ratio = (_cap_contact_radius(self.volume_mm3, s.theta_parallel_deg)
                     / _cap_contact_radius(self.volume_mm3, s.theta_transversal_deg))
            if spreading:  # the grooves guide the lamella: a stronger anisotropy while spreading
                ratio = 1.0 + 1.5 * (ratio - 1.0)
        return math.sqrt(ratio)

    @property
    def yaw_deg(self) -> float:
        """Yaw of the body x axis (the groove direction): alpha = 0 puts it along the camera axis y."""
        return 90.0 - self.alpha_deg

    # ---- shapes
    def shape_at(self, t_s: float):
        """The droplet at time t_s (s, 0 = first contact) as a Shape in mm."""
        R = self.D0_mm / 2
        V = self.volume_mm3
        if t_s < 0:
            omega = math.sqrt(8 * self.liquid.sigma / (self.liquid.rho * (R * 1e-3) ** 3))
            decay = math.exp(-t_s / (20 * self.capillary_time_s))  # the oscillation decays forward in time
            eps = float(np.clip(self.oscillation * decay * math.cos(omega * t_s + self.phase), -0.2, 0.2))
            b = R * (1 + eps) ** (2 / 3)
            a = math.sqrt(R ** 3 / b)
            # the centre of mass falls ballistically (U0 at contact, gravity); the oscillating
            # surface may not cross the substrate before t = 0
            gap_mm = (-self.U0_m_s * t_s - 0.5 * G * t_s ** 2) * 1e3
            return Spheroid(a, b, (0.0, 0.0, max(R + gap_mm, b)))
        ts = self.t_spread_s
        tc = self.capillary_time_s
        theta_eq = self.substrate.theta_eq_deg
        cap = truncated_sphere(V, theta_eq)
        rc_eq = _cap_contact_radius(V, theta_eq)
        rc_max = self.beta_max * R
        jet_fraction = 0.02 if self.substrate.jet else 0.0
        if t_s < ts:
            x = t_s / ts
            rc = rc_max * math.sqrt(1 - (1 - x) ** 2)
            # the upper drop still a sphere coming down, the lamella growing beneath it
            first = truncated_sphere(V, 170.0 - 80.0 * x)
            body = _blend(first, self._lamella(max(rc, 1e-3), x), math.sqrt(x), 0.0)
            stretch = 1.0 + (self._stretch(True) - 1.0) * x
            blend_to_cap = 0.0
            waves = 0.0
        else:
            dt = t_s - ts
            tau = 2.5 * tc
            omega = 2 * math.pi / (4.0 * tc)
            rc = rc_eq + (rc_max - rc_eq) * math.exp(-dt / tau) * math.cos(omega * dt)
            rc = max(rc, 0.45 * rc_eq)
            body = self._lamella(rc, 1.0)
            blend_to_cap = 1.0 - math.exp(-dt / (1.5 * tc))
            stretch = self._stretch(False) + (self._stretch(True) - self._stretch(False)) * math.exp(-dt / tau)
            waves = 0.08 * math.exp(-dt / (2 * tc)) * math.sin(omega * 2 * dt)
        body = _blend(body, cap, blend_to_cap, waves)
        main_volume = V * (1 - jet_fraction) if (jet_fraction and t_s >= ts + 2 * tc) else V
        body = _with_volume(body, main_volume)
        body = replace(body, sx=stretch, sy=1.0 / stretch, yaw_deg=self.yaw_deg, _mesh=None)
        if main_volume < V:
            r_j = (3 * (V - main_volume) / (4 * math.pi)) ** (1 / 3)
            rise = 0.3 * (t_s - ts - 2 * tc) * 1e3  # 0.3 m/s upwards
            z = body.top_height() + r_j * 1.2 + rise
            return Union([body, Sphere(r_j, (0.0, 0.0, z))])
        return body

    def _lamella(self, rc: float, w: float) -> RevolvedBody:
        """Spreading profile over [0, rc]: dome + thin film + rim; w in [0, 1] flattens the dome."""
        n = 160
        u = np.sin(np.linspace(0, np.pi / 2, n))
        rho = rc * u
        dome = (1 - u ** 2) ** (0.5 + 1.5 * w)
        film = 0.08 * (1 - u ** 8)
        rim = 0.10 * w * np.exp(-((u - 0.9) / 0.06) ** 2)
        zhi = dome * (1 - 0.6 * w) + film * w + rim
        zhi[-1] = 0.0
        return RevolvedBody(rho, np.zeros(n), zhi)


def _blend(a: RevolvedBody, b: RevolvedBody, w: float, waves: float) -> RevolvedBody:
    """Blend two profiles in normalised radius u = rho/rho_max; add capillary waves to the top."""
    n = 120
    u = np.sin(np.linspace(0, np.pi / 2, n))
    ra, rb = a.rho[-1], b.rho[-1]
    rmax = (1 - w) * ra + w * rb
    zlo = (1 - w) * np.interp(u, a.rho / ra, a.zlo) + w * np.interp(u, b.rho / rb, b.zlo)
    za = np.interp(u, a.rho / ra, a.zhi)
    zb = np.interp(u, b.rho / rb, b.zhi)
    zhi = (1 - w) * za + w * zb
    if waves:
        zhi = zhi * (1 + waves * np.cos(3 * np.pi * u) * (1 - u ** 2))
    zhi[-1] = zlo[-1]
    return RevolvedBody(u * rmax, zlo, np.maximum(zhi, zlo))


def _with_volume(body: RevolvedBody, volume: float) -> RevolvedBody:
    """Scale heights so the body holds exactly `volume` (volume is linear in a z scale)."""
    f = volume / body.volume_mm3
    return RevolvedBody(body.rho, body.zlo * f, body.zhi * f, body.sx, body.sy, body.yaw_deg, body.center)


def sequence_for(case: str, aspect_eq: float | None = None, aspect_spread: float | None = None,
                 **kw) -> ImpactSequence:
    """A named case like the paper's: 'flat' (SiOx), 'PLA' or 'PDMS', with alpha and speed in kw.

    aspect_eq / aspect_spread override the grooved substrate's footprint anisotropy (see Substrate);
    on the flat substrate they must be left out.
    """
    from ..errors import LabkitError

    sub = {"flat": "SiOx", "sioX": "SiOx"}.get(case, case)
    if sub not in SUBSTRATES:
        raise LabkitError(f"unknown case {case!r}; expected one of flat, {', '.join(SUBSTRATES)}")
    substrate = SUBSTRATES[sub]
    if aspect_eq is not None or aspect_spread is not None:
        if not substrate.grooved:
            raise LabkitError(f"case {case!r}: aspect_eq/aspect_spread need a grooved substrate (PLA or PDMS)")
        for name, v in (("aspect_eq", aspect_eq), ("aspect_spread", aspect_spread)):
            if v is not None and not 1.0 <= v <= 3.0:
                raise LabkitError(f"case {case!r}: {name} = {v} is outside 1..3 (length along / across the grooves)")
        substrate = replace(substrate, aspect_eq=aspect_eq, aspect_spread=aspect_spread)
    return ImpactSequence(substrate=substrate, **kw)
