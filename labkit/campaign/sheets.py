"""Figure sheets for papers: one PNG per reconstructed recording (matplotlib, Agg backend).

    figure_sheet(session, "rec_00001", run, Path("rec_00001.png"))
    write_sheets([Session("a.h5")], Path("sheets"))        # every (recording, run) of the sessions

A sheet has two rows. Top: (a) the reconstructed volume over time with the V_GT +- std band, the
contact frame and the flagged frames (the numbers of labkit.plotting.volume_data); (b) the
spreading ratios of the reconstructed footprint beta_A, beta_x, beta_y (labkit.analysis.surface)
with the camera's side-view beta where measured, and beta_max at t_max marked; (c) the contact
angle around the contact line (mean over azimuth, the band from its smallest to its largest bin),
the camera's left and right angles where measured, and the advancing and receding angles as
lines. Bottom: three camera frames (the first in contact, the one of beta_max, the last
reconstructed) with the reconstruction's in-plane contour drawn over them in the frame's pixels
and a scale bar.

Every time is on labkit.plotting's one axis (t = 0 at the measured contact frame, ms), the same
as the HTML page's and the other PNGs'.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import LabkitError, SessionError
from ..io.session import Session

SHEET_FRAMES = 3     # camera frames on a sheet
DPI = 200            # print resolution of a sheet (pixels per inch)
CONTOUR = "#ffb000"  # the contour's colour over the grey camera frames


def _pick_frames(d: dict, count: int) -> list[int]:
    """Row indices of the frames shown: the first in contact, the one of beta_max and the last
    reconstructed, then evenly spaced ok frames until `count` (fewer when the run has fewer)."""
    ok = np.flatnonzero(d["ok"])
    if not len(ok):
        return []
    area = np.asarray(d.get("footprint_area_mm2", np.full(len(d["ok"]), np.nan)), float)
    beta = np.asarray(d.get("beta_A", np.full(len(d["ok"]), np.nan)), float)
    contact = [i for i in ok if np.isfinite(area[i]) and area[i] > 0]
    want = []
    if contact:
        want.append(contact[0])
        finite = [i for i in contact if np.isfinite(beta[i])]
        if finite:
            want.append(max(finite, key=lambda i: beta[i]))
    want.append(int(ok[-1]))
    for i in ok[np.unique(np.linspace(0, len(ok) - 1, count).round().astype(int))]:
        want.append(int(i))
    out = []
    for i in want:
        if i not in out:
            out.append(int(i))
    return sorted(out[:count], key=lambda i: d["frame"][i])


def _rows(session: Session, rec_id: str, run: str) -> dict:
    """The run's per-frame columns in frame order as arrays, with t_ms on the one time axis."""
    from ..analysis.runs import RUNS, surface_frames
    from ..plotting import time_axis

    where = f"{RUNS}/{rec_id}/{run}"
    sf = surface_frames(session, where)
    if sf is not None:
        return {k: np.array([np.nan if x is None else x for x in v], float) if k not in ("ok", "frame") else
                np.asarray(v) for k, v in sf.items() if k not in ("contact_t_ms", "U_cl_mm_s", "sigma_U_cl_mm_s")}
    arrays, _ = session.read_group(where)  # a run stored without surface quantities
    if "frame" not in arrays:
        raise LabkitError(f"{rec_id}/{run}: no frame stored yet to plot")
    order = np.argsort(arrays["frame"], kind="stable")
    return {"frame": arrays["frame"][order].astype(int), "ok": arrays["ok"][order].astype(bool),
            "t_ms": time_axis(session, rec_id).ms(arrays["frame"][order])}


def _volume_panel(ax, v: dict) -> None:
    t, ok, vol, V, Vs = v["t"], v["ok"], v["volume"], v["V_GT"], v["V_GT_std"]
    from ..plotting import volume_text

    if math.isfinite(V):
        if math.isfinite(Vs) and Vs > 0:
            ax.axhspan(V - Vs, V + Vs, color="grey", alpha=0.25, lw=0, label="$V_{GT}$ $\\pm$ std")
        ax.axhline(V, color="grey", ls="--", lw=1, label=f"$V_{{GT}}$ = {volume_text(v['V_GT_mm3'], v['V_GT_std_mm3'])}")
    ax.plot(t[ok], vol[ok], "o-", ms=2.5, lw=1, label="reconstructed $V_R$")
    if v["true_volume"] is not None:
        ax.plot(t, v["true_volume"], "k--", lw=1, label="true volume")
    if (~ok).any():
        finite = vol[ok][np.isfinite(vol[ok])]
        base = float(finite.min()) * 0.97 if len(finite) else (V if math.isfinite(V) else 0.0)
        ax.plot(t[~ok], np.full(int((~ok).sum()), base), "x", color="crimson", ms=4,
                label=f"flagged ({int((~ok).sum())})")
    if v["contact_t"] is not None:
        ax.axvline(v["contact_t"], color="teal", ls=":", lw=1, label="contact")
    ax.set_ylabel(f"volume ({v['unit']})")
    ax.set_title("(a) volume", fontsize=9, loc="left")


