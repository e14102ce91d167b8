"""Reconstruction runs in a session: a run is its settings, and one writer stores every run.

    spec = RunSpec.build(model, options, calibration, relpath=session.relpath)
    writer = RunWriter(session, rec_id, spec, frames_requested=(0, n))
    done = writer.begin()                    # frames already stored whole (skipped on resume)
    writer.describe(prep.describe())         # the sequence's set-up, geometry and measurement
    writer.store(frame_results)              # one transaction per call: each frame whole
    writer.add(frame_result)                 # or: buffered, one transaction per COMMIT_EVERY_S
    summary = writer.finish()                # flushes what is buffered; the summary from the rows

A `RunSpec` holds everything that changes what a frame gives: the model file's digest, variant
and training view, the reconstruction options (resolution, carving, view rule, substrate kind and
line, liquid, dark level, gain, coarse grid), the pixel scale and crosstalk in force, and the
version of labkit's reconstruction code. Its digest names the run
(`VARIANT_MODELSHA10_rRES_DIGEST8`), so resuming with other settings never adds frames to a run
made with different ones: it starts a new run, and `RunWriter.notes` names the settings in which
it differs from the recording's other runs. Where each value came from (scale source, crosstalk
source, dark source, the model's path) is stored beside it but does not name the run.

A commit costs about 25 ms however few frames it holds (an append per column and per section,
the journal, three fsyncs) and about 1.5 ms more per frame (benchmarks/bench_store.py), so
`labkit reconstruct` buffers frames with `RunWriter.add` and commits them together once
`COMMIT_EVERY_S` seconds have passed since the last commit: the fixed part of the store's share
stays about 25 ms / COMMIT_EVERY_S however fast a frame is, and a kill -9 costs at most that long
of recomputation on resume (what was committed is never lost; a frame is stored whole or not at
all). `labkit reprocess` commits each finished task's frames together.

`labkit reconstruct` and `labkit reprocess` both store through `RunWriter`: for the same spec they
write the same rows, attributes and summary (timing aside). The summary is computed from the
stored rows by `summarize_run` alone, so an interrupted run's summary is as honest as a whole one.

Run group attributes (JSON where structured): spec, spec_digest, variant, resolution,
model_sha256, model_path, labkit_version, frames_requested [A, B), setup, view, model_view,
geometry, V_GT_mm3 (when the drop was measured), summary, and the sources (mm_per_px_source,
crosstalk_source, dark_source).

Each frame's row also holds the quantities of its reconstructed surface
(labkit.analysis.surface.FRAME_QUANTITIES: footprint, spreading ratios over D0, apex height,
contact angles around the contact line, detached / break-up flags), computed from the frame's
mesh file when the writer stores it; its contours group holds the footprint and the contact angle
per azimuth. The summary's "surface" holds the per-recording quantities
(labkit.analysis.surface.RECORDING_QUANTITIES) on the time axis of labkit.plotting, and
"surface_quantities" their units and descriptions.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from .. import __version__, jsonutil
from ..errors import SessionError
from ..io.session import Session

RUNS = "reconstruction"


def default_variant(rec) -> str:
    """The model family (code) a recording is reconstructed with when none is named
    (labkit.recon.families.default_for): the silhouette E for a mono recording, the glare-points
    C for a colour one."""
    from ..recon import families
    from ..recon.levels import is_mono

    return families.default_for(not is_mono(rec))


def _canonical(value: Any) -> Any:
    """`value` with floats rounded to 9 significant digits (digest stable across float noise)."""
    if isinstance(value, float):
        return float(f"{value:.9g}") if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return _canonical(value.tolist())
    if isinstance(value, np.generic):
        return _canonical(value.item())
    return value


@dataclass(frozen=True)
class RunSpec:
    """Everything that changes a run's results (see the module docstring); `sources` does not."""

    variant: str
    model_sha256: str
    model_view: dict                     # the model's training view (View.to_dict)
    options: dict                        # ReconOptions.to_dict() without mesh_format
    mm_per_px: float                     # mm per camera pixel
    crosstalk: list | None               # (3, 3) unmixing matrix, None for a mono recording
    code_version: int                    # labkit.recon.pipeline.RECON_CODE_VERSION
    sources: dict = field(default_factory=dict, compare=False)  # where each value came from

    @classmethod
    def build(cls, model, options, calibration, mono: bool, dark_source: str = "",
              relpath: Callable | None = None) -> "RunSpec":
        """The spec of reconstructing with `model` (LoadedModel), `options` (ReconOptions, with the
        dark level already resolved) and `calibration` (analysis.session_ops.Calibration)."""
        from ..recon.pipeline import RECON_CODE_VERSION, model_reference

        opts = options.to_dict()
        opts.pop("mesh_format", None)
        ct = None if mono else np.asarray(calibration.crosstalk, float).tolist()
        return cls(model.variant, model.sha256, model.view.to_dict(), _canonical(opts),
                   float(calibration.mm_per_px), _canonical(ct), RECON_CODE_VERSION,
                   {"mm_per_px_source": calibration.scale_source,
                    "crosstalk_source": "none needed (mono)" if mono else calibration.crosstalk_source,
                    "dark_source": dark_source, "model_path": model_reference(model.path, relpath)})

    def identity(self) -> dict:
        """The fields that name the run (everything but `sources`), canonical."""
        return _canonical({"variant": self.variant, "model_sha256": self.model_sha256,
                           "model_view": self.model_view, "options": self.options, "mm_per_px": self.mm_per_px,
                           "crosstalk": self.crosstalk, "code_version": self.code_version})

    @property
    def digest(self) -> str:
        """SHA-256 of the canonical identity, hex."""
        return hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).hexdigest()

    @property
    def resolution(self) -> int:
        return int(self.options["resolution"])

    @property
    def name(self) -> str:
        """The run's group name: VARIANT_MODELSHA10_rRES_DIGEST8."""
        return f"{self.variant}_{self.model_sha256[:10]}_r{self.resolution}_{self.digest[:8]}"

    def to_dict(self) -> dict:
        return {**self.identity(), "sources": dict(self.sources)}

    @classmethod
    def from_dict(cls, d: dict) -> "RunSpec":
        return cls(d["variant"], d["model_sha256"], d["model_view"], d["options"], d["mm_per_px"],
                   d.get("crosstalk"), d["code_version"], d.get("sources", {}))


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The settings in which two spec identities differ, as 'name: A -> B' lines (flattened keys)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        name = f"{prefix}{k}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out += differences(va, vb, name + ".")
        elif va != vb:
            out.append(f"{name}: {_short(vb)} -> {_short(va)}")
    return out


