"""Before a protocol runs: its plan (units checked against the rig's limits), its default session
file and what the session records of the rig.

    units = plan(load_protocol("p.yaml"), open_rig(load_rig("rig.yaml")))   # touches no device
    path = default_session_path(protocol, rig)       # EXPORT_FOLDER/<protocol name>.h5
"""

from __future__ import annotations

from pathlib import Path

import yaml

from ..paths import safe_name
from .runner import Runner, Unit
from .schema import Protocol


class NoSession:
    """Stands in for a session while planning: nothing journaled, nothing registered."""

    def journal(self) -> list:
        return []

    def recordings(self) -> list:
        return []


def plan(protocol: Protocol, rig) -> list[Unit]:
    """The units `protocol` would run on `rig` (a `labkit.hardware.rig.Rig`, not connected), after
    checking every setting against the rig's limits (SafetyLimitError otherwise)."""
    runner = Runner(protocol, rig, NoSession(), resume=False)
    runner.check_limits()
    return runner.units


def file_stem(name: str) -> str:
    """`name` as one safe file-name component (`labkit.paths.safe_name`): runs of anything but ASCII
    letters, digits and '._+-' become '_', leading dots are dropped (no hidden files, no '..');
    "session" if nothing is left."""
    return safe_name(name, default="session")


def default_session_path(protocol: Protocol, rig) -> Path:
    """Where `labkit run` keeps the session without --session: in the rig's export folder, named
    after the protocol (EXPORT_FOLDER/<name>.h5), so that a run's session lies with its exports and
    never in the folder of the rig file or the protocol (which may be a source checkout)."""
    return Path(rig.export_folder) / f"{file_stem(protocol.name)}.h5"


def session_rig_yaml(cfg) -> str:
    """The rig file (a `labkit.config.RigConfig`) as the session records it: every setting, except
    a camera.mm_per_px the file does not set on a real rig (the model's default would otherwise pass
    for a calibration; a simulated camera renders at it, so there it is kept)."""
    data = cfg.model_dump()
    if not cfg.simulated and "mm_per_px" not in cfg.camera.model_fields_set:
        data["camera"].pop("mm_per_px", None)
    return yaml.safe_dump(data)
