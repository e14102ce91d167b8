"""Evaluation against a ground truth: an explicit step, never taken from files beside an export.

    truth = load_truth_file("drop.truth.json")          # validated; TruthError names what is wrong
    ev = FrameEvaluator(truth, n_frames=len(rec), fps=rec.header.fps)
    ev.true_volume_mm3(i), ev.iou(i, field_result, view), ev.iou_of_mesh(i, mesh, view)

A truth file (written by labkit's simulated camera as NAME.truth.json, or by any program that
follows the schema) holds, per stored frame, the true volume, and optionally the parameters of
the exact shape sequence (labkit.synth.impact.ImpactSequence) for 3D-IoU:

    {"format": "labkit-truth", "format_version": 1,
     "sequence": {"D0_mm", "U0_m_s", "case", "alpha_deg", "liquid": {name, rho, sigma, mu},
                  "oscillation", "phase"},            # optional: without it, volumes only
     "camera": {...},                                  # optional, informative
     "frames": [{"index": 0, "t_s": -0.0066, "volume_mm3": 5.57, "in_view": false}, ...]}

`index` is the frame's place in the export (0 = first stored frame), as in a run's rows.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import LabkitError

TRUTH_FORMAT = "labkit-truth"
TRUTH_VERSION = 1
MAX_TRUTH_BYTES = 64 * 1024 * 1024


class TruthError(LabkitError):
    """A truth file that cannot be read, does not follow the schema, or belongs to another recording."""


class _Liquid(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = "water"
    rho: float = Field(gt=0)
    sigma: float = Field(gt=0)
    mu: float = Field(gt=0)


class TruthSequence(BaseModel):
    """The parameters of a labkit.synth.impact.ImpactSequence (the shape at every time)."""

    model_config = ConfigDict(extra="forbid")
    D0_mm: float = Field(gt=0)
    U0_m_s: float = Field(ge=0)
    case: str
    alpha_deg: float
    liquid: _Liquid
    oscillation: float
    phase: float


class TruthFrame(BaseModel):
    model_config = ConfigDict(extra="forbid")
    index: int = Field(ge=0)
    t_s: float
    volume_mm3: float = Field(gt=0)
    in_view: bool = True


class TruthFile(BaseModel):
    """A ground truth for one recording (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")
    format: Literal["labkit-truth"] = TRUTH_FORMAT
    format_version: int = TRUTH_VERSION
    sequence: TruthSequence | None = None
    camera: dict | None = None
    frames: list[TruthFrame] = Field(min_length=1)


def parse_truth(data: dict, where: str = "truth") -> TruthFile:
    """A TruthFile from parsed JSON; TruthError naming the first wrong field otherwise."""
    if not isinstance(data, dict):
        raise TruthError(f"{where}: expected a JSON object with 'frames' (a labkit truth file)")
    try:
        truth = TruthFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        raise TruthError(f"{where}: not a labkit truth file: {loc}: {err['msg']}") from None
    if truth.format_version > TRUTH_VERSION:
        raise TruthError(f"{where}: truth format_version {truth.format_version} is newer than this labkit "
                         f"reads ({TRUTH_VERSION})")
    if truth.sequence is not None:
        from ..synth.impact import SUBSTRATES

        if truth.sequence.case not in SUBSTRATES:
            raise TruthError(f"{where}: sequence.case {truth.sequence.case!r}: not a labkit substrate case "
                             f"({', '.join(sorted(SUBSTRATES))})")
    seen = [f.index for f in truth.frames]
    if len(set(seen)) != len(seen):
        raise TruthError(f"{where}: frames: an index appears twice")
    return truth


def load_truth_file(path: str | Path) -> TruthFile:
    """Read and validate a truth file (JSON, at most 64 MB)."""
    from ..paths import read_regular_file

    p = Path(path)
    raw = read_regular_file(p, MAX_TRUTH_BYTES, "truth file", TruthError)
    try:
        data = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise TruthError(f"{p}: not JSON ({exc})") from None
    return parse_truth(data, str(p))


class FrameEvaluator:
    """Ground truth of one recording, frame by frame; checks that it belongs to the recording.

    `times_s`: (n,) the export's frame times (s); a truth frame whose t_s differs from its frame's
    by more than half a frame period is refused (the truth of another recording).
    """

    def __init__(self, truth: TruthFile, times_s: np.ndarray, where: str = "truth"):
        self.truth = truth
        self.frames = {f.index: f for f in truth.frames}
        times = np.asarray(times_s, float)
        period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
        for f in truth.frames:
            if f.index >= len(times):
                raise TruthError(f"{where}: frame {f.index} is beyond the recording's {len(times)} frames: "
                                 "this truth belongs to another recording")
            if abs(times[f.index] - f.t_s) > 0.5 * abs(period):
                raise TruthError(f"{where}: frame {f.index} is at t = {f.t_s * 1e3:.4f} ms in the truth and "
                                 f"{times[f.index] * 1e3:.4f} ms in the recording: this truth belongs to another "
                                 "recording")
        self._seq = None
        if truth.sequence is not None:
            from ..synth.impact import SUBSTRATES, ImpactSequence
            from ..liquids import Liquid

            q = truth.sequence
            self._seq = ImpactSequence(D0_mm=q.D0_mm, U0_m_s=q.U0_m_s, liquid=Liquid(**q.liquid.model_dump()),
                                       substrate=SUBSTRATES[q.case], alpha_deg=q.alpha_deg,
                                       oscillation=q.oscillation, phase=q.phase)

    @property
    def has_shapes(self) -> bool:
        return self._seq is not None

    def true_volume_mm3(self, index: int) -> float:
        f = self.frames.get(int(index))
        return float(f.volume_mm3) if f is not None else float("nan")

    def contains(self, index: int) -> Callable[[np.ndarray], np.ndarray] | None:
        """Inside test (k, 3) mm -> (k,) bool of the true shape at frame `index` (None: no shapes)."""
        f = self.frames.get(int(index))
        if self._seq is None or f is None:
            return None
        return self._seq.shape_at(f.t_s).contains

    def iou(self, index: int, field_result, view) -> float:
        """3D-IoU of a reconstruction's occupancy grid with the truth (NaN: no shape for the frame)."""
        from .infer import occupancy_iou

        inside = self.contains(index)
        return occupancy_iou(field_result, view, inside) if inside is not None else float("nan")

    def iou_of_mesh(self, index: int, mesh, view, samples: int = 64) -> float:
        """3D-IoU of a closed mesh (mm) with the truth at `samples`^3 voxel centres of the view."""
        inside = self.contains(index)
        if inside is None:
            return float("nan")
        ax = (np.arange(samples) + 0.5) / samples * 2.0 - 1.0
        I, J, K = np.meshgrid(ax, ax, ax, indexing="ij")
        pts = view.denormalise(np.stack([I.ravel(), J.ravel(), K.ravel()], 1))
        gt = inside(pts)
        pr = mesh.contains(pts) if len(mesh.faces) else np.zeros(len(pts), bool)
        union = (gt | pr).sum()
        return float((gt & pr).sum() / union) if union else 1.0
