"""The rig file: ports, syringe, LEDs and their limits, camera export folder, pixel scale.

Validated with pydantic before anything connects; an error names the path in the file
(e.g. `leds.channels.red.max_width_us`) and the reason. See protocols/rig_simulated.yaml.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from .errors import ConfigError, LabkitError
from .paths import control_characters, read_regular_file

#: Largest rig or protocol YAML read (a 10 000-unit protocol is well under 1 MiB).
MAX_YAML_BYTES = 4 * 2**20
#: libyaml's loader where PyYAML has it: 100x faster, and it refuses absurd nesting in a millisecond
#: where the pure-Python one takes a second to run out of stack
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
#: Devices of the simulated rig that take injected faults (`simulation.faults`).
FAULT_DEVICES = ("dispenser", "leds")
#: the device faults a simulated rig can inject (simulators implement each; labkit names them)
FAULTS = frozenset({"no_reply", "garbage", "lost_terminator", "disconnect", "alarm", "stall", "slow"})


class Strict(BaseModel):
    """Base of every rig-file and protocol model: unknown keys are errors (a typo is never ignored)."""

    # allow_inf_nan=False: a NaN or infinite width, rate or angle is refused, never compared
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class RigStrict(Strict):
    """Base of the rig-file models: their strings (names, ports, folders) are single lines."""

    @field_validator("*", mode="after")
    @classmethod
    def _no_control_characters(cls, value):
        # names, ports and folders end up in file names, HDF5 attributes and terminals, where a NUL
        # or an ESC does harm
        if isinstance(value, str):
            bad = control_characters(value)
            if bad:
                raise ValueError(f"must be one line without control characters, has {', '.join(bad)}")
        return value


class SyringeSpec(RigStrict):
    """The syringe on the dispenser (mm, uL/s, motor steps per mm of plunger travel).

    `push_direction` is how the plunger is wired: "+Z" (the default) if a move toward +Z pushes
    liquid out, "-Z" if -Z does. It never follows a firmware setting; with GRBL homing on
    (`$22=1`) the driver refuses, at connect, a direction that points at the home switch (the
    switch sits at the retracted end, so a rig that homes toward +Z pushes -Z).
    """

    inner_diameter_mm: float = Field(4.61, gt=0, le=50)
    travel_mm: float = Field(60.0, gt=0)
    max_flow_ul_s: float = Field(20.0, gt=0)
    steps_per_mm: float = Field(250.0, gt=0)
    push_direction: Literal["+Z", "-Z"] = Field("+Z", description="the Z direction that pushes the plunger in")

    @property
    def push_sign(self) -> int:
        """+1 if +Z pushes the plunger in, -1 if -Z does."""
        return 1 if self.push_direction == "+Z" else -1


class DropSpec(RigStrict):
    step_ul: float = Field(0.1, gt=0, description="volume per jog while forming a drop")
    rate_ul_s: float = Field(2.0, gt=0)
    max_ul: float = Field(15.0, gt=0, description="give up if no drop detached after this volume")


def _registered_backend(role: str, name: str) -> str:
    """`name` if labkit.hardware.backends has a `role` backend of that name, else a ValueError naming them."""
    from .hardware import backends

    names = backends.known(role)
    if name not in names:
        raise ValueError(f"unknown {role} backend {name!r}; known backends: {', '.join(names) or 'none'}")
    return name


class DispenserSpec(RigStrict):
    """The dispenser: which driver (`backend`, a name registered in labkit.hardware.backends: grbl,
    ne1000, ...) on which serial port (required unless the rig is simulated)."""

    backend: str = Field("grbl", description="the dispenser's driver, e.g. grbl or ne1000")
    port: str | None = Field(None, description="serial port, e.g. /dev/ttyUSB0 or COM3 (ignored while simulated)")
    baudrate: int = 115200
    timeout_s: float = Field(2.0, gt=0)
    syringe: SyringeSpec = SyringeSpec()
    drop: DropSpec = DropSpec()

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, name: str) -> str:
        return _registered_backend("dispenser", name)


class LedSpec(RigStrict):
    channel: int = Field(ge=1, le=8)
    width_us: float = Field(20.0, gt=0)
    delay_us: float = 0.0
    max_width_us: float = Field(50.0, gt=0)
    max_duty: float = Field(0.5, gt=0, le=1.0)


class LedsSpec(RigStrict):
    """The LEDs' pulse generator: which driver (`backend`, registered in labkit.hardware.backends) on
    which serial port (required unless the rig is simulated), the frame rate and each LED's limits."""

    backend: str = Field("pulsegen", description="the LED trigger's driver, e.g. pulsegen")
    port: str | None = Field(None, description="serial port, e.g. /dev/ttyUSB1 (ignored while simulated)")
    baudrate: int = 115200
    timeout_s: float = Field(2.0, gt=0)
    fps: float = Field(7500.0, gt=0)
    master: bool = False
    channels: dict[str, LedSpec] = {
        "red": LedSpec(channel=1), "green": LedSpec(channel=2), "blue": LedSpec(channel=3, width_us=30.0)}

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, name: str) -> str:
        return _registered_backend("leds", name)

    @model_validator(mode="after")
    def _limits(self):
        for name, led in self.channels.items():
            if control_characters(name) or not name:
                raise ValueError(f"channels: LED name {name!r} must be a non-empty line without control characters")
            if led.width_us > led.max_width_us:
                raise ValueError(f"channels.{name}: width_us {led.width_us} exceeds max_width_us {led.max_width_us}")
            duty = led.width_us * 1e-6 * self.fps
            if duty > led.max_duty:
                raise ValueError(f"channels.{name}: duty {duty:.3f} (width x fps) exceeds max_duty {led.max_duty}")
        return self


