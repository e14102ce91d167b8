"""Checking a PIFu model file before anything uses it.

`validate_model_file(path)` reads a file written by `labkit.recon.train.save_model` and refuses,
with one ModelError line naming what is wrong, anything that is not such a file: a path that is
not a regular file (a FIFO, device or folder is refused from its stat, before it is opened, so it
cannot block), a file over `MAX_MODEL_BYTES`, a file that is not a complete torch archive, an
archive member whose CRC-32 does not match (a changed byte anywhere in the file), a file that
does not load with `weights_only=True` (tensors and plain containers only: no pickled code
runs), a `format_version` newer than `FORMAT_VERSION`, a missing or ill-typed required field, a
config that does not build a network or asks for input channels its variant does not give,
state-dict tensors whose names or shapes differ from the network the config builds, and any NaN
or infinite tensor value (named). What passes is returned as a `ModelFile` with the network
built (on the CPU, weights loaded strictly).

What it cannot tell: a file written whole by torch.save (fresh checksums) with wrong but finite
weights passes, and reconstructs wrong shapes without any error. The SHA-256 of the bytes read
is kept, so a run records exactly which file made it."""

from __future__ import annotations

import hashlib
import io
import math
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from ..errors import ModelError
from ..paths import read_regular_file
from . import families
from .data import View
from .model import PIFu, PIFuConfig
from .preprocess import E_INPUTS, channel_names

#: the `format` string of a labkit PIFu model file
FORMAT = "labkit-pifu"
#: the newest `format_version` this labkit reads
FORMAT_VERSION = 1
#: a model file larger than this (bytes) is refused unread; the full-size PIFu is ~62 MB
MAX_MODEL_BYTES = 512 * 1024 * 1024
#: fields every model file has (what inference reads); train-turn also reads TRAINING_FIELDS
REQUIRED_FIELDS = ("format_version", "config", "state_dict", "view", "variant", "preprocess")
TRAINING_FIELDS = ("train_config", "dataset_config")
VARIANTS = families.codes()  # the registered model families (labkit.recon.families)
#: bounds on the config's integers, so that a hostile config cannot make building the network
#: (even without memory, on the meta device) take unbounded time or recursion
_INT_MAX = 1 << 16
_DEPTH_MAX = {"stacks": 32, "hg_depth": 16}
_MLP_MAX_LAYERS = 64


@dataclass
class ModelFile:
    """A model file that passed every check: its contents, the network built from them."""

    path: Path
    data: dict  # everything the file holds, state_dict included
    config: PIFuConfig
    net: PIFu  # on the CPU, weights loaded (strict), in eval mode
    view: View
    variant: str
    sha256: str  # hex SHA-256 of the bytes read

    @property
    def meta(self) -> dict:
        """The file's fields without the state dict."""
        return {k: v for k, v in self.data.items() if k != "state_dict"}


