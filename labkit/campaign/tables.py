"""Campaign tables: the surface quantities of a campaign's recordings, mean +- std over the
repetitions of each substrate x orientation (the paper's comparison across orientations).

    rows = recording_rows([Session("a.h5"), Session("b.h5")])   # one row per recording (and model)
    groups = table(rows)                                         # per (model, substrate, alpha)
    paths, note = write_table(groups, rows, Path("campaign.csv"))

Per recording, from its reconstruction run's summary (labkit.analysis.runs.summarize_run, computed
from the stored rows): beta_max, t_max_ms, beta_x_max, beta_y_max, their ratio (the anisotropy
beta_x_max / beta_y_max, > 1: wider across the camera axis than along it), the advancing and
receding contact angles theta_adv_deg, theta_rec_deg (labkit.analysis.surface), delta_V and
sigma_V (fractions of V_GT) and the outcome.

A recording counts once per model family (variant): where it holds several runs of one variant,
the run used is the complete one with the most reconstructed frames (then the last by name), and
the others are named in its row's `other_runs`. Groups are (variant, substrate, alpha_deg); per
quantity they give the mean, the sample standard deviation (ddof = 1; NaN with fewer than two
values) and n, the number of recordings where that quantity is known (NaN and None are left out,
so n may differ between quantities of one group); `recordings` counts the group's recordings and
`outcomes` their outcomes ("deposition 3; rebound 1").

Files: CSV always (header row of column names, units in QUANTITIES and in the `.units.csv` beside
it; a missing value is an empty field, which pandas reads as NaN), and Parquet where pyarrow
imports (units in the schema's metadata); without pyarrow the note says so and nothing fails.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SessionError
from ..fileutil import atomic_path, atomic_write_text
from ..io.session import Session
from ..quantities import RECORDING_QUANTITIES

#: the tabulated quantities: name -> (unit, description); "1" is dimensionless. The surface's
#: figures are labkit.quantities' own entries, so a table says what the session says.
QUANTITIES: dict[str, tuple[str, str]] = {
    **{k: RECORDING_QUANTITIES[k] for k in ("beta_max", "t_max_ms", "beta_x_max", "beta_y_max")},
    "anisotropy": ("1", "beta_x_max / beta_y_max (1: isotropic spreading)"),
    **{k: RECORDING_QUANTITIES[k] for k in ("theta_adv_deg", "theta_rec_deg")},
    "delta_V": ("1", "volume bias |V_GT - mean V_R| / V_GT"),
    "sigma_V": ("1", "volume uncertainty std(V_R) / V_GT"),
}
#: the columns that name a group
KEYS = ("variant", "substrate", "alpha_deg")
#: the per-recording columns before the quantities
RECORDING_COLUMNS = ("session", "recording", "run", "variant", "substrate", "alpha_deg", "drop_index", "outcome",
                     "complete", "other_runs")
#: units of the columns that are not quantities
_OTHER_UNITS = {"alpha_deg": ("deg", "groove orientation: angle between the grooves and the camera axis"),
                "recordings": ("1", "recordings in the group"),
                "drop_index": ("1", "the drop's index in its protocol")}


def _num(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v if math.isfinite(v) else float("nan")


def _values(summary: dict) -> dict[str, float]:
    """The QUANTITIES of one run's summary (NaN where unknown)."""
    surf = summary.get("surface") or {}
    out = {k: _num(surf.get(k)) for k in ("beta_max", "t_max_ms", "beta_x_max", "beta_y_max", "theta_adv_deg",
                                          "theta_rec_deg")}
    bx, by = out["beta_x_max"], out["beta_y_max"]
    out["anisotropy"] = bx / by if math.isfinite(bx) and math.isfinite(by) and by > 0 else float("nan")
    out["delta_V"], out["sigma_V"] = _num(summary.get("delta_V")), _num(summary.get("sigma_V"))
    return {k: out[k] for k in QUANTITIES}


def recording_rows(sessions: Session | list[Session], run: str | None = None) -> list[dict]:
    """One row per (session, recording, variant) with a reconstruction run: RECORDING_COLUMNS and
    QUANTITIES (see the module docstring for the run used). `run`: only runs of that name.

    Raises SessionError when no recording has a run, or when no run holds surface quantities."""
    from ..analysis.runs import RUNS, runs_of, summarize_run

    sessions = [sessions] if isinstance(sessions, Session) else list(sessions)
    rows = []
    for s in sessions:
        recs = {r["id"]: r for r in s.recordings()}
        with s.read() as f:
            rec_ids = list(f[RUNS]) if RUNS in f else []
        for rid in rec_ids:
            by_variant: dict[str, list[tuple[str, dict]]] = defaultdict(list)
            for name in runs_of(s, rid):
                if run and name != run:
                    continue
                d = summarize_run(s, f"{RUNS}/{rid}/{name}")
                by_variant[d.get("variant") or ""].append((name, d))
            r = recs.get(rid, {})
            for variant, runs in sorted(by_variant.items()):
                name, d = max(runs, key=lambda nd: (bool(nd[1]["complete"]), nd[1]["reconstructed"], nd[0]))
                rows.append({"session": str(s.path), "recording": rid, "run": name, "variant": variant,
                             "substrate": str(r.get("substrate", "")), "alpha_deg": r.get("alpha_deg"),
                             "drop_index": r.get("drop_index"), "outcome": (d.get("surface") or {}).get("outcome") or "",
                             "complete": bool(d["complete"]),
                             "other_runs": " ".join(n for n, _ in runs if n != name), **_values(d)})
    names = ", ".join(str(s.path) for s in sessions)
    if not rows:
        what = f" named {run!r}" if run else ""
        raise SessionError(f"{names}: no reconstruction runs{what}; run 'labkit reconstruct' or 'labkit reprocess' "
                           "before tabulating the campaign")
    if not any(math.isfinite(r[k]) for r in rows for k in QUANTITIES if k not in ("delta_V", "sigma_V")):
        raise SessionError(f"{names}: the reconstruction runs hold no surface quantities (no frame with a "
                           "footprint, or runs stored without them); reconstruct again to tabulate spreading "
                           "and contact angles")
    return rows


