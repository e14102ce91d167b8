"""Optical constants of the substrates the renderer knows, with their sources.

A substrate is an opaque solid below z = 0 whose top is an optical interface: with air where it
is dry, with the liquid under the drop (the wetted base). Both reflect by Fresnel's equations for
the substrate's complex refractive index n + ik at the lateral LEDs' and the backlight's
wavelengths (~455-632 nm; the dispersion over that range moves reflectances by < 1 % and is
ignored). What is transmitted is absorbed in this model: PLA and PDMS substrates are printed or
cast on opaque supports, and light scattered diffusely below the surface is spread over the whole
image rather than forming glare points.

Structured substrates' grooves are not geometry here: they hide the backlight in the substrate's
edge profile when seen along the grooves (`labkit.synth.render._substrate_blocks`) and their
surface is treated as flat for reflection.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    """One substrate: name, complex refractive index (n + ik), what lies below, the source."""

    name: str
    index: complex
    below: str
    source: str

    @property
    def mirror_like(self) -> bool:
        """Reflects like a metal or a semiconductor (k > 0 or n > 2.5): a wafer, polished metal."""
        return self.index.imag > 0 or self.index.real > 2.5


#: Per-substrate optical constants (the names of labkit.synth.impact.SUBSTRATES, and a few more).
MATERIALS: dict[str, Material] = {m.name: m for m in (
    Material("SiOx", complex(3.88, 0.019), "absorbing",
             "silicon wafer with a native/thermal oxide of a few nm (optically thin): crystalline Si "
             "at 633 nm, n = 3.88, k = 0.019 (Green 2008, Sol. Energy Mater. Sol. Cells 92:1305)"),
    Material("PLA", complex(1.46, 0.0), "absorbing",
             "polylactic acid, n = 1.45-1.47 in the visible (Auras et al. 2004, Macromol. Biosci. "
             "4:835); printed PLA on an opaque support"),
    Material("PDMS", complex(1.41, 0.0), "absorbing",
             "Sylgard 184, n = 1.412 at 633 nm (Schneider et al. 2009, J. Micromech. Microeng. "
             "19:065008); cast PDMS on an opaque support"),
    Material("glass", complex(1.52, 0.0), "absorbing",
             "soda-lime or BK7 glass, n = 1.515-1.52 at 589 nm (Schott datasheet); on a black support"),
    Material("black", complex(1.50, 0.0), "absorbing",
             "black plastic or anodised support: a dielectric of n ~ 1.5 whose transmitted light is "
             "absorbed (only Fresnel reflection at its surface)"),
)}


def material(name: str) -> Material:
    """The material called `name`; a clear error naming the known ones otherwise."""
    try:
        return MATERIALS[name]
    except KeyError:
        raise ValueError(f"unknown substrate material {name!r}; known: {', '.join(sorted(MATERIALS))}") from None


def material_name_for(substrate_name: str) -> str:
    """The material of a wetting substrate (labkit.synth.impact.SUBSTRATES) by its name; "black"
    for a substrate the table does not know."""
    return substrate_name if substrate_name in MATERIALS else "black"
