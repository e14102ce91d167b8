"""Benchmark: Photron reads in a fresh process, import included — labkit vs pyMRAW, same run.

Every measurement is a whole new Python process (`python -c ...`), timed from spawn to exit, so
imports, numba cache loads and thread-pool start-up all count, as they do for `labkit inspect`
or a worker's first frame. Two tasks on one large 12-bit export written by labkit's writer:

    first frame   labkit: photron.open(p)[0]; pyMRAW: load_video(p)[0][0] (pyMRAW decodes the
                  whole 12-bit file to give any frame)
    whole file    labkit: photron.open(p)[:]; pyMRAW: load_video(p)

Readers alternate, `--repeats` times each; the table gives medians and the ratio pyMRAW / labkit
(> 1: labkit faster). Each process prints a checksum of what it read; the two readers must agree.
An empty `python -c "import numpy"` process is timed too, as the floor. Writes
benchmarks/results/photron_cold.json.

    python benchmarks/bench_photron_cold.py [--mb 400] [--repeats 5] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
ROOT = HERE.parent

SCRIPTS = {
    ("labkit", "first frame"): "from labkit.io import photron; import sys\n"
                               "x = photron.open(sys.argv[1])[0]; print(int(x[::7, ::5].sum()))",
    ("pyMRAW", "first frame"): "import pyMRAW, sys\n"
                               "v, _ = pyMRAW.load_video(sys.argv[1]); x = v[0]; print(int(x[::7, ::5].sum()))",
    ("labkit", "whole file"): "from labkit.io import photron; import sys\n"
                              "x = photron.open(sys.argv[1])[:]; print(int(x[:, ::7, ::5].sum()))",
    ("pyMRAW", "whole file"): "import pyMRAW, sys\n"
                              "v, _ = pyMRAW.load_video(sys.argv[1]); print(int(v[:, ::7, ::5].sum()))",
    ("python + numpy", "floor"): "import numpy, sys; print(0)",
}


def make_export(folder: Path, mb: float) -> Path:
    """A 12-bit 1024 x 1024 export of about `mb` MB on disk, written by labkit (random 12-bit values)."""
    sys.path.insert(0, str(ROOT))
    from labkit.io import photron

    frames = max(2, int(mb * 1e6 / (1024 * 1024 * 1.5)))
    path = folder / "cold12"
    if (folder / "cold12.cihx").exists():
        return folder / "cold12.cihx"
    rng = np.random.default_rng(0)
    with photron.MrawWriter(path, 1024, 1024, bit_depth=12, fps=10000) as w:
        for _ in range(frames):
            w.append(rng.integers(0, 4096, (1024, 1024), dtype=np.uint16))
    return folder / "cold12.cihx"


def run_once(code: str, path: Path) -> tuple[float, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env, check=True)
    return time.perf_counter() - t, out.stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=float, default=400.0, help="Size of the export (MB).")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--folder", type=Path, default=Path(tempfile.gettempdir()) / "labkit_bench_cold")
    ap.add_argument("--keep", action="store_true", help="Keep the export for the next run.")
    a = ap.parse_args()
    a.folder.mkdir(parents=True, exist_ok=True)
    path = make_export(a.folder, a.mb)
    size = path.with_suffix(".mraw").stat().st_size
    for key, code in SCRIPTS.items():  # warm the page cache and numba's on-disk caches of both readers
        run_once(code, path)
    times: dict[tuple[str, str], list[float]] = {k: [] for k in SCRIPTS}
    sums: dict[tuple[str, str], set[str]] = {k: set() for k in SCRIPTS}
    for _ in range(a.repeats):
        for key, code in SCRIPTS.items():
            dt, out = run_once(code, path)
            times[key].append(dt)
            sums[key].add(out)
    for task in ("first frame", "whole file"):
        if sums[("labkit", task)] != sums[("pyMRAW", task)]:
            raise SystemExit(f"{task}: the readers disagree: {sums[('labkit', task)]} vs {sums[('pyMRAW', task)]}")
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"12-bit export {size / 1e6:.0f} MB ({path}), {a.repeats} fresh processes per cell, median wall time")
    print(f"{'task':<12} {'labkit s':>9} {'pyMRAW s':>9} {'pyMRAW/labkit':>14}")
    rows = {}
    for task in ("first frame", "whole file"):
        lk, pm = med[("labkit", task)], med[("pyMRAW", task)]
        rows[task] = {"labkit_s": lk, "pyMRAW_s": pm, "ratio_pyMRAW_over_labkit": pm / lk,
                      "labkit_all_s": times[("labkit", task)], "pyMRAW_all_s": times[("pyMRAW", task)]}
        print(f"{task:<12} {lk:>9.3f} {pm:>9.3f} {pm / lk:>14.2f}")
    floor = med[("python + numpy", "floor")]
    print(f"floor: python -c 'import numpy' {floor:.3f} s")
    out = {"export_bytes": size, "repeats": a.repeats, "floor_python_numpy_s": floor, "tasks": rows,
           "machine": f"{os.cpu_count()} cores (shared with other work: compare the ratios, not the seconds)"}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "photron_cold.json").write_text(json.dumps(out, indent=1))
    if not a.keep:
        for p in (path, path.with_suffix(".mraw")):
            p.unlink(missing_ok=True)


if __name__ == "__main__":
    main()
