"""Options shared by `measure` and `reconstruct`: substrate kind and line, liquid, camera, image folders."""

from __future__ import annotations

import click

from ..calib.substrate import KINDS


def analysis_options(f):
    """--substrate-kind, --line-row, --liquid/--rho/--sigma/--mu, --dark, --fps (stored per recording)."""
    opts = [
        click.option("--substrate-kind", type=click.Choice(KINDS), default=None,
                     help="dark band, grey edge or mirror (default: detected, or as stored for the recording)."),
        click.option("--line-row", type=float, default=None,
                     help="Substrate line's row in camera pixels (horizontal), instead of detecting it."),
        click.option("--liquid", "liquid_name", default=None,
                     help="Liquid preset (water, ethanol, glycerol-water-50/70/85, silicone-oil-1/5/10/50/100cSt)."),
        click.option("--rho", type=float, default=None, help="Liquid density, kg/m^3 (replaces the preset's)."),
        click.option("--sigma", type=float, default=None, help="Surface tension, N/m."),
        click.option("--mu", type=float, default=None, help="Dynamic viscosity, Pa s."),
        click.option("--dark", type=float, default=None,
                     help="Camera dark level in counts (default: from the data's darkest region)."),
        click.option("--fps", type=float, default=None, help="Frame rate of an image folder (stored beside it)."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def liquid_from(name, rho, sigma, mu):
    """The Liquid of the options, or None when none was given (then: stored, rig file, water)."""
    from ..liquids import liquid

    if name is None and rho is None and sigma is None and mu is None:
        return None
    return liquid(name, rho, sigma, mu)