def _beta_panel(ax, d: dict, meas: dict, axis, surface: dict) -> None:
    t, ok = d["t_ms"], d["ok"].astype(bool)
    drawn = False
    for key, style, label in (("beta_A", "-", "$\\beta_A$ (footprint area)"), ("beta_x", "--", "$\\beta_x$"),
                              ("beta_y", ":", "$\\beta_y$")):
        if key in d and np.isfinite(d[key][ok]).any():
            ax.plot(t[ok], d[key][ok], style, lw=1.2, label=label)
            drawn = True
    beta = np.asarray(meas.get("beta", np.zeros((0, 2))), float).reshape(-1, 2)
    if len(beta):
        ax.plot(axis.ms(beta[:, 0]), beta[:, 1], "o", ms=2.5, color="dimgrey", label="$\\beta$ (camera, side view)")
        drawn = True
    bmax, tmax = surface.get("beta_max"), surface.get("t_max_ms")
    if bmax is not None and tmax is not None:
        ax.plot([tmax], [bmax], "*", ms=8, color="black", label=f"$\\beta_{{max}}$ = {bmax:.3f} at {tmax:.3f} ms")
    if not drawn:
        ax.text(0.5, 0.5, "no spreading ratio stored", ha="center", va="center", transform=ax.transAxes, fontsize=8)
    ax.set_ylabel("spreading ratio (1)")
    ax.set_title("(b) spreading", fontsize=9, loc="left")


def _angle_panel(ax, d: dict, meas: dict, axis, surface: dict) -> None:
    t, ok = d["t_ms"], d["ok"].astype(bool)
    drawn = False
    if "theta_mean_deg" in d and np.isfinite(d["theta_mean_deg"][ok]).any():
        ax.fill_between(t[ok], d["theta_min_deg"][ok], d["theta_max_deg"][ok], color="C0", alpha=0.2, lw=0,
                        label="min to max over azimuth")
        ax.plot(t[ok], d["theta_mean_deg"][ok], "-", color="C0", lw=1.2, label="$\\theta$ around the contact line")
        drawn = True
    ang = np.asarray(meas.get("contact_angles_deg", np.zeros((0, 3))), float).reshape(-1, 3)
    if len(ang):
        ax.plot(axis.ms(ang[:, 0]), ang[:, 1], "<", ms=2.5, color="dimgrey", label="camera left")
        ax.plot(axis.ms(ang[:, 0]), ang[:, 2], ">", ms=2.5, color="darkgrey", label="camera right")
        drawn = True
    for key, colour, name in (("theta_adv_deg", "C3", "adv"), ("theta_rec_deg", "C2", "rec")):
        if surface.get(key) is not None:
            ax.axhline(surface[key], color=colour, ls="--", lw=0.8,
                       label=f"$\\theta_{{{name}}}$ = {surface[key]:.1f} deg")
    if not drawn:
        ax.text(0.5, 0.5, "no contact angle stored", ha="center", va="center", transform=ax.transAxes, fontsize=8)
    ax.set_ylabel("contact angle (deg)")
    ax.set_title("(c) contact angles", fontsize=9, loc="left")


