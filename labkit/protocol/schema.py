"""Protocol YAML schema: what a run does, validated before anything moves.

    name: PDMS orientation campaign
    steps:
      - prompt: {message: "Fill the syringe with degassed water"}
      - prime: {volume_ul: 10}
      - crosstalk: {frames: 5}                       # each LED alone, then all on
      - drop_series: {drops: 5, substrate: SiOx, alpha_deg: 0}
      - campaign: {substrates: [PLA, PDMS], alphas_deg: [0, 45, 90], repetitions: 2, drops: 3}

Each step is a mapping with exactly one key. An error names its place, e.g.
`protocols/x.yaml: steps[3].drop_series.drops: Input should be greater than 0`.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, ValidationError, model_validator

from ..config import Strict, format_validation_error, load_yaml
from ..errors import ConfigError

class LedSetting(Strict):
    width_us: float | None = Field(None, gt=0)
    delay_us: float | None = None
    enabled: bool = True


class Prompt(Strict):
    message: str


class Prime(Strict):
    volume_ul: float = Field(10.0, gt=0)
    rate_ul_s: float = Field(5.0, gt=0)


class Crosstalk(Strict):
    frames: int = Field(5, gt=0)
    lights: list[str] = ["red", "green", "blue"]


class DropSeries(Strict):
    drops: int = Field(gt=0)
    substrate: str = "SiOx"
    alpha_deg: float = Field(0.0, ge=0, le=180)
    leds: dict[str, LedSetting] = {}
    wait_export: bool = True
    pause_s: float = Field(0.0, ge=0, description="wait between drops (surface drying, camera download)")


class Campaign(Strict):
    substrates: list[str] = Field(min_length=1)
    alphas_deg: list[float] = [0.0, 45.0, 90.0]
    repetitions: int = Field(1, gt=0)
    drops: int = Field(1, gt=0)
    leds: dict[str, LedSetting] = {}
    prompt_mount: bool = True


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


class Protocol(Strict):
    name: str = "protocol"
    steps: list[Step] = Field(min_length=1)


def load_protocol(path: str | Path) -> Protocol:
    data = load_yaml(path)
    try:
        return Protocol.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path))) from None
