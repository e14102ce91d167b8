"""Liquids and gravity: the one place labkit takes density, surface tension and viscosity from.

    from labkit.liquids import Liquid, liquid, dimensionless
    liq = liquid("glycerol-water-50")          # a named preset (see PRESETS)
    liq = Liquid("my oil", rho=960, sigma=0.0208, mu=0.048)
    dimensionless(D0_mm=2.1, U0_m_s=0.7, liq=liq)   # We, Re, Oh, Bo on D0

Units: SI throughout (rho kg/m^3, sigma N/m, mu Pa s; g m/s^2).

Preset values (round to what matters here, about 1 %; measure your own liquid where it counts):

- water, 20 C: rho 998.2 kg/m^3, mu 1.002 mPa s (IAPWS-95 / IAPWS 2008), sigma 72.75 mN/m
  (IAPWS 2014). The preset keeps labkit's long-standing rounding 998 / 72.8 mN/m / 1.00 mPa s
  (within 0.2 % of those), so that synthetic sequences stay what they were.
- ethanol, 20 C: rho 789.3 kg/m^3, sigma 22.39 mN/m, mu 1.20 mPa s (CRC Handbook of Chemistry and
  Physics; Vazquez, Alvarez & Navaza 1995 for sigma).
- glycerol-water mixtures, 20 C, by mass fraction of glycerol (density and surface tension: the
  Glycerine Producers' Association tables, 1963; viscosity: Segur & Oberstar 1951):
  50 %: rho 1126.3, sigma 70.0 mN/m, mu 6.00 mPa s;  70 %: rho 1181.0, sigma 67.6 mN/m,
  mu 22.5 mPa s;  85 %: rho 1221.3, sigma 66.0 mN/m, mu 109 mPa s.  The surface tensions of the
  mixtures are the least certain of these (+-1 mN/m between sources).
- silicone oils (polydimethylsiloxane, named by kinematic viscosity), 25 C, from the Dow XIAMETER
  PMX-200 data sheet: 1 cSt rho 818, sigma 17.4 mN/m; 5 cSt rho 913, sigma 19.7 mN/m; 10 cSt rho 935,
  sigma 20.1 mN/m; 50 cSt rho 960, sigma 20.8 mN/m; 100 cSt rho 965, sigma 20.9 mN/m; dynamic
  viscosity mu = nu rho.

Gravity: G = 9.81 m/s^2 (standard gravity is 9.80665; the 0.03 % difference is far below the
resolution of a U0 fit), used by the falling-drop fits, the synthetic sequences and Bo.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from .errors import ConfigError

G = 9.81  # m/s^2


@dataclass(frozen=True)
class Liquid:
    """Liquid properties in SI units: density kg/m^3, surface tension N/m, viscosity Pa s."""

    name: str = "water"
    rho: float = 998.0
    sigma: float = 0.0728
    mu: float = 1.0e-3

    def __post_init__(self):
        for field, v in (("rho", self.rho), ("sigma", self.sigma), ("mu", self.mu)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"liquid {self.name!r}: {field} must be a positive number, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _oil(cst: float, rho: float, sigma_mn: float) -> Liquid:
    return Liquid(f"silicone-oil-{cst:g}cSt", rho, sigma_mn * 1e-3, cst * 1e-6 * rho)


WATER = Liquid()

PRESETS: dict[str, Liquid] = {
    "water": WATER,
    "ethanol": Liquid("ethanol", 789.3, 0.02239, 1.20e-3),
    "glycerol-water-50": Liquid("glycerol-water-50", 1126.3, 0.0700, 6.00e-3),
    "glycerol-water-70": Liquid("glycerol-water-70", 1181.0, 0.0676, 22.5e-3),
    "glycerol-water-85": Liquid("glycerol-water-85", 1221.3, 0.0660, 109e-3),
    **{o.name: o for o in (_oil(1, 818, 17.4), _oil(5, 913, 19.7), _oil(10, 935, 20.1),
                           _oil(50, 960, 20.8), _oil(100, 965, 20.9))},
}

#: temperature (deg C) each preset's values hold at
PRESET_TEMPERATURE_C = {k: (25.0 if k.startswith("silicone") else 20.0) for k in PRESETS}


def liquid(name: str | None = None, rho: float | None = None, sigma: float | None = None,
           mu: float | None = None) -> Liquid:
    """A preset by name, optionally with some properties replaced; or a custom liquid from all three.

    With no name, all of rho, sigma and mu are needed unless none is given (then: water).
    """
    given = {k: v for k, v in (("rho", rho), ("sigma", sigma), ("mu", mu)) if v is not None}
    if name is None:
        if not given:
            return WATER
        missing = [k for k in ("rho", "sigma", "mu") if k not in given]
        if missing:
            raise ConfigError(f"a custom liquid needs rho, sigma and mu (SI units); missing: {', '.join(missing)} "
                              f"(or name a preset: {', '.join(PRESETS)})")
        return Liquid("custom", **given)
    key = str(name).strip().lower()
    if key not in PRESETS:
        raise ConfigError(f"liquid {name!r} is not a preset; expected one of {', '.join(PRESETS)} "
                          "(or give rho, sigma and mu)")
    base = PRESETS[key]
    if not given:
        return base
    return Liquid(f"{base.name} (modified)", given.get("rho", base.rho), given.get("sigma", base.sigma),
                  given.get("mu", base.mu))


def from_config(spec: Any) -> Liquid:
    """A liquid from a rig file's `liquid:` entry: a preset name, or a mapping with name/rho/sigma/mu."""
    if spec is None:
        return WATER
    if isinstance(spec, str):
        return liquid(spec)
    if isinstance(spec, dict):
        unknown = set(spec) - {"name", "rho", "sigma", "mu"}
        if unknown:
            raise ConfigError(f"liquid: unknown field(s) {', '.join(sorted(unknown))}; expected name, rho, sigma, mu")
        name = spec.get("name")
        props = {k: float(spec[k]) for k in ("rho", "sigma", "mu") if k in spec}
        if name is not None and str(name).lower() not in PRESETS:
            if len(props) != 3:
                raise ConfigError(f"liquid {name!r}: not a preset, so rho, sigma and mu are all needed")
            return Liquid(str(name), **props)
        return liquid(name, **props)
    raise ConfigError(f"liquid: expected a preset name or a mapping, got {type(spec).__name__}")


def dimensionless(D0_mm: float, U0_m_s: float, liq: Liquid = WATER) -> dict[str, float]:
    """We, Re, Oh and Bo, all on the drop diameter D0 (mm) and impact speed U0 (m/s)."""
    D = D0_mm * 1e-3
    return {"We": liq.rho * U0_m_s ** 2 * D / liq.sigma, "Re": liq.rho * U0_m_s * D / liq.mu,
            "Oh": liq.mu / math.sqrt(liq.rho * liq.sigma * D), "Bo": liq.rho * G * D ** 2 / liq.sigma}
