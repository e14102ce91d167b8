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
from ..io.session import Session, attrs_dict


def collect(session: Session, run: str | None = None) -> list[dict]:
    """One row per (recording, run) with its sequence metrics and its completeness."""
    from ..io.session import _frame_status

    rows = []
    recs = {r["id"]: r for r in session.recordings()}
    with session.read() as f:
        if "reconstruction" not in f:
            return rows
        for rid, g in f["reconstruction"].items():
            for name, run_g in g.items():
                if name.endswith("_contours") or (run and name != run):
                    continue
                a = attrs_dict(run_g)
                if "delta_V" not in a:
                    continue
                r = recs.get(rid, {})
                st = _frame_status(f, f"reconstruction/{rid}/{name}")
                first, last = a.get("frames_requested") or (0, int((r.get("header") or {}).get("frames", 0)))
                expected = set(range(int(first), int(last)))
                missing = sorted(expected - st.complete)
                rows.append({"session": str(session.path), "recording": rid, "run": name,
                             "variant": a.get("variant", ""),
                             "substrate": r.get("substrate", ""), "alpha_deg": r.get("alpha_deg", float("nan")),
                             "V_GT_mm3": a.get("V_GT_mm3"), "delta_V": a["delta_V"], "sigma_V": a["sigma_V"],
                             "mean_iou": a.get("mean_iou", float("nan")),
                             "frames_ok": int(np.sum(run_g["ok"][()])) if "ok" in run_g else 0,
                             "frames_stored": len(st.complete), "frames_expected": len(expected),
                             "partial_frames": sorted(st.partial), "missing_frames": len(missing),
                             "complete": bool(expected) and not missing and st.clean})
    return rows


def group(rows: list[dict]) -> list[dict]:
    """Mean metrics per (variant, substrate, alpha)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["variant"], r["substrate"], r["alpha_deg"])].append(r)
    out = []
    for (variant, sub, alpha), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2])):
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
        raise SessionError(f"{names}: no reconstruction runs with sequence metrics; run 'labkit reconstruct'")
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
        x = [g["alpha_deg"] for g in gs]
        ax[0].plot(x, [100 * g["delta_V"] for g in gs], "o-", label=f"{sub} ({variant})")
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
