"""All of labkit's matplotlib figures of session results (written as PNG, Agg backend).

    volume_plot(session, "rec_00001", run, Path("v.png"))      # V(t)/V_GT of a reconstruction run
    contour_plot(session, "rec_00001", run, Path("c.png"))     # in-plane and out-of-plane sections
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import LabkitError
from .io.session import Session


def volume_plot(session: Session, rec_id: str, run: str, path: Path) -> Path:
    """Plot V(t)/V_GT of a reconstruction run (with the true volume when known)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arrays, attrs = session.read_group(f"reconstruction/{rec_id}/{run}")
    if "ok" not in arrays:
        raise LabkitError(f"{rec_id}/{run}: no frame stored yet to plot")
    ok = arrays["ok"].astype(bool)
    V = float(attrs.get("V_GT_mm3", float("nan")))
    t = arrays["t_s"] * 1e3
    fig, ax = plt.subplots(figsize=(6, 3.2))
    if np.isfinite(V) and V > 0:  # the paper's ratio to the falling drop's volume
        scale, ylabel, ref = 1.0 / V, "volume / $V_{GT}$", 1.0
        ax.set_title(f"{rec_id}: $\\delta_V$ = {100 * attrs.get('delta_V', float('nan')):.1f} %, "
                     f"$\\sigma_V$ = {100 * attrs.get('sigma_V', float('nan')):.1f} %")
    else:  # no V_GT measured: the volume itself
        scale, ylabel, ref = 1.0, "volume (uL)", None
        ax.set_title(f"{rec_id}: no V_GT measured (volume in uL)")
    ax.plot(t[ok], arrays["volume_mm3"][ok] * scale, "o-", ms=3, label="reconstruction")
    if "true_volume_mm3" in arrays and np.isfinite(arrays["true_volume_mm3"]).any():
        ax.plot(t, arrays["true_volume_mm3"] * scale, "k--", lw=1, label="true volume")
    if ref is not None:
        ax.axhline(ref, color="grey", lw=0.5)
    ax.set_xlabel("t after trigger (ms)")
    ax.set_ylabel(ylabel)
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