def _frame_panels(axes, session: Session, rec_id: str, run: str, d: dict, geometry, count: int) -> None:
    from ..io import recording
    from ..plotting import contour_in_frame

    picks = _pick_frames(d, count)
    try:
        export = recording.open(session.export_path(session.recording(rec_id)))
    except (LabkitError, OSError) as exc:
        export, why = None, f"camera frames unavailable:\n{exc}"
    else:
        why = ""
    for n, ax in enumerate(axes):
        ax.set_xticks([])
        ax.set_yticks([])
        if n >= len(picks):
            ax.set_axis_off()
            continue
        k = picks[n]
        fr = int(d["frame"][k])
        ax.set_title(f"({'def'[n] if n < 3 else n}) frame {fr}, t = {d['t_ms'][k]:.3f} ms", fontsize=8, loc="left")
        if export is None:
            ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, fontsize=7, wrap=True)
            continue
        try:
            img = np.asarray(export[fr], np.float32)
        except (IndexError, LabkitError, OSError) as exc:
            ax.text(0.5, 0.5, f"frame {fr} unreadable:\n{exc}", ha="center", va="center", transform=ax.transAxes,
                    fontsize=7, wrap=True)
            continue
        if img.ndim == 3:
            img = img.mean(axis=2)
        top = float(np.percentile(img, 99.5)) or 1.0
        ax.imshow(img / top, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        if not geometry:
            ax.text(0.02, 0.02, "no crop geometry: no contour", transform=ax.transAxes, fontsize=6, color="white")
            continue
        px = contour_in_frame(session, rec_id, run, fr, geometry)
        if px is None:
            continue
        if len(px):
            from matplotlib.collections import LineCollection

            ax.add_collection(LineCollection(px, colors=CONTOUR, linewidths=1.2))
        ax.set_xlim(-0.5, img.shape[1] - 0.5)
        ax.set_ylim(img.shape[0] - 0.5, -0.5)
        _scale_bar(ax, img.shape, float(geometry["mm_per_px"]))


def _scale_bar(ax, shape, mm_per_px: float) -> None:
    """A white bar of a round length (near a quarter of the frame's width) in the lower right of a
    frame panel, labelled in mm."""
    from ..plotting import scale_bar_mm

    h, w = shape[:2]
    length = scale_bar_mm(0.25 * w * mm_per_px)
    x1, y = w - 0.04 * w, h - 0.06 * h
    ax.plot([x1 - length / mm_per_px, x1], [y, y], color="white", lw=3, solid_capstyle="butt")
    ax.text(x1, y - 0.03 * h, f"{length:g} mm", color="white", ha="right", va="bottom", fontsize=7)


def figure_sheet(session: Session, rec_id: str, run: str, path: str | Path, frames: int = SHEET_FRAMES,
                 dpi: int = DPI) -> Path:
    """Draw the sheet of recording `rec_id`'s run `run` (module docstring) to `path` (PNG, `dpi`
    pixels per inch, 11 x 7 inches); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..analysis.runs import RUNS, summarize_run
    from ..fileutil import atomic_path
    from ..plotting import NO_CONTACT_NOTE, volume_data

    where = f"{RUNS}/{rec_id}/{run}"
    v = volume_data(session, rec_id, run)
    d = _rows(session, rec_id, run)
    summary = summarize_run(session, where)
    surface = summary.get("surface") or {}
    _, attrs = session.read_group(where)
    try:
        meas_arrays, _ = session.read_group(f"measurements/{rec_id}")
    except SessionError:
        meas_arrays = {}
    rec = session.recording(rec_id)
    axis = v["axis"]
    fig = plt.figure(figsize=(11, 7))
    grid = fig.add_gridspec(2, 3, height_ratios=(1.0, 1.1))
    top = [fig.add_subplot(grid[0, i]) for i in range(3)]
    _volume_panel(top[0], v)
    _beta_panel(top[1], d, meas_arrays, axis, surface)
    _angle_panel(top[2], d, meas_arrays, axis, surface)
    for ax in top:
        ax.set_xlabel(axis.label if axis.after_contact else f"{axis.label}; {NO_CONTACT_NOTE.split(':')[0]}")
        ax.legend(fontsize=6, loc="best")
        ax.tick_params(labelsize=7)
    _frame_panels([fig.add_subplot(grid[1, i]) for i in range(3)], session, rec_id, run, d, attrs.get("geometry"),
                  frames)
    alpha = rec.get("alpha_deg")
    bits = [f"{session.path.name} / {rec_id}", str(rec.get("substrate") or "substrate ?"),
            f"alpha {alpha:g} deg" if alpha is not None else "alpha ?", f"run {run}"]
    if surface.get("outcome"):
        bits.append(str(surface["outcome"]))
    dv, sv = summary.get("delta_V"), summary.get("sigma_V")
    if dv is not None and sv is not None:
        bits.append(f"$\\delta_V$ = {100 * dv:.1f} %, $\\sigma_V$ = {100 * sv:.1f} %")
    fig.suptitle(", ".join(b.replace("$", "\\$") if not b.startswith("$") else b for b in bits), fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path


def write_sheets(sessions: Session | list[Session], out: str | Path, run: str | None = None) -> list[Path]:
    """A sheet per (recording, run) of `sessions` as OUT/<session stem>_<recording>_<run>.png;
    returns the paths. `run`: only runs of that name."""
    from .report import collect

    sessions = [sessions] if isinstance(sessions, Session) else list(sessions)
    rows = [(s, r) for s in sessions for r in collect(s, run)]
    if not rows:
        names = ", ".join(str(s.path) for s in sessions)
        raise SessionError(f"{names}: no reconstruction runs to draw; run 'labkit reconstruct'")
    out = Path(out)
    return [figure_sheet(s, r["recording"], r["run"], out / f"{s.path.stem}_{r['recording']}_{r['run']}.png")
            for s, r in rows]
