"""Strict JSON for everything labkit prints or stores: NaN and infinities become null.

Python's `json` writes NaN/Infinity, which is not JSON (RFC 8259) and breaks `jq`, browsers and
most other parsers. Every `--json` printer and every JSON attribute in a session file goes
through `dumps`, which first maps the value with `jsonable`:

    float NaN / +-inf      -> None (null)
    numpy scalars, arrays  -> Python numbers, nested lists
    Path, datetime, bytes  -> str (ISO 8601 for datetimes)
    dataclasses            -> dicts
    anything else          -> str(value)
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
from pathlib import PurePath
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """A copy of `value` made of dict/list/str/int/float/bool/None only, with no NaN or inf."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, (_dt.datetime, _dt.date, _dt.time)):
        return value.isoformat()
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    return str(value)


def dumps(value: Any, indent: int | None = None) -> str:
    """Strict JSON text of `value` (see the module docstring); never contains NaN/Infinity."""
    return json.dumps(jsonable(value), indent=indent, allow_nan=False)