def _short(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."


def frame_row(fr, surface_row: dict | None = None) -> dict[str, Any]:
    """One FrameResult as the row stored in a run (units in the names; reason as text), with its
    surface quantities `surface_row` (labkit.analysis.surface; None: not known, NaN / 0 / False)."""
    from .surface import FRAME_QUANTITIES, empty_row

    surf = {**empty_row(), **(surface_row or {})}
    return {"frame": int(fr.index), "t_s": float(fr.t_s), "ok": bool(fr.ok), "reason": str(fr.reason),
            "volume_mm3": float(fr.volume_mm3), "area_mm2": float(fr.area_mm2), "iou": float(fr.iou),
            "true_volume_mm3": float(fr.true_volume_mm3), "queries": int(fr.queries), "seconds": float(fr.seconds),
            "checks": int(fr.checks),
            **{k: float(fr.checks_values.get(k, float("nan"))) for k in ("reproj_iou", "depth_ratio", "volume_ratio")},
            **{k: (bool(surf[k]) if k == "detached" else int(surf[k]) if k in ("components", "airborne")
                   else float(surf[k])) for k in FRAME_QUANTITIES}}


def groove_azimuth(session: Session, rec_id: str) -> float | None:
    """The grooves' azimuth alpha (deg from the camera axis) of a recording on a grooved substrate:
    its metadata's alpha_deg, None when unknown or when its substrate is known to be flat."""
    from ..synth.impact import SUBSTRATES

    try:
        rec = session.recording(rec_id)
    except SessionError:
        return None
    sub = SUBSTRATES.get(str(rec.get("substrate", "")))
    if sub is not None and not sub.grooved:
        return None
    return rec.get("alpha_deg")


def load_mesh(path: str):
    """A frame's mesh file (ply, stl, obj, glb) as one trimesh, vertices as written."""
    import trimesh

    return trimesh.load(path, force="mesh", process=False)


def runs_of(session: Session, rec_id: str) -> list[str]:
    """The reconstruction runs stored for a recording, sorted by name."""
    with session.read() as f:
        g = f.get(f"{RUNS}/{rec_id}")
        return sorted(k for k in g if not k.endswith("_contours")) if g is not None else []


def stored_spec(session: Session, rec_id: str, run: str) -> dict | None:
    """The spec dict a run was stored with (None for runs written before runs had specs)."""
    _, attrs = session.read_group(f"{RUNS}/{rec_id}/{run}")
    spec = attrs.get("spec")
    if isinstance(spec, str):
        spec = json.loads(spec)
    return spec if isinstance(spec, dict) else None


#: Seconds of frames `RunWriter.add` gathers into one commit.
COMMIT_EVERY_S = 5.0


def voxel_mm(setup: dict, resolution: int, view: dict | None = None) -> float | None:
    """A run's grid cell (view side / resolution, mm) from its described set-up (or its view)."""
    fov = ((setup or {}).get("view") or view or {}).get("fov_mm")
    return float(fov) / resolution if fov else None


def measure_surface(fr, mesh, setup: dict, resolution: int, alpha_deg: float | None,
                    notes: list | None = None, view: dict | None = None):
    """The surface quantities of a FrameResult (labkit.analysis.surface.FrameSurface) from `mesh`
    or its mesh file, as the run writer stores them; None for a flagged frame, one without a
    mesh, or without the set-up's D0. `setup`: `PreparedSequence.describe()["setup"]`; an
    unreadable mesh file is named in `notes`. Plain data in and out, so a reprocess worker
    measures its own frames and the single writer only stores them."""
    from ..errors import LabkitError
    from .surface import frame_surface

    D0 = (setup or {}).get("D0_view_mm")
    if not fr.ok or not D0:
        return None
    if mesh is None:
        if not fr.mesh_path:
            return None
        try:
            mesh = load_mesh(fr.mesh_path)
        except (OSError, ValueError) as exc:
            if notes is not None:
                notes.append(f"frame {fr.index}: mesh {fr.mesh_path} unreadable, no surface quantities ({exc})")
            return None
    try:
        return frame_surface(mesh, float(D0), voxel_mm(setup, resolution, view), alpha_deg)
    except LabkitError:
        return None  # an empty mesh: nothing to measure


class RunWriter:
    """Stores one run of one recording (see the module docstring).

    `commit_every_s`: how long `add` buffers frames before it commits them (0: every frame; None:
    `COMMIT_EVERY_S`). The first frame added is committed at once."""

    def __init__(self, session: Session, rec_id: str, spec: RunSpec, frames_requested: tuple[int, int],
                 commit_every_s: float | None = None):
        self.session, self.rec_id, self.spec = session, rec_id, spec
        self.commit_every_s = float(COMMIT_EVERY_S if commit_every_s is None else commit_every_s)
        self._pending: list[tuple[Any, Any]] = []  # (FrameResult, surface) added, not yet committed
        self._last_commit = -math.inf
        self.commits = 0  # transactions that stored frames
        self.where = f"{RUNS}/{rec_id}/{spec.name}"
        self.frames_requested = (int(frames_requested[0]), int(frames_requested[1]))
        self.notes: list[str] = []
        self.stored = 0  # frames stored by this writer
        self._attrs: dict[str, Any] = {}
        self._attrs_dirty = False
        self._measurement: dict = {}
        self.alpha_deg = groove_azimuth(session, rec_id)

    def begin(self) -> set[int]:
        """Prepare the run: drop partial frames, record the spec and the requested span, and note how
        it differs from the recording's other runs. Returns the frames already stored whole."""
        s = self.session
        mine = self.spec.identity()
        for other in runs_of(s, self.rec_id):
            if other == self.spec.name:
                continue
            theirs = stored_spec(s, self.rec_id, other)
            if theirs is None:
                self.notes.append(f"{other} was written without a spec (an older labkit); it is left as it is")
            else:
                diff = differences(mine, {k: v for k, v in theirs.items() if k != "sources"})
                if diff:
                    self.notes.append(f"a new run beside {other}, which differs in " + "; ".join(diff))
        exists = self.where in self._groups()
        if exists:
            s.repair_run(self.where)
        done = s.frame_status(self.where).complete
        a, b = self.frames_requested
        if exists:
            _, attrs = s.read_group(self.where)
            before = attrs.get("frames_requested")
            if before:  # the span of every call so far: a gap between two calls' ranges is incomplete
                a, b = min(a, int(before[0])), max(b, int(before[1]))
        self.frames_requested = (a, b)
        self._attrs = {"spec": self.spec.to_dict(), "spec_digest": self.spec.digest, "variant": self.spec.variant,
                       "resolution": self.spec.resolution, "model_sha256": self.spec.model_sha256,
                       "model_view": self.spec.model_view, "labkit_version": __version__,
                       "frames_requested": [a, b], **self.spec.sources}
        s.store_frames(self.where, [], run_attrs=self._attrs)
        return done

    def _groups(self) -> set[str]:
        with self.session.read() as f:
            g = f.get(f"{RUNS}/{self.rec_id}")
            return {f"{RUNS}/{self.rec_id}/{k}" for k in g} if g is not None else set()

    def describe(self, described: dict) -> None:
        """Record the prepared sequence (`PreparedSequence.describe()`: setup, geometry, measurement);
        written with the next frames stored."""
        setup = described.get("setup") or {}
        self._attrs.update({"setup": setup, "view": setup.get("view"), "geometry": described.get("geometry")})
        self._measurement = described.get("measurement") or {}
        V = self._measurement.get("V_GT_mm3")
        if V is not None and math.isfinite(float(V)):
            self._attrs["V_GT_mm3"] = float(V)
        self._attrs_dirty = True

    def voxel_mm(self) -> float | None:
        """The reconstruction's grid cell (view side / resolution, mm) once the set-up is described."""
        return voxel_mm(self._attrs.get("setup") or {}, self.spec.resolution, self._attrs.get("view"))

    def surface_of(self, fr, mesh=None):
        """The surface quantities of a FrameResult (labkit.analysis.surface.FrameSurface) from `mesh`
        or its mesh file; None for a flagged frame, one without a mesh, or before the set-up (D0)
        is described."""
        return measure_surface(fr, mesh, self._attrs.get("setup") or {}, self.spec.resolution, self.alpha_deg,
                               self.notes, self._attrs.get("view"))

    def store(self, frames: Iterable, surfaces: list | None = None) -> None:
        """Store FrameResults in one transaction (each frame with its row, contours and mesh).

        `surfaces`: each frame's `surface_of` (None: computed here from its mesh file)."""
        frames = list(frames)
        if surfaces is None:
            surfaces = [self.surface_of(fr) for fr in frames]
        attrs = self._attrs if self._attrs_dirty else None  # attributes only when they changed
        stored = []
        for fr, surf in zip(frames, surfaces):
            contours = ({**fr.contours, **(surf.tables() if surf is not None else {})}) if fr.ok else None
            stored.append((frame_row(fr, surf.row() if surf is not None else None), contours, fr.mesh_path or None))
        self.session.store_frames(self.where, stored, run_attrs=attrs)
        self._attrs_dirty = False
        self.stored += len(frames)
        self.commits += 1
        self._last_commit = time.monotonic()

    def add(self, fr, surface=None) -> bool:
        """Buffer one FrameResult (with its `surface_of`, computed by the caller from the frame's
        mesh) and commit the buffer once `commit_every_s` has passed since the last commit.
        Returns True when this call committed."""
        self._pending.append((fr, surface))
        if time.monotonic() - self._last_commit < self.commit_every_s:
            return False
        self.flush()
        return True

    def flush(self) -> int:
        """Commit the buffered frames (one transaction); returns how many."""
        pending, self._pending = self._pending, []
        if pending:
            self.store([fr for fr, _ in pending], [surf for _, surf in pending])
        return len(pending)

    def finish(self) -> dict:
        """Write the run's summary (from its stored rows) and the drop measurement if the session has
        none; returns the summary. Commits buffered frames first; safe to call after an interruption."""
        self.flush()
        if self._measurement:
            store_measurement(self.session, self.rec_id, self._measurement, self.spec.mm_per_px)
        return write_summary(self.session, self.where, self._attrs)


def write_summary(session: Session, where: str, attrs: dict | None = None) -> dict:
    """Compute a run's summary from its stored rows (`summarize_run`) and write it, with the known
    scalar metrics and `attrs`, to the run's attributes in one transaction; returns it."""
    if attrs:
        session.store_frames(where, [], run_attrs=attrs)  # V_GT_mm3 and the set-up first: the summary reads them
    summary = summarize_run(session, where)
    session.store_frames(where, [], run_attrs={**_metric_attrs(summary), "summary": summary})
    return summary


def _metric_attrs(summary: dict) -> dict:
    """The scalar sequence metrics as attributes, only where they are known."""
    return {k: summary[k] for k in ("delta_V", "sigma_V", "mean_iou")
            if summary.get(k) is not None and math.isfinite(summary[k])}


def summarize_run(session: Session, where: str) -> dict:
    """A run's summary from its stored rows and attributes: counts, completeness, V_GT, delta_V =
    |V_GT - mean V| / V_GT and sigma_V = std(V) / V_GT over the reconstructed frames (the paper's
    definitions), mean 3D-IoU where a truth was evaluated, time and queries per frame, the
    calibration's sources. Unknown values are None."""
    arrays, attrs = session.read_group(where)
    st = session.frame_status(where)
    frames = arrays.get("frame", np.zeros(0, int)).astype(int)
    ok = arrays.get("ok", np.zeros(len(frames), bool)).astype(bool)
    checks = arrays.get("checks", np.zeros(len(frames), int)).astype(int)
    vols = arrays.get("volume_mm3", np.zeros(len(frames)))[ok]
    V = attrs.get("V_GT_mm3")
    V = float(V) if V is not None and math.isfinite(float(V)) else None
    delta = float(abs(V - vols.mean()) / V) if V and len(vols) else None
    sigma = float(vols.std() / V) if V and len(vols) else None
    ious = arrays.get("iou", np.full(len(frames), np.nan))[ok]
    ious = ious[np.isfinite(ious)]
    iou_source = "reconstruction (--truth)" if len(ious) else None
    if not len(ious):  # evaluated afterwards (labkit evaluate): /evaluation/<rec>/<run>
        try:
            ev_rows, ev_attrs = session.read_group(where.replace(f"{RUNS}/", "evaluation/", 1))
        except SessionError:
            pass
        else:
            ious = ev_rows.get("iou", np.zeros(0))
            ious = ious[np.isfinite(ious)]
            iou_source = f"labkit evaluate ({ev_attrs.get('truth', '?')})" if len(ious) else None
    a, b = attrs.get("frames_requested") or (0, 0)
    expected = set(range(int(a), int(b)))
    missing = sorted(expected - st.complete)
    secs = arrays.get("seconds", np.zeros(len(frames)))[ok]
    queries = arrays.get("queries", np.zeros(len(frames)))[ok]
    reasons = arrays.get("reason", np.array([""] * len(frames)))
    spec = attrs.get("spec") or {}
    if isinstance(spec, str):
        spec = json.loads(spec)
    setup = attrs.get("setup") or {}
    if isinstance(setup, str):
        setup = json.loads(setup)
    return jsonutil.jsonable({
        "run": where.rsplit("/", 1)[-1], "where": where, "variant": attrs.get("variant"),
        "resolution": attrs.get("resolution"), "model_sha256": attrs.get("model_sha256"),
        "spec_digest": attrs.get("spec_digest"),
        "frames": int(len(frames)), "reconstructed": int(ok.sum()), "flagged": int((~ok).sum()),
        "suspect": int(((checks != 0) & ok).sum()),
        "frames_requested": [int(a), int(b)], "frames_expected": len(expected), "frames_missing": len(missing),
        "complete": bool(expected) and not missing and st.clean,
        "V_GT_mm3": V, "delta_V": delta, "sigma_V": sigma,
        "mean_iou": float(ious.mean()) if len(ious) else None, "iou_source": iou_source,
        "seconds_per_frame": float(secs.mean()) if len(secs) else None,
        "queries_per_frame": float(queries.mean()) if len(queries) else None,
        "mm_per_px": spec.get("mm_per_px"), "mm_per_px_source": attrs.get("mm_per_px_source"),
        "crosstalk_source": attrs.get("crosstalk_source"), "dark_source": attrs.get("dark_source"),
        "dark_counts": _dark_of(setup), "substrate_line": setup.get("substrate_line"), "setup": setup,
        "flag_reasons": {int(i): str(r) for i, r, g in zip(frames, reasons, ok) if not g},
        "check_reasons": {int(i): str(r) for i, r, g, c in zip(frames, reasons, ok, checks) if g and c},
        **surface_summary(session, where, arrays, setup, attrs.get("resolution")),
    })


def _surface_axis(session: Session, where: str, arrays: dict, setup: dict, resolution) -> tuple:
    """(t_ms (n,), its label, sigma_r_mm) of a run's rows: the recording's one time axis
    (labkit.plotting.time_axis; the rows' t_s without a frame rate) and half a grid cell."""
    from ..plotting import time_axis

    frames = arrays["frame"].astype(int)
    ax = time_axis(session, where.split("/")[1])
    if ax.fps > 0:
        t_ms, label = ax.ms(frames), ax.label
    else:  # no frame rate in the header: the rows' own times
        t_ms, label = np.asarray(arrays["t_s"], float) * 1e3, "t_s of the rows (ms)"
    fov = (setup.get("view") or {}).get("fov_mm")
    sigma_r = 0.5 * float(fov) / int(resolution) if fov and resolution else 0.0
    return t_ms, label, sigma_r


def surface_summary(session: Session, where: str, arrays: dict, setup: dict, resolution) -> dict:
    """The summary's "surface" (RECORDING_QUANTITIES of the stored rows, or None for a run stored
    without them), its time axis ("surface_time_axis") and "surface_quantities" ({name: [unit,
    description]} of every surface quantity)."""
    from .surface import QUANTITIES, recording_surface

    out = {"surface": None, "surface_time_axis": None,
           "surface_quantities": {k: list(v) for k, v in QUANTITIES.items()}}
    if "footprint_area_mm2" not in arrays or not len(arrays.get("frame", ())):
        return out
    t_ms, label, sigma_r = _surface_axis(session, where, arrays, setup, resolution)
    rec = recording_surface(t_ms, arrays, sigma_r)
    rec.pop("series", None)  # per frame: `surface_frames` (the stored attributes stay small)
    out.update(surface=rec, surface_time_axis=label)
    return out


def surface_frames(session: Session, where: str) -> dict | None:
    """A stored run's per-frame surface quantities as lists, in frame order: frame, t_ms (the
    summary's time axis), ok and the FRAME_QUANTITIES columns, and the contact-line speed of the
    frames in contact (contact_t_ms, U_cl_mm_s, sigma_U_cl_mm_s); None for a run without them."""
    from .surface import FRAME_QUANTITIES, recording_surface

    arrays, attrs = session.read_group(where)
    if "footprint_area_mm2" not in arrays or not len(arrays.get("frame", ())):
        return None
    setup = attrs.get("setup") or {}
    if isinstance(setup, str):
        setup = json.loads(setup)
    t_ms, _, sigma_r = _surface_axis(session, where, arrays, setup, attrs.get("resolution"))
    order = np.argsort(arrays["frame"], kind="stable")
    out = {"frame": arrays["frame"][order].astype(int).tolist(), "t_ms": t_ms[order].tolist(),
           "ok": arrays["ok"][order].astype(bool).tolist()}
    out.update({k: arrays[k][order].tolist() for k in FRAME_QUANTITIES if k in arrays})
    series = recording_surface(t_ms, arrays, sigma_r)["series"]
    out.update(contact_t_ms=series["t_ms"], U_cl_mm_s=series["U_cl_mm_s"], sigma_U_cl_mm_s=series["sigma_U_cl_mm_s"])
    return jsonutil.jsonable(out)


def _dark_of(setup: dict) -> float | None:
    dark = (setup.get("levels") or {}).get("dark")
    if dark is None:
        return None
    return float(np.mean(dark))


def store_measurement(session: Session, rec_id: str, meas: dict[str, Any], mm_per_px: float) -> None:
    """Write /measurements/<rec_id> from the reconstruction's calibration when `labkit measure` has not."""
    try:
        session.read_group(f"measurements/{rec_id}")
        return
    except SessionError:
        pass
    arrays = {"beta": np.array(meas.get("beta", []), float).reshape(-1, 2),
              "contact_angles_deg": np.array(meas.get("contact_angles_deg", []), float).reshape(-1, 3)}
    attrs = {k: v for k, v in meas.items() if k not in ("beta", "contact_angles_deg")}
    attrs["mm_per_px"] = mm_per_px
    attrs["source"] = "the reconstruction's calibration (labkit reconstruct / reprocess)"
    session.write_group(f"measurements/{rec_id}", arrays, attrs)


def read_run(session: Session, rec_id: str, run: str | None = None) -> tuple[dict, dict]:
    """(rows, summary) of a recording's run (default: its only run, or the newest with a spec).

    rows: {column: (n,) array} in the order stored: frame, t_s, ok, reason, volume_mm3, area_mm2,
    iou, true_volume_mm3, queries, seconds, checks, ... summary: `summarize_run`'s dict.
    """
    runs = runs_of(session, rec_id)
    if run is None:
        if len(runs) != 1:
            raise SessionError(f"{session.path}: {rec_id} has {len(runs)} reconstruction runs "
                               f"({', '.join(runs) or 'none'}); name one")
        run = runs[0]
    elif run not in runs:
        raise SessionError(f"{session.path}: {rec_id} has no reconstruction run {run!r} "
                           f"(stored: {', '.join(runs) or 'none'})")
    where = f"{RUNS}/{rec_id}/{run}"
    rows, attrs = session.read_group(where)
    summary = attrs.get("summary")
    if isinstance(summary, str):
        summary = json.loads(summary)
    return rows, summary if isinstance(summary, dict) else summarize_run(session, where)
