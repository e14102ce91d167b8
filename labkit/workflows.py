"""Session-level workflows behind the CLI: measure, reconstruct, and the embedded demo.

Each takes a session file (or a bare export, registered into a session beside the output) and
writes its results into the session's HDF5 groups:

    /calibration/scale                      attrs: mm_per_px, source
    /measurements/<rec_id>                  V_GT, D0, U0, contact frame, We/Re/Oh/Bo, substrate line,
                                            beta(t) and contact angles
    /reconstruction/<rec_id>/<run>          per frame (appended, resumable): frame, t_s, ok, volume_mm3,
                                            area_mm2, iou, queries, seconds; attrs: provenance and the
                                            sequence metrics (delta_V, sigma_V, mean IoU)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from .errors import CalibrationError, LabkitError, SessionError
from .io import photron
from .io.session import Session


def scale_of(session: Session, override: float | None = None) -> float:
    """mm per pixel: the override, else /calibration/scale, else the rig YAML's camera.mm_per_px."""
    if override:
        return float(override)
    try:
        _, attrs = session.read_group("calibration/scale")
        return float(attrs["mm_per_px"])
    except SessionError:
        pass
    rig = yaml.safe_load(session.info.get("rig_yaml") or "") or {}
    v = (rig.get("camera") or {}).get("mm_per_px")
    if v:
        return float(v)
    raise CalibrationError(f"{session.path}: no pixel scale: give --mm-per-px, run 'labkit calibrate scale', "
                           "or set camera.mm_per_px in the rig file")


def session_for(target: str | Path, out: str | Path | None = None) -> tuple[Session, list[str]]:
    """Open a session file, or wrap a bare export in a session OUT/session.h5. Returns (session, rec ids)."""
    target = Path(target)
    if target.suffix.lower() in (".h5", ".hdf5"):
        s = Session(target)
        ids = [r["id"] for r in s.recordings()]
        if not ids:
            raise SessionError(f"{target}: no recordings registered; run 'labkit session ingest' first")
        return s, ids
    photron.open(target)  # a clear error if it is not an export
    out = Path(out or target.parent / "labkit_out")
    s = Session.create(out / "session.h5", exist_ok=True)
    rid, _ = s.add_recording(photron.find_partner_files(target)[0])
    return s, [rid]


def measure(session: Session, rec_ids: list[str], mm_per_px: float | None = None) -> dict[str, dict]:
    """Calibrate and measure each recording; store under /measurements/<rec_id>."""
    from .recon.pipeline import calibrate_sequence
    from .synth.optics import Sensor

    scale = scale_of(session, mm_per_px)
    ct = _crosstalk(session)
    out = {}
    for rid in rec_ids:
        rec = photron.open(session.export_path(session.recording(rid)))
        line, m = calibrate_sequence(rec, scale, ct, Sensor().dark_counts)
        d = m.to_dict()
        d["substrate_line"] = line.to_dict()
        d["mm_per_px"] = scale
        arrays = {"beta": np.array(m.beta, float).reshape(-1, 2),
                  "contact_angles_deg": np.array(m.contact_angles_deg, float).reshape(-1, 3)}
        attrs = {k: v for k, v in d.items() if k not in ("beta", "contact_angles_deg")}
        session.write_group(f"measurements/{rid}", arrays, attrs)
        out[rid] = d
    return out


def _crosstalk(session: Session) -> np.ndarray:
    try:
        arrays, _ = session.read_group("calibration/crosstalk")
        return arrays["matrix"]
    except SessionError:
        from .synth.optics import Sensor

        return np.asarray(Sensor().crosstalk)


