"""Campaign reports: reconstruction metrics of sessions grouped by substrate and orientation.

For every recording with a reconstruction run: its substrate, alpha, V_GT, delta_V, sigma_V and
mean 3D-IoU (when ground truth existed), and whether the run is complete (every requested frame
stored whole; a run with missing or partial frames is reported as incomplete, never as done);
then per (substrate, alpha) group the mean of each over its recordings, the layout of the paper's
appendix tables. Written as CSV and plotted; `labkit.campaign.html` writes the interactive page.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import numpy as np

from .. import jsonutil
from ..errors import SessionError
from ..io.session import Session


def collect(session: Session, run: str | None = None) -> list[dict]:
    """One row per (recording, run): its sequence metrics (None where unknown: no V_GT measured,
    no truth evaluated) and its completeness, from the stored rows (labkit.analysis.runs.summarize_run),
    so an interrupted or partial run is listed as such, never dropped and never shown as done."""
    from ..analysis.runs import RUNS, runs_of, summarize_run

    rows = []
    recs = {r["id"]: r for r in session.recordings()}
    with session.read() as f:
        rec_ids = list(f[RUNS]) if RUNS in f else []
    for rid in rec_ids:
        for name in runs_of(session, rid):
            if run and name != run:
                continue
            d = summarize_run(session, f"{RUNS}/{rid}/{name}")
            r = recs.get(rid, {})
            st = session.frame_status(f"{RUNS}/{rid}/{name}")
            rows.append({"session": str(session.path), "recording": rid, "run": name,
                         "variant": d.get("variant") or "",
                         "substrate": r.get("substrate", ""), "alpha_deg": r.get("alpha_deg"),
                         "V_GT_mm3": d["V_GT_mm3"], "delta_V": d["delta_V"], "sigma_V": d["sigma_V"],
                         "mean_iou": d["mean_iou"], "frames_ok": d["reconstructed"],
                         "frames_stored": len(st.complete), "frames_expected": d["frames_expected"],
                         "partial_frames": sorted(st.partial), "missing_frames": d["frames_missing"],
                         "complete": d["complete"]})
    return rows


def group(rows: list[dict]) -> list[dict]:
    """Mean metrics per (variant, substrate, alpha)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["variant"], r["substrate"], r["alpha_deg"])].append(r)
    out = []

    def order(kv):  # unknown orientation (None) after the known ones
        variant, sub, alpha = kv[0]
        return (variant, sub, alpha is None, alpha if alpha is not None else 0.0)

    for (variant, sub, alpha), rs in sorted(groups.items(), key=order):
        out.append({"variant": variant, "substrate": sub, "alpha_deg": alpha, "recordings": len(rs),
                    **{k: _nanmean([r[k] for r in rs]) for k in ("delta_V", "sigma_V", "mean_iou")},
                    "complete": all(r.get("complete", False) for r in rs),
                    "incomplete_recordings": sum(not r.get("complete", False) for r in rs)})
    return out


def _nanmean(values) -> float:
    v = np.array([np.nan if x is None else x for x in values], float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def write_report(session: Session | list[Session], out: Path, run: str | None = None) -> tuple[list[dict], Path, Path]:
    """Write OUT/report.csv (per group) and OUT/report.png for one or more sessions; returns (groups, csv, png)."""
    sessions = [session] if isinstance(session, Session) else list(session)
    rows = [r for s in sessions for r in collect(s, run)]
    if not rows:
        names = ", ".join(str(s.path) for s in sessions)
        raise SessionError(f"{names}: no reconstruction runs; run 'labkit reconstruct'")
    groups = group(rows)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "report.csv"
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(groups[0]))
        w.writeheader()
        w.writerows(groups)
    (out / "report_recordings.json").write_text(jsonutil.dumps(rows, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for (variant, sub) in sorted({(g["variant"], g["substrate"]) for g in groups}):
        gs = [g for g in groups if g["variant"] == variant and g["substrate"] == sub]
        x = [np.nan if g["alpha_deg"] is None else g["alpha_deg"] for g in gs]
        ax[0].plot(x, [100 * g["delta_V"] for g in gs], "o-", label=f"{sub} ({variant})")  # NaN: not drawn
        ax[1].plot(x, [100 * g["sigma_V"] for g in gs], "o-", label=f"{sub} ({variant})")
    for a, name in zip(ax, ("bias $\\delta_V$ (%)", "uncertainty $\\sigma_V$ (%)")):
        a.set_xlabel("orientation alpha (deg)")
        a.set_ylabel(name)
        a.set_xticks([0, 45, 90])
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    png = out / "report.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return groups, csv_path, png