class CameraSpec(RigStrict):
    export_folder: str = "exports"
    mm_per_px: float = Field(0.02, gt=0)
    fps: float = Field(7500.0, gt=0)
    width: int = Field(320, gt=0, le=2**16)
    height: int = Field(256, gt=0, le=2**16)
    color: bool = True
    cfa: str | None = None
    settle_s: float = Field(0.3, ge=0)
    export_timeout_s: float = Field(120.0, gt=0)
    frames: int | None = Field(None, gt=0, le=10_000_000, description="frames in each drop's export, as armed "
                               "on the camera; an export with another count is not taken (default: not checked)")


class SimulationSpec(RigStrict):
    """How the simulated rig behaves (only read when simulated: true)."""

    camera_mode: Literal["render", "fast"] = "render"
    frames: int = Field(110, gt=1, le=100_000)
    pre_trigger_frames: int = Field(50, ge=1)
    fall_height_mm: float = Field(25.0, gt=0)
    faults: dict[str, list[str]] = {}

    @field_validator("faults")
    @classmethod
    def _known_faults(cls, faults: dict[str, list[str]]) -> dict[str, list[str]]:
        for device, names in faults.items():
            if device not in FAULT_DEVICES:
                raise ValueError(f"unknown device {device!r}; faults can be injected into {', '.join(FAULT_DEVICES)}")
            unknown = sorted(set(names) - FAULTS)
            if unknown:
                raise ValueError(f"{device}: unknown fault(s) {unknown}; known: {sorted(FAULTS)}")
        return faults


class RigConfig(RigStrict):
    name: str = "rig"
    simulated: bool = False
    dispenser: DispenserSpec = DispenserSpec()
    leds: LedsSpec = LedsSpec()
    camera: CameraSpec = CameraSpec()
    simulation: SimulationSpec = SimulationSpec()
    base_dir: str = Field(".", description="folder relative paths are taken from (the rig file's folder)")
    liquid: str | dict | None = Field(None, description="the liquid: a preset name of labkit.liquids, or "
                                      "{name, rho, sigma, mu} in SI units (default: water)")
    _source: str | None = PrivateAttr(None)  # the rig file it was read from (load_rig), for messages

    @property
    def source(self) -> str:
        """The rig file this was read from, or 'the rig file' when it was built in memory."""
        return self._source or "the rig file"

    def device_sections(self) -> dict:
        """The sections of the devices with a backend and a port: role -> spec (DispenserSpec, LedsSpec)."""
        return {"dispenser": self.dispenser, "leds": self.leds}

    def missing_ports(self) -> list[str]:
        """The devices of a real rig (not simulated) whose section gives no port; [] when simulated."""
        if self.simulated:
            return []
        return [role for role, spec in self.device_sections().items() if not spec.port]

    @model_validator(mode="after")
    def _frames_agree(self):
        # on the simulated rig (also a real rig file run with --simulate) the simulated camera records
        # camera.frames unless simulation.frames says otherwise; both given must agree
        n = self.camera.frames
        if not self.simulated or n is None or n == self.simulation.frames:
            return self
        if "frames" in self.simulation.model_fields_set:
            raise ValueError(f"camera.frames = {n} but simulation.frames = {self.simulation.frames}: the simulated "
                             "camera would record exports the camera settings refuse; make them equal or drop one")
        self.simulation = SimulationSpec(**{**self.simulation.model_dump(exclude_unset=True), "frames": n})
        return self

    @field_validator("liquid")
    @classmethod
    def _known_liquid(cls, v):
        from .liquids import from_config

        try:
            from_config(v)
        except LabkitError as exc:  # reported with the file's path by format_validation_error
            raise ValueError(str(exc)) from None
        return v


def format_validation_error(exc: ValidationError, source: str, most: int = 5) -> str:
    """One line: 'file: path.in.file: reason' per problem, joined by '; ' (the first `most` of them)."""
    lines = []
    errors = exc.errors()
    for err in errors[:most]:
        path = ""
        for part in err["loc"]:
            path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
        lines.append(f"{source}: {path or '(top level)'}: {' '.join(str(err['msg']).split())}")
    if len(errors) > most:
        lines.append(f"and {len(errors) - most} more problem(s)")
    return "; ".join(lines)


def load_yaml(path: str | Path) -> dict:
    """The top-level mapping of a YAML file (UTF-8, a regular file of at most MAX_YAML_BYTES)."""
    path = Path(path)
    raw = read_regular_file(path, MAX_YAML_BYTES, "YAML file", ConfigError)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r})") from None
    try:
        data = yaml.load(text, Loader=_YAML_LOADER) or {}  # noqa: S506 - a safe loader
    except yaml.YAMLError as exc:
        # PyYAML's message spans lines and names the text "<unicode string>"; the CLI prints one line
        first = " ".join(str(exc).replace('in "<unicode string>", ', "at ").split())
        raise ConfigError(f"{path}: not valid YAML ({first})") from None
    except RecursionError:
        raise ConfigError(f"{path}: YAML nested too deeply to be a labkit file") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_rig(path: str | Path, simulate: bool = False) -> RigConfig:
    """Read and validate a rig file; `simulate` forces `simulated: true`."""
    data = load_yaml(path)
    data.setdefault("base_dir", str(Path(path).resolve().parent))
    if simulate:
        data["simulated"] = True
    try:
        cfg = RigConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path))) from None
    cfg._source = str(path)
    return cfg
