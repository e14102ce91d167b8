"""click parameter types for labkit's option syntaxes: `A:B` frame ranges and `K/N` parts."""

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
            return int(a or 0), int(b)
        except ValueError:
            self.fail(f"{value!r}: expected A:B (first frame, one past the last)", param, ctx)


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


FRAME_RANGE = FrameRange()
PART = Part()
