"""click parameter types for labkit's option syntaxes: `A:B` ranges, `K/N` parts, grid resolutions,
finite number ranges and Dask scheduler addresses.

A value that does not fit is a usage error naming the option and what was expected (exit 2).
"""

from __future__ import annotations

import click


class FrameRange(click.ParamType):
    """`A:B`: frames A to B-1 (A may be left out: 0). Converts to the tuple (A, B)."""

    name = "A:B"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, tuple):
            return value
        try:
            a, b = str(value).split(":")
            a, b = int(a or 0), int(b)
        except ValueError:
            self.fail(f"{value!r}: expected A:B (first, then one past the last)", param, ctx)
        if a < 0:
            self.fail(f"{value}: A must be 0 or more", param, ctx)
        if b <= a:
            self.fail(f"{value}: the range is {'empty' if a == b else 'reversed'}; B must be greater than A", param, ctx)
        return a, b


class Part(click.ParamType):
    """`K/N`: part K of N (0 <= K < N). Converts to the tuple (K, N)."""

    name = "K/N"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, tuple):
            return value
        try:
            k, n = (int(v) for v in str(value).split("/"))
        except ValueError:
            self.fail(f"must look like K/N (e.g. 0/4), got {value!r}", param, ctx)
        if not (n >= 1 and 0 <= k < n):
            self.fail(f"{value}: need 0 <= K < N", param, ctx)
        return k, n


class Resolution(click.ParamType):
    """A reconstruction grid resolution: 32 times a power of two, at most 1024 (voxels per side)."""

    name = "N"

    def convert(self, value, param, ctx):
        from ..recon.options import check_resolution
        from ..errors import LabkitError

        try:
            return check_resolution(int(value))
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a whole number", param, ctx)
        except LabkitError as exc:
            self.fail(str(exc), param, ctx)


class FiniteRange(click.FloatRange):
    """A finite float in [min, max] (click's FloatRange lets nan through, and every bound compares false)."""

    def convert(self, value, param, ctx):
        import math

        v = super().convert(value, param, ctx)
        if v is not None and not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return v


class SchedulerAddress(click.ParamType):
    """A Dask scheduler address: `[tcp|tls|ws|wss|ucx]://HOST:PORT` (or `HOST:PORT`, meaning tcp).

    HOST is a host name, an IPv4 address or a bracketed IPv6 address; PORT is 1-65535. Anything
    else is refused here, before any connection is tried.
    """

    name = "ADDRESS"
    _RE = r"^(?:(tcp|tls|ws|wss|ucx)://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}))(?::(\d{1,5}))$"

    def convert(self, value, param, ctx):
        import re

        if value is None:
            return value
        m = re.match(self._RE, str(value))
        if not m or not 1 <= int(m.group(3)) <= 65535:
            self.fail(f"{value!r} is not a scheduler address; expected e.g. tcp://host:8786 "
                      "(protocol tcp, tls, ws, wss or ucx; a host name or IP address; a port 1-65535)", param, ctx)
        return value if m.group(1) else f"tcp://{value}"


FRAME_RANGE = FrameRange()
RESOLUTION = Resolution()
PART = Part()
SCHEDULER = SchedulerAddress()


class ModelFamily(click.ParamType):
    """A model family by code or name (labkit.recon.families: C / glare-points, E / silhouette);
    converts to its code, the name model files store."""

    name = "family"

    def get_metavar(self, param, ctx=None):
        from ..recon import families

        return "[" + "|".join(families.choices()) + "]"

    def convert(self, value, param, ctx):
        if value is None:
            return value
        from ..errors import ModelError
        from ..recon import families

        try:
            return families.get(value).code
        except ModelError as exc:
            self.fail(str(exc), param, ctx)
