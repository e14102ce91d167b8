"""A protocol's plan without running it: its units, checked against the rig's limits.

    units = plan(load_protocol("p.yaml"), open_rig(load_rig("rig.yaml")))   # touches no device
"""

from __future__ import annotations

from .runner import Runner, Unit
from .schema import Protocol


class _NoSession:
    """Stands in for a session while planning: nothing journaled, nothing registered."""

    def journal(self) -> list:
        return []

    def recordings(self) -> list:
        return []


def plan(protocol: Protocol, rig) -> list[Unit]:
    """The units `protocol` would run on `rig` (a `labkit.hardware.rig.Rig`, not connected), after
    checking every setting against the rig's limits (SafetyLimitError otherwise)."""
    runner = Runner(protocol, rig, _NoSession(), resume=False)
    runner.check_limits()
    return runner.units