def mean_std_n(values) -> tuple[float, float, int]:
    """(mean, sample std with ddof = 1, n) of the finite values among `values` (None and NaN left
    out); mean NaN for n = 0, std NaN for n < 2."""
    v = np.array([_num(x) for x in values], float)
    v = v[np.isfinite(v)]
    n = len(v)
    mean = float(v.mean()) if n else float("nan")
    std = float(v.std(ddof=1)) if n >= 2 else float("nan")
    return mean, std, n


def _order(key: tuple) -> tuple:
    variant, sub, alpha = key  # an unknown orientation (None) after the known ones
    return (variant, sub, alpha is None, alpha if alpha is not None else 0.0)


def table(rows: list[dict]) -> list[dict]:
    """Per (variant, substrate, alpha_deg) of `rows` (from `recording_rows`): `recordings`,
    `outcomes`, and per quantity Q of QUANTITIES Q_mean, Q_std, Q_n; sorted by variant, substrate,
    then alpha (unknown last)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[tuple(r[k] for k in KEYS)].append(r)
    out = []
    for key in sorted(groups, key=_order):
        rs = groups[key]
        g: dict[str, Any] = dict(zip(KEYS, key))
        g["recordings"] = len(rs)
        counts = Counter(r["outcome"] or "unknown" for r in rs)
        g["outcomes"] = "; ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        for q in QUANTITIES:
            g[f"{q}_mean"], g[f"{q}_std"], g[f"{q}_n"] = mean_std_n(r[q] for r in rs)
        out.append(g)
    return out


def table_columns() -> list[str]:
    """The group table's columns, in order."""
    return [*KEYS, "recordings", "outcomes", *(f"{q}_{s}" for q in QUANTITIES for s in ("mean", "std", "n"))]


def units(columns) -> list[tuple[str, str, str]]:
    """(column, unit, description) of each of `columns` ("" where a column has no unit: text)."""
    out = []
    for c in columns:
        if c in QUANTITIES:
            out.append((c, *QUANTITIES[c]))
            continue
        base, _, stat = c.rpartition("_")
        if base in QUANTITIES and stat in ("mean", "std", "n"):
            unit, desc = QUANTITIES[base]
            what = {"mean": "mean over the recordings", "std": "sample standard deviation (ddof = 1) over the "
                    "recordings", "n": "recordings where known"}[stat]
            out.append((c, "1" if stat == "n" else unit, f"{desc}: {what}"))
        elif c in _OTHER_UNITS:
            out.append((c, *_OTHER_UNITS[c]))
        else:
            out.append((c, "", c))
    return out


def _cell(v: Any) -> Any:
    """A value as written to CSV: missing (None, NaN) as an empty field, floats in full precision."""
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def _write_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in columns])
    atomic_write_text(path, buf.getvalue())


def _write_parquet(path: Path, columns: list[str], rows: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {}
    for c in columns:
        vals = [r.get(c) for r in rows]
        if all(v is None or isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            kind = pa.int64() if c.endswith("_n") or c in ("recordings", "drop_index") else pa.float64()
            data[c] = pa.array([None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v
                                for v in vals], kind)
        elif all(isinstance(v, bool) for v in vals):
            data[c] = pa.array(vals, pa.bool_())
        else:
            data[c] = pa.array(["" if v is None else str(v) for v in vals], pa.string())
    t = pa.table(data)
    meta = {"labkit.units": json.dumps({c: u for c, u, _ in units(columns)})}
    with atomic_path(path) as tmp:
        pq.write_table(t.replace_schema_metadata({**(t.schema.metadata or {}), **meta}), str(tmp))


def write_table(groups: list[dict], rows: list[dict], path: str | Path) -> tuple[list[Path], str]:
    """Write the group table to `path` (CSV), the per-recording rows beside it
    (STEM_recordings.csv) and the units of both (STEM.units.csv: file, column, unit, description);
    with pyarrow also STEM.parquet and STEM_recordings.parquet.

    Returns (the paths written, a note: "" or why no Parquet was written)."""
    path = Path(path)
    if path.suffix.lower() != ".csv":
        path = path.with_name(path.name + ".csv")
    path.parent.mkdir(parents=True, exist_ok=True)
    rec_path = path.with_name(path.stem + "_recordings.csv")
    unit_path = path.with_name(path.stem + ".units.csv")
    cols, rcols = table_columns(), [*RECORDING_COLUMNS, *QUANTITIES]
    _write_csv(path, cols, groups)
    _write_csv(rec_path, rcols, rows)
    unit_rows = [{"file": p.name, "column": c, "unit": u, "description": d}
                 for p, cs in ((path, cols), (rec_path, rcols)) for c, u, d in units(cs)]
    _write_csv(unit_path, ["file", "column", "unit", "description"], unit_rows)
    written = [path, rec_path, unit_path]
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return written, "pyarrow is not installed: no Parquet written (pip install pyarrow); the CSV holds the same"
    for p, cs, rs in ((path.with_suffix(".parquet"), cols, groups),
                      (rec_path.with_suffix(".parquet"), rcols, rows)):
        _write_parquet(p, cs, rs)
        written.append(p)
    return written, ""
