"""All of labkit's matplotlib figures of session results (written as PNG, Agg backend), and the
time axis and volume units they share with the HTML campaign page (labkit.campaign.html).

    volume_plot(session, "rec_00001", run, Path("v.png"))      # V(t) with the V_GT band, contact, flags
    contour_plot(session, "rec_00001", run, Path("c.png"))     # in-plane and out-of-plane sections
    ax = time_axis(session, "rec_00001"); ax.ms(frames), ax.label   # t after contact (ms) of frame indices
    volume_text(0.0161, 0.0002)                                # '16.10 nL (std 0.20 nL)'

One time axis everywhere: t = 0 at the measured contact frame (labkit measure stores it as an
export index), frames before contact at negative t, labelled "t after contact (ms)", for camera
exports and image folders alike. Where no contact frame is known, t is counted from the
camera's trigger (from the header's start and trigger frames; the first frame of an image
folder) and labelled "t after trigger (ms)", and the plots say the contact frame is unknown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LabkitError, SessionError
from .io.session import Session

T_AFTER_CONTACT = "t after contact (ms)"
T_AFTER_TRIGGER = "t after trigger (ms)"
NO_CONTACT_NOTE = "contact frame not measured: t after trigger"


def time_after_contact_ms(frames, contact_frame: int | None, fps: float,
                          trigger_index: float = 0.0) -> tuple[np.ndarray, str]:
    """Times (ms) of export frame indices on the one time axis, and the axis label.

    `frames`: (n,) export indices (0-based, as stored in run rows and measurements);
    `contact_frame`: export index of the first frame touching the substrate (None or < 0: unknown);
    `fps`: frames per second (0 or not finite: unknown);
    `trigger_index`: export index of the trigger (header trigger_frame - start_frame), the origin
    when no contact frame is known.
    Returns ((n,) float array, label): t = (frame - contact_frame) / fps * 1e3 with
    "t after contact (ms)", else t = (frame - trigger_index) / fps * 1e3 with "t after trigger (ms)";
    without a frame rate the frame offsets themselves ("frames after contact", "frames after trigger").
    """
    f = np.asarray(frames, float).reshape(-1)
    contact = contact_frame is not None and np.isfinite(contact_frame) and int(contact_frame) >= 0
    zero = float(int(contact_frame)) if contact else float(trigger_index)
    try:
        rate = float(fps)
    except (TypeError, ValueError):
        rate = 0.0
    if not (math.isfinite(rate) and rate > 0):
        return f - zero, "frames after contact" if contact else "frames after trigger"
    return (f - zero) / rate * 1e3, T_AFTER_CONTACT if contact else T_AFTER_TRIGGER


@dataclass(frozen=True)
class TimeAxis:
    """The time axis of one recording (see `time_after_contact_ms`)."""

    contact_frame: int | None  # export index of contact; None when not measured
    fps: float                 # frames per second (0: unknown)
    trigger_index: float = 0.0  # export index of the camera trigger

    @property
    def after_contact(self) -> bool:
        """True when t = 0 is the measured contact frame."""
        return self.contact_frame is not None

    @property
    def label(self) -> str:
        """The axis label: "t after contact (ms)", or "t after trigger (ms)" without a contact frame."""
        return time_after_contact_ms([0], self.contact_frame, self.fps, self.trigger_index)[1]

    def ms(self, frames) -> np.ndarray:
        """(n,) times (ms, or frame offsets without a frame rate) of export indices `frames`."""
        return time_after_contact_ms(frames, self.contact_frame, self.fps, self.trigger_index)[0]


def time_axis(session: Session, rec_id: str, meas: dict | None = None) -> TimeAxis:
    """The time axis of recording `rec_id`: its header's fps and trigger, and the contact frame of
    its measurement (`meas`: the /measurements/<rec_id> attributes when already read)."""
    try:
        header = session.recording(rec_id).get("header") or {}
    except SessionError:
        header = {}
    if meas is None:
        try:
            _, meas = session.read_group(f"measurements/{rec_id}")
        except SessionError:
            meas = {}
    cf = meas.get("contact_frame")
    try:
        cf = int(cf) if cf is not None and float(cf) >= 0 else None
    except (TypeError, ValueError):
        cf = None
    fps = float(header.get("fps") or 0.0)
    trig = float((header.get("trigger_frame") or 0) - (header.get("start_frame") or 0))
    return TimeAxis(cf, fps if math.isfinite(fps) else 0.0, trig)


def contour_in_frame(session: Session, rec_id: str, run: str, frame: int, geometry: dict) -> np.ndarray | None:
    """A stored frame's in-plane contour in that camera frame's pixels: (k, 2, 2) segments of
    (col, row) px through the run's crop `geometry`; None when the frame has no stored contours."""
    from .recon.sequence import world_to_frame

    c = session.sections(f"reconstruction/{rec_id}/{run}", frame)
    if c is None:
        return None
    seg = np.asarray(c.get("in_plane_xz", np.zeros((0, 2))), float).reshape(-1, 2, 2)
    if not len(seg):
        return seg
    return world_to_frame(geometry, seg.reshape(-1, 2)).reshape(-1, 2, 2)


