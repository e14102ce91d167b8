"""Protocol YAML schema: what a run does, validated before anything moves.

    name: PDMS orientation campaign
    steps:
      - prompt: {message: "Fill the syringe with degassed water"}
      - prime: {volume_ul: 10}
      - crosstalk: {frames: 5}                       # each LED alone, then all on
      - drop_series: {drops: 5, substrate: SiOx, alpha_deg: 0}
      - campaign: {substrates: [PLA, PDMS], alphas_deg: [0, 45, 90], repetitions: 2, drops: 3, repeat_bad: 1}

`repeat_bad: N` (drop_series, campaign; default 0): a drop that fails a check of
labkit.protocol.judge is recorded again, up to N times; every recording is kept, the bad ones
labelled with their reason.

Each step is a mapping with exactly one key. An error names its place, e.g.
`protocols/x.yaml: steps[3].drop_series.drops: Input should be greater than 0`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, Field, ValidationError, model_validator

from ..config import Strict, format_validation_error, load_yaml
from ..errors import ConfigError
from ..paths import control_characters

#: Most units (prompts, primes, recordings, drops) one protocol may expand into. The syringe limit
#: of the rig stops real protocols far earlier; this one refuses a typo such as `drops: 10000000`
#: before any unit is built.
MAX_UNITS = 10_000


def _no_control(text: str) -> str:
    bad = control_characters(text, allow="\t\n")
    if bad:
        raise ValueError(f"contains control character(s) {', '.join(bad)}")
    return text


#: Text shown to the operator or stored in the session: no NUL, ESC or other control characters.
Text = Annotated[str, Field(max_length=2000), AfterValidator(_no_control)]


def _one_line(text: str) -> str:
    bad = control_characters(text)
    if bad:
        raise ValueError(f"must be one line without control characters, has {', '.join(bad)}")
    return text


#: A name (protocol, substrate, LED): one line without control characters.
Name = Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_one_line)]


class LedSetting(Strict):
    width_us: float | None = Field(None, gt=0)
    delay_us: float | None = None
    enabled: bool = True


class Prompt(Strict):
    message: Text


class Prime(Strict):
    volume_ul: float = Field(10.0, gt=0)
    rate_ul_s: float = Field(5.0, gt=0)


class Crosstalk(Strict):
    frames: int = Field(5, gt=0, le=100_000)
    lights: list[Name] = Field(["red", "green", "blue"], max_length=64)


#: most repeats of one bad drop (repeat_bad)
MAX_REPEAT_BAD = 100


class DropSeries(Strict):
    drops: int = Field(gt=0, le=MAX_UNITS)
    substrate: Name = "SiOx"
    alpha_deg: float = Field(0.0, ge=0, le=180)
    leds: dict[Name, LedSetting] = {}
    wait_export: bool = True
    pause_s: float = Field(0.0, ge=0, le=86_400, description="wait between drops (surface drying, camera download)")
    repeat_bad: int = Field(0, ge=0, le=MAX_REPEAT_BAD, description="repeat a drop that fails a check up to N times")

    @model_validator(mode="after")
    def _judged(self):
        if self.repeat_bad and not self.wait_export:
            raise ValueError("repeat_bad needs wait_export: true (a drop is judged once its export is registered)")
        return self


class Campaign(Strict):
    substrates: list[Name] = Field(min_length=1, max_length=MAX_UNITS)
    alphas_deg: list[Annotated[float, Field(ge=0, le=180)]] = Field([0.0, 45.0, 90.0], min_length=1,
                                                                     max_length=MAX_UNITS)
    repetitions: int = Field(1, gt=0, le=MAX_UNITS)
    drops: int = Field(1, gt=0, le=MAX_UNITS)
    leds: dict[Name, LedSetting] = {}
    prompt_mount: bool = True
    repeat_bad: int = Field(0, ge=0, le=MAX_REPEAT_BAD, description="repeat a drop that fails a check up to N times")


class Step(Strict):
    prompt: Prompt | None = None
    prime: Prime | None = None
    crosstalk: Crosstalk | None = None
    drop_series: DropSeries | None = None
    campaign: Campaign | None = None

    @model_validator(mode="after")
    def _one(self):
        given = [k for k in ("prompt", "prime", "crosstalk", "drop_series", "campaign") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"each step needs exactly one of prompt, prime, crosstalk, drop_series, campaign "
                             f"(got {', '.join(given) or 'none'})")
        return self

    @property
    def kind(self) -> str:
        return next(k for k in ("prompt", "prime", "crosstalk", "drop_series", "campaign") if getattr(self, k))


def step_units(step: Step) -> int:
    """How many units `step` expands into (see labkit.protocol.runner.expand), counted without building them."""
    if step.crosstalk:
        return len(step.crosstalk.lights) + 1
    if step.drop_series:
        return step.drop_series.drops
    if step.campaign:
        c = step.campaign
        per_angle = c.repetitions * c.drops + (1 if c.prompt_mount else 0)
        return len(c.substrates) * len(c.alphas_deg) * per_angle
    return 1


class Protocol(Strict):
    name: Name = "protocol"
    steps: list[Step] = Field(min_length=1, max_length=MAX_UNITS)

    @model_validator(mode="after")
    def _bounded(self):
        n = self.unit_count()
        if n > MAX_UNITS:
            raise ValueError(f"the protocol expands into {n} units, more than the {MAX_UNITS} one run may have; "
                             "split it into several protocols")
        return self

    def unit_count(self) -> int:
        """Units the protocol expands into, counted without building them."""
        return sum(step_units(s) for s in self.steps)


def load_protocol(path: str | Path) -> Protocol:
    data = load_yaml(path)
    try:
        return Protocol.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path))) from None