def reconstruct(session: Session, rec_ids: list[str], model_name=None, variant: str = "C", resolution: int = 128,
                frames: tuple[int, int] | None = None, out_dir: str | Path | None = None,
                mm_per_px: float | None = None, evaluate: bool = True,
                on_frame: Callable | None = None, mesh_format: str = "ply") -> dict[str, dict]:
    """Reconstruct recordings frame by frame; resumable (frames already in the run are skipped)."""
    from .recon.infer import load_model
    from .recon.pipeline import finish_metrics, provenance, reconstruct_recording
    from .synth.camera import load_truth

    model = load_model(model_name, variant)
    scale = scale_of(session, mm_per_px)
    run = f"{model.variant}_{model.sha256[:10]}_r{resolution}"
    summaries = {}
    for rid in rec_ids:
        header = session.export_path(session.recording(rid))
        where = f"reconstruction/{rid}/{run}"
        done: set[int] = set()
        try:
            arrays, _ = session.read_group(where)
            done = set(int(i) for i in arrays.get("frame", []))
        except SessionError:
            pass
        truth = load_truth(header) if evaluate else None
        mesh_dir = Path(out_dir) / rid if out_dir else None

        def store(fr, rid=rid, where=where):
            row = {"frame": fr.index, "t_s": fr.t_s, "ok": int(fr.ok), "volume_mm3": fr.volume_mm3,
                   "area_mm2": fr.area_mm2, "iou": fr.iou, "true_volume_mm3": fr.true_volume_mm3,
                   "queries": fr.queries, "seconds": fr.seconds}
            session.append_rows(where, row, provenance(model, resolution))
            if fr.ok:
                session.write_group(f"{where}_contours/frame_{fr.index:05d}",
                                    {k: v for k, v in fr.contours.items()}, {"mesh": fr.mesh_path, "reason": fr.reason})
            if on_frame:
                on_frame(rid, fr)

        res = reconstruct_recording(header, model, scale, resolution, frames, mesh_dir, _crosstalk(session),
                                    truth=truth, done=done, on_frame=store, mesh_format=mesh_format)
        # metrics over every frame of the run, including those from an earlier, interrupted call
        arrays, _ = session.read_group(where)
        from .recon.pipeline import FrameResult

        all_frames = [FrameResult(int(i), float(t), bool(ok), volume_mm3=float(v), iou=float(u), queries=int(q),
                                  seconds=float(sec))
                      for i, t, ok, v, u, q, sec in zip(arrays["frame"], arrays["t_s"], arrays["ok"],
                                                        arrays["volume_mm3"], arrays["iou"], arrays["queries"],
                                                        arrays["seconds"])]
        finish_metrics(res, all_frames)
        this_call = res.frames
        res.frames = sorted(all_frames, key=lambda f: f.index)  # the summary covers the whole run
        summary = res.summary()
        summary["run"] = run
        summary["flag_reasons"] = {f.index: f.reason for f in this_call if not f.ok}
        with session.transaction() as f:
            g = f[where]
            for k in ("delta_V", "sigma_V", "mean_iou", "V_GT_mm3"):
                g.attrs[k] = summary[k]
            g.attrs["summary"] = json.dumps(summary, default=str)
        summaries[rid] = summary
    return summaries


def volume_plot(session: Session, rec_id: str, run: str, path: Path) -> Path:
    """Plot V(t)/V_GT of a reconstruction run (with the true volume when known)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arrays, attrs = session.read_group(f"reconstruction/{rec_id}/{run}")
    ok = arrays["ok"].astype(bool)
    V = float(attrs["V_GT_mm3"])
    t = arrays["t_s"] * 1e3
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(t[ok], arrays["volume_mm3"][ok] / V, "o-", ms=3, label="reconstruction $V_R/V_{GT}$")
    if np.isfinite(arrays["true_volume_mm3"]).any():
        ax.plot(t, arrays["true_volume_mm3"] / V, "k--", lw=1, label="true volume / $V_{GT}$")
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_xlabel("t after contact (ms)")
    ax.set_ylabel("volume / $V_{GT}$")
    ax.set_title(f"{rec_id}: $\\delta_V$ = {100 * attrs['delta_V']:.1f} %, $\\sigma_V$ = {100 * attrs['sigma_V']:.1f} %")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def contour_plot(session: Session, rec_id: str, run: str, path: Path, count: int = 8) -> Path:
    """In-plane (x-z) and out-of-plane (y-z) sections of `count` reconstructed frames, coloured by time.

    The in-plane section is what the camera sees (compare it with the shadowgraph); the
    out-of-plane one is what only the reconstruction knows (the paper's figures 9 and 10).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arrays, _ = session.read_group(f"reconstruction/{rec_id}/{run}")
    ok = np.flatnonzero(arrays["ok"].astype(bool))
    if not len(ok):
        raise LabkitError(f"{rec_id}/{run}: no reconstructed frame to plot")
    after = ok[arrays["t_s"][ok] >= 0] if (arrays["t_s"][ok] >= 0).any() else ok
    pick = after[np.unique(np.linspace(0, len(after) - 1, min(count, len(after))).astype(int))]
    t_ms = arrays["t_s"] * 1e3
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for n, k in enumerate(pick):
        c, _ = session.read_group(f"reconstruction/{rec_id}/{run}_contours/frame_{int(arrays['frame'][k]):05d}")
        colour = cmap(n / max(len(pick) - 1, 1))
        for ax, key in zip(axes, ("in_plane_xz", "out_of_plane_yz")):
            seg = c[key].reshape(-1, 2, 2)  # line segments (a, b) of the section
            for a, b in seg:
                ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=0.8)
        axes[1].plot([], [], color=colour, label=f"{t_ms[k]:.2f} ms")
    for ax, title, xl in zip(axes, ("in-plane (x-z, image plane)", "out-of-plane (y-z, along the camera axis)"),
                             ("x (mm)", "y (mm)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xl)
        ax.set_aspect("equal")
        ax.axhline(0.0, color="grey", lw=0.5)
    axes[0].set_ylabel("z (mm)")
    axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), title="t after contact")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_frames(spec: str | None) -> tuple[int, int] | None:
    """'A:B' -> (A, B); None -> all."""
    if not spec:
        return None
    try:
        a, b = spec.split(":")
        return int(a or 0), int(b)
    except ValueError:
        raise LabkitError(f"--frames {spec!r}: expected A:B (first frame, one past the last)") from None