def scale_bar_mm(want_mm: float) -> float:
    """The round length (1, 2 or 5 x 10^k mm) nearest below `want_mm` (> 0), for scale bars."""
    e = 10.0 ** math.floor(math.log10(want_mm))
    return max(m * e for m in (1, 2, 5) if m * e <= want_mm * (1 + 1e-9))


def volume_unit(ref_mm3: float) -> tuple[float, str]:
    """(factor from uL = mm^3, unit) for volumes about `ref_mm3`: nL below 1 uL, else uL."""
    ref = abs(float(ref_mm3)) if ref_mm3 is not None else float("nan")
    return (1e3, "nL") if math.isfinite(ref) and ref < 1.0 else (1.0, "uL")


def volume_text(v_mm3: float, std_mm3: float | None = None) -> str:
    """A volume (mm^3 = uL) with a sensible prefix, and its std with two significant digits:
    0.0161, 0.0002 -> "16.10 nL (std 0.20 nL)"; 4.19, 0.05 -> "4.190 uL (std 0.050 uL)"."""
    try:
        v = float(v_mm3)
    except (TypeError, ValueError):
        return "n/a"
    if not math.isfinite(v):
        return "n/a"
    k, unit = volume_unit(v)
    text = f"{v * k:#.4g} {unit}".replace(". ", " ")
    try:
        s = float(std_mm3) if std_mm3 is not None else float("nan")
    except (TypeError, ValueError):
        s = float("nan")
    if math.isfinite(s):
        text += f" (std {s * k:#.2g} {unit})".replace(". ", " ")
    return text


def _v_gt(session: Session, rec_id: str, attrs: dict) -> tuple[float, float, dict]:
    """(V_GT mm^3, its std mm^3, the measurement attributes) of a recording; NaN where unknown."""
    try:
        _, meas = session.read_group(f"measurements/{rec_id}")
    except SessionError:
        meas = {}

    def num(x):
        try:
            return float(x)
        except (TypeError, ValueError):
            return float("nan")

    V = num(meas.get("V_GT_mm3", attrs.get("V_GT_mm3", float("nan"))))
    return V, num(meas.get("V_GT_std_mm3", float("nan"))), meas


def volume_data(session: Session, rec_id: str, run: str) -> dict:
    """What `volume_plot` draws, as numbers: t (ms on the one time axis, see `time_axis`), the
    volumes and V_GT in `unit` (nL below 1 uL, else uL).

    Returns {"frame": (n,) export indices, "t": (n,) times, "label": axis label, "ok": (n,) bool,
    "reason": (n,) flag reasons ("" where ok), "volume": (n,), "true_volume": (n,) or None,
    "V_GT", "V_GT_std" (in `unit`; NaN where unknown), "V_GT_mm3", "V_GT_std_mm3", "unit",
    "contact_t" (t of the contact frame, None when not measured), "axis": the TimeAxis}."""
    arrays, attrs = session.read_group(f"reconstruction/{rec_id}/{run}")
    if "ok" not in arrays or "frame" not in arrays:
        raise LabkitError(f"{rec_id}/{run}: no frame stored yet to plot")
    order = np.argsort(arrays["frame"])
    n = len(order)
    arrays = {k: np.asarray(v)[order] for k, v in arrays.items() if np.ndim(v) == 1 and len(v) == n}
    V, Vs, meas = _v_gt(session, rec_id, attrs)
    axis = time_axis(session, rec_id, meas)
    ok = arrays["ok"].astype(bool)
    vol = np.asarray(arrays.get("volume_mm3", np.full(n, np.nan)), float)
    ref = V if math.isfinite(V) else (float(np.nanmedian(vol[ok])) if ok.any() else float("nan"))
    k, unit = volume_unit(ref)
    true = arrays.get("true_volume_mm3")
    true = np.asarray(true, float) * k if true is not None and np.isfinite(np.asarray(true, float)).any() else None
    reason = arrays.get("reason")
    reason = (np.array(["" if o else "flagged" for o in ok], dtype=object) if reason is None
              else np.array([x.decode() if isinstance(x, bytes) else str(x) for x in reason], dtype=object))
    return {"frame": arrays["frame"].astype(int), "t": axis.ms(arrays["frame"]), "label": axis.label, "ok": ok,
            "reason": reason, "volume": vol * k, "true_volume": true, "V_GT": V * k, "V_GT_std": Vs * k,
            "V_GT_mm3": V, "V_GT_std_mm3": Vs,
            "unit": unit, "contact_t": float(axis.ms([axis.contact_frame])[0]) if axis.after_contact else None,
            "axis": axis}