def _fail(path: Path, msg: str) -> ModelError:
    return ModelError(f"{path}: {msg}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _load(path: Path, limit_bytes: int) -> tuple[dict, str]:
    raw = read_regular_file(path, limit_bytes, "model file", ModelError)
    sha = hashlib.sha256(raw).hexdigest()
    buf = io.BytesIO(raw)
    # torch.save writes a zip archive; anything else (random bytes, a cut-off copy, the pre-1.6
    # format) is refused before torch parses it. Stored sizes bound what loading allocates.
    try:
        with zipfile.ZipFile(buf) as z:
            stored = sum(i.file_size for i in z.infolist())
            if stored > limit_bytes:
                raise _fail(path, f"its archive unpacks to {stored} bytes, more than the {limit_bytes} a model "
                            "file may hold")
            # every member's CRC-32 (torch.save writes them; torch.load does not check them): a
            # changed byte anywhere in the weights is found here, not in wrong shapes later
            bad = z.testzip()
    except ModelError:
        raise
    except Exception:  # zipfile raises BadZipFile, OSError, ValueError, EOFError, zlib errors...
        raise _fail(path, "cannot be read as a model: not a complete torch archive (truncated, or not a model file)") from None
    if bad is not None:
        raise _fail(path, f"archive member {bad!r} fails its CRC-32 check (the file is corrupt)")
    buf.seek(0)
    try:
        # weights_only: tensors and plain containers only, so a crafted file cannot run code on load
        obj = torch.load(buf, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise _fail(path, "cannot be read as a labkit model (only tensors and plain data are loaded, never "
                    f"pickled code): {_first_line(exc)}") from None
    return obj, sha


def _check_config(path: Path, d) -> PIFuConfig:
    if not isinstance(d, dict):
        raise _fail(path, f"config is a {type(d).__name__}, expected a mapping of network settings")
    known = {f.name: f for f in fields(PIFuConfig)}
    unknown = sorted(str(k) for k in d if k not in known)
    if unknown:
        raise _fail(path, f"config has unknown fields {unknown} (a newer labkit's model?)")
    for name, value in d.items():
        f = known[name]
        default = f.default_factory() if callable(f.default_factory) else f.default
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = _is_int(value) and 0 <= value <= _DEPTH_MAX.get(name, _INT_MAX)
        elif isinstance(default, float):
            ok = _is_number(value)
        elif isinstance(default, str):
            ok = isinstance(value, str)
        else:  # lists of channel counts or indices; turn_channels may be None
            ok = (value is None and default is None) or (
                isinstance(value, list) and 0 < len(value) <= _MLP_MAX_LAYERS
                and all(_is_int(v) and 0 <= v <= _INT_MAX for v in value))
        if not ok:
            raise _fail(path, f"config field {name!r} is {value!r}, not a valid {f.type}")
    return PIFuConfig.from_dict(d)


def _check_view(path: Path, v) -> View:
    if not isinstance(v, dict):
        raise _fail(path, f"view is a {type(v).__name__}, expected fov_mm, z_bottom_mm and size_px")
    for k in ("fov_mm", "z_bottom_mm", "size_px"):
        if k not in v:
            raise _fail(path, f"view has no {k!r}")
        if not _is_number(v[k]):
            raise _fail(path, f"view {k} is {v[k]!r}, expected a finite number")
    if v["fov_mm"] <= 0:
        raise _fail(path, f"view fov_mm is {v['fov_mm']}, expected > 0 mm")
    if not _is_int(v["size_px"]) or not 8 <= v["size_px"] <= 4096:
        raise _fail(path, f"view size_px is {v['size_px']!r}, expected a whole number of pixels from 8 to 4096")
    return View(float(v["fov_mm"]), float(v["z_bottom_mm"]), int(v["size_px"]))


def _check_preprocess(path: Path, pre, variant: str) -> str:
    """Checks the preprocessing record; returns its e_input (what the E channels hold)."""
    if not isinstance(pre, dict):
        raise _fail(path, f"preprocess is a {type(pre).__name__}, expected a mapping")
    T = pre.get("crosstalk")
    if T is None:
        raise _fail(path, "preprocess has no 'crosstalk' (the sensor matrix the model was trained with)")
    if not (isinstance(T, list) and len(T) == 3 and all(isinstance(r, list) and len(r) == 3 for r in T)
            and all(_is_number(x) for r in T for x in r)):
        raise _fail(path, f"preprocess crosstalk is {T!r}, expected a 3x3 matrix of finite numbers")
    try:
        cond = float(torch.linalg.cond(torch.tensor(T, dtype=torch.float64)))
    except RuntimeError:
        cond = math.inf
    if not math.isfinite(cond) or cond > 1e6:
        raise _fail(path, "preprocess crosstalk is singular (cannot be inverted to unmix the lights)")
    for k in ("dark_counts", "gain", "bits", "glare_gain"):
        if k in pre and not _is_number(pre[k]):
            raise _fail(path, f"preprocess {k} is {pre[k]!r}, expected a finite number")
    if "glare_gain" in pre and pre["glare_gain"] <= 0:
        raise _fail(path, f"preprocess glare_gain is {pre['glare_gain']}, expected > 0")
    if "glare_dilate_px" in pre and not (_is_int(pre["glare_dilate_px"]) and 0 <= pre["glare_dilate_px"] <= 64):
        raise _fail(path, f"preprocess glare_dilate_px is {pre['glare_dilate_px']!r}, expected 0 to 64 pixels")
    e_input = pre.get("e_input", "backlight")
    if e_input not in E_INPUTS:
        raise _fail(path, f"preprocess e_input is {e_input!r}, expected one of {', '.join(E_INPUTS)}")
    if variant == "E" and ("glare_gain" in pre or "glare_dilate_px" in pre):
        raise _fail(path, "preprocess has glare options, which are for variant C only")
    return e_input


def _check_state_dict(path: Path, sd, cfg: PIFuConfig) -> None:
    if not isinstance(sd, dict) or not sd:
        raise _fail(path, "state_dict is not a non-empty mapping of tensor names to tensors")
    try:
        # the meta device gives every tensor's shape without allocating any memory
        with torch.device("meta"):
            want = PIFu(cfg).state_dict()
    except Exception as exc:
        raise _fail(path, f"its config does not build a network: {_first_line(exc)}") from None
    missing = [k for k in want if k not in sd]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise _fail(path, f"state_dict has no tensor {missing[0]!r}{more} (the config's network needs it)")
    extra = [str(k) for k in sd if k not in want]
    if extra:
        more = f" and {len(extra) - 1} more" if len(extra) > 1 else ""
        raise _fail(path, f"state_dict has tensor {extra[0]!r}{more}, which the config's network does not have")
    for k, w in want.items():
        t = sd[k]
        if not isinstance(t, torch.Tensor) or t.layout != torch.strided:
            raise _fail(path, f"state_dict {k!r} is a {type(t).__name__}, expected a dense tensor")
        if tuple(t.shape) != tuple(w.shape):
            raise _fail(path, f"state_dict tensor {k!r} has shape {tuple(t.shape)}, but the config builds "
                        f"{tuple(w.shape)}")
        if w.is_floating_point() and not t.is_floating_point():
            raise _fail(path, f"state_dict tensor {k!r} is {t.dtype}, expected floating point")
        if t.is_floating_point():
            finite = torch.isfinite(t)
            if not bool(finite.all()):
                n_nan = int(torch.isnan(t).sum())
                n_inf = int((~finite).sum()) - n_nan
                what = ", ".join(s for s in (f"{n_nan} NaN" if n_nan else "", f"{n_inf} infinite" if n_inf else "") if s)
                raise _fail(path, f"state_dict tensor {k!r} holds {what} value(s) of {t.numel()} (corrupt weights)")


def _check_training(path: Path, obj: dict) -> None:
    for k in TRAINING_FIELDS:
        if not isinstance(obj.get(k), dict):
            raise _fail(path, f"has no {k} record (what it was trained on), which refitting needs")
    grid = obj["dataset_config"].get("grid")
    if not (_is_int(grid) and grid > 0):
        raise _fail(path, f"dataset_config grid is {grid!r}, expected a whole number of cells")
    axis = obj["train_config"].get("turn_min_axis", 0.02)
    if not _is_number(axis):
        raise _fail(path, f"train_config turn_min_axis is {axis!r}, expected a finite number")


def validate_model_file(path: str | Path, limit_bytes: int = MAX_MODEL_BYTES, training: bool = False) -> ModelFile:
    """Read and check a labkit PIFu model file (module docstring); a ModelError names the first fault.

    `limit_bytes`: the largest file accepted; `training`: also require the training records
    (`train_config`, `dataset_config` with its grid) that `labkit train-turn` reads.
    """
    path = Path(path)
    obj, sha = _load(path, limit_bytes)
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise _fail(path, "not a labkit PIFu model file")
    for k in REQUIRED_FIELDS:
        if k not in obj:
            raise _fail(path, f"model file has no {k!r} field")
    ver = obj["format_version"]
    if not _is_int(ver) or ver < 1:
        raise _fail(path, f"format_version is {ver!r}, expected a whole number from 1")
    if ver > FORMAT_VERSION:
        raise _fail(path, f"format_version {ver} is newer than this labkit reads ({FORMAT_VERSION}); "
                    "update labkit to use this model")
    variant = obj["variant"]
    if variant not in families.codes():
        raise _fail(path, f"variant is {variant!r}, expected a model family's code "
                    f"({', '.join(f'{c} ({f.name})' for c, f in families.families().items())})")
    cfg = _check_config(path, obj["config"])
    if cfg.variant != variant:
        raise _fail(path, f"variant is {variant!r} but its config says {cfg.variant!r}")
    view = _check_view(path, obj["view"])
    e_input = _check_preprocess(path, obj["preprocess"], variant)
    n_in = len(channel_names(variant, e_input))
    if cfg.in_channels != n_in:
        raise _fail(path, f"config in_channels is {cfg.in_channels}, but a variant {variant} model"
                    + (f" with e_input {e_input!r}" if variant == "E" else "") + f" is given {n_in}")
    if cfg.turn_channels is not None and any(c >= n_in for c in cfg.turn_channels):
        raise _fail(path, f"config turn_channels {cfg.turn_channels} name channels beyond the {n_in} inputs")
    _check_state_dict(path, obj["state_dict"], cfg)
    if training:
        _check_training(path, obj)
    try:
        net = PIFu(cfg)
        net.load_state_dict(obj["state_dict"], strict=True)
    except Exception as exc:
        raise _fail(path, f"the network in this model file does not match its config: {_first_line(exc)}") from None
    net.eval()
    return ModelFile(path, obj, cfg, net, view, variant, sha)