def volume_plot(session: Session, rec_id: str, run: str, path: Path) -> Path:
    """Plot V(t) of a reconstruction run (nL below 1 uL, else uL) on the one time axis: the V_GT
    band (mean +- std of the falling drop), the contact frame, the flagged frames (at the bottom,
    with their reasons in the legend) and the true volume when a simulation knew it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = volume_data(session, rec_id, run)
    attrs = session.read_group(f"reconstruction/{rec_id}/{run}")[1]
    t, ok, vol, unit, V, Vs = d["t"], d["ok"], d["volume"], d["unit"], d["V_GT"], d["V_GT_std"]
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    if math.isfinite(V):
        if math.isfinite(Vs) and Vs > 0:
            ax.axhspan(V - Vs, V + Vs, color="grey", alpha=0.25, lw=0, label="$V_{GT}$ $\\pm$ std")
        ax.axhline(V, color="grey", ls="--", lw=1,
                   label=f"$V_{{GT}}$ = {volume_text(d['V_GT_mm3'], d['V_GT_std_mm3'])}")
        ax.set_title(f"{rec_id}: $\\delta_V$ = {100 * float(attrs.get('delta_V', float('nan'))):.1f} %, "
                     f"$\\sigma_V$ = {100 * float(attrs.get('sigma_V', float('nan'))):.1f} %", fontsize=10)
    else:
        ax.set_title(f"{rec_id}: no V_GT measured", fontsize=10)
    ax.plot(t[ok], vol[ok], "o-", ms=3, label="reconstructed $V_R$")
    if d["true_volume"] is not None:
        ax.plot(t, d["true_volume"], "k--", lw=1, label="true volume")
    if (~ok).any():
        finite = vol[ok][np.isfinite(vol[ok])]
        base = float(finite.min()) * 0.97 if len(finite) else (V if math.isfinite(V) else 0.0)
        reasons = sorted(set(d["reason"][~ok]))
        text = "; ".join(r or "flagged" for r in reasons)
        ax.plot(t[~ok], np.full(int((~ok).sum()), base), "x", color="crimson", ms=6,
                label=f"flagged ({int((~ok).sum())}): {text[:60]}")
    if d["contact_t"] is not None:
        ax.axvline(d["contact_t"], color="teal", ls=":", lw=1.2, label="contact")
        ax.set_xlabel(d["label"])
    else:
        ax.set_xlabel(f"{d['label']}; {NO_CONTACT_NOTE.split(':')[0]}")
    ax.set_ylabel(f"volume ({unit})")
    ax.legend(fontsize=7, loc="best")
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
    axis = time_axis(session, rec_id)
    t_ms = axis.ms(arrays["frame"])
    after = ok[t_ms[ok] >= 0] if (t_ms[ok] >= 0).any() else ok  # the spreading, from contact on
    pick = after[np.unique(np.linspace(0, len(after) - 1, min(count, len(after))).astype(int))]
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for n, k in enumerate(pick):
        c = session.sections(f"reconstruction/{rec_id}/{run}", int(arrays["frame"][k])) or {}
        colour = cmap(n / max(len(pick) - 1, 1))
        for ax, key in zip(axes, ("in_plane_xz", "out_of_plane_yz")):
            if key not in c:  # a frame stored without this section (session check names it)
                continue
            seg = c[key].reshape(-1, 2, 2)  # line segments (a, b) of the section
            for a, b in seg:
                ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=0.8)
        axes[1].plot([], [], color=colour, label=f"{t_ms[k]:.2f}")
    for ax, title, xl in zip(axes, ("in-plane (x-z, image plane)", "out-of-plane (y-z, along the camera axis)"),
                             ("x (mm)", "y (mm)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xl)
        ax.set_aspect("equal")
        ax.axhline(0.0, color="grey", lw=0.5)
    axes[0].set_ylabel("z (mm)")
    axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), title=axis.label)
    if not axis.after_contact:
        fig.suptitle(NO_CONTACT_NOTE, fontsize=8, color="dimgrey")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def reconstruction_plots(session: Session, results: dict[str, dict], out_dir: str | Path) -> dict[str, list[str]]:
    """The volume and contour plots OUT_DIR/<rec_id>_{volume,contours}.png of each recording of
    `results` (as `labkit.analysis.reconstruct` returns them) that has a reconstructed frame; each
    result gets its plot paths under "plots". Returns {rec_id: [paths]}."""
    plots = {}
    for rid, d in results.items():
        if d["reconstructed"]:
            plots[rid] = [str(volume_plot(session, rid, d["run"], Path(out_dir) / f"{rid}_volume.png")),
                          str(contour_plot(session, rid, d["run"], Path(out_dir) / f"{rid}_contours.png"))]
            d["plots"] = plots[rid]
    return plots
