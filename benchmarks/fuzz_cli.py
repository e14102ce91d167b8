"""Fuzz labkit as a careless user or an attacker would: seeded mutations, each run as a real process.

    python benchmarks/fuzz_cli.py --photron 150 --protocol 100 --rig 60
    python benchmarks/fuzz_cli.py --labkit-root /tmp/other_checkout --label before

The mutated inputs come from tests/fuzzing.py (real Photron headers from tests/data/photron, the
shipped protocols/*.yaml and rig file, plus FIFOs, /dev/urandom, folders, image sequences that
disagree with their header). Each case runs in its own process, under a wall-clock timeout and an
address-space limit:

- photron/inspect: `python -m labkit.cli inspect HEADER`
- photron/api:     `photron.open(HEADER)` and its first and last frame, in a fresh interpreter
- protocol/dry-run: `labkit run PROTOCOL --rig rig_simulated.yaml --dry-run`
- rig/dry-run:     `labkit run drop_series.yaml --rig RIG --dry-run`
- images/inspect:  `labkit inspect FOLDER` on a damaged image folder (opens it)
- images/api:      `images.open(FOLDER)` and every frame read, in a fresh interpreter

Outcome classes: ok (exit 0), clean error (exit 1, one line on stderr, no traceback), traceback,
messy error (exit != 0 without a traceback but not one line), hang (timed out twice: after
--timeout, then after --retry-timeout), memory (MemoryError or killed under the limit), silent
wrong (exit 0 on an image folder whose damage must be refused: at open for inspect, at open or
read for the API). `--labkit-root` runs another checkout's labkit on the same cases (the
"before" figure). Prints a table and writes benchmarks/results/fuzz_cli[_LABEL].json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))
import fuzzing  # noqa: E402

# the Python API as a script uses it: a LabkitError is the expected refusal (printed as one line, exit 1)
API_SNIPPET = """
import sys
sys.path.insert(1, {tests!r})
from pathlib import Path
import fuzzing
from labkit.errors import LabkitError
try:
    fuzzing.{fn}(Path(sys.argv[1]))
except LabkitError as exc:
    print(f"error: {{exc}}", file=sys.stderr)
    sys.exit(1)
"""


def _limit(mem_bytes: int):
    def apply():
        resource.setrlimit(resource.RLIMIT_AS, (mem_bytes, mem_bytes))
    return apply


def classify(rc: int | None, err: str) -> str:
    if rc is None:
        return "hang"
    if "MemoryError" in err or rc in (-9, -11, -6):  # killed, or crashed when an allocation failed
        return "memory"
    if "Traceback" in err:
        return "traceback"
    if rc == 0:
        return "ok"
    if rc == 1 and len(err.strip().splitlines()) == 1:
        return "clean error"
    return "messy error"


def run_case(argv: list[str], env: dict, cwd: Path, timeout_s: float, mem_bytes: int,
             retry_timeout_s: float) -> tuple[str, str, float]:
    """(outcome, last stderr line, seconds); a case that times out is run once more with the longer
    `retry_timeout_s`, so that a slow start on a loaded machine is not counted as a hang."""
    t0 = time.perf_counter()
    for limit in (timeout_s, retry_timeout_s):
        try:
            p = subprocess.run(argv, capture_output=True, text=True, errors="replace", env=env, cwd=cwd,
                               timeout=limit, preexec_fn=_limit(mem_bytes), stdin=subprocess.DEVNULL)
            rc, err = p.returncode, p.stderr
            break
        except subprocess.TimeoutExpired:
            rc, err = None, ""
    outcome = classify(rc, err)
    last = err.strip().splitlines()[-1] if err.strip() else ""
    return outcome, last[:300], time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photron", type=int, default=150, help="mutated Photron headers (each run twice: CLI, API)")
    ap.add_argument("--protocol", type=int, default=100, help="mutated protocol YAMLs")
    ap.add_argument("--rig", type=int, default=60, help="mutated rig YAMLs")
    ap.add_argument("--images", type=int, default=0, help="damaged image folders (each run twice: CLI, API)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--labkit-root", type=Path, default=ROOT, help="checkout whose labkit is run")
    ap.add_argument("--label", default="", help="suffix of the JSON file (e.g. before/after)")
    ap.add_argument("--timeout", type=float, default=15.0, help="seconds per case before it is retried")
    ap.add_argument("--retry-timeout", type=float, default=60.0,
                    help="seconds of the retry of a timed-out case before it counts as a hang")
    ap.add_argument("--mem-mb", type=int, default=2048, help="address-space limit per case, MiB")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)

    root = args.labkit_root.resolve()
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1", COLUMNS="200")
    work = Path(tempfile.mkdtemp(prefix="labkit_fuzz_"))
    jobs = []  # (corpus/mode, case, argv)
    py = sys.executable
    for c in fuzzing.photron_cases(work / "photron", args.photron, args.seed):
        jobs.append(("photron/inspect", c, [py, "-m", "labkit.cli", "inspect", str(c.path)]))
        jobs.append(("photron/api", c, [py, "-c", API_SNIPPET.format(tests=str(ROOT / "tests"), fn="api_photron"),
                                         str(c.path)]))
    for c in fuzzing.protocol_cases(work / "protocol", args.protocol, args.seed):
        jobs.append(("protocol/dry-run", c, [py, "-m", "labkit.cli", "run", str(c.path), "--rig", str(c.rig),
                                             "--dry-run"]))
    for c in fuzzing.rig_cases(work / "rig", args.rig, args.seed):
        jobs.append(("rig/dry-run", c, [py, "-m", "labkit.cli", "run", str(fuzzing.PROTOCOLS / "drop_series.yaml"),
                                        "--rig", str(c.path), "--dry-run"]))
    for c in fuzzing.image_folder_cases(work / "images", args.images, args.seed):
        jobs.append(("images/inspect", c, [py, "-m", "labkit.cli", "inspect", str(c.path)]))
        jobs.append(("images/api", c, [py, "-c", API_SNIPPET.format(tests=str(ROOT / "tests"), fn="api_images"),
                                        str(c.path)]))
    print(f"{len(jobs)} processes, labkit from {root}, {args.jobs} at a time, "
          f"{args.timeout:g} s (retried with {args.retry_timeout:g} s) and {args.mem_mb} MiB each", file=sys.stderr)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(lambda j: run_case(j[2], env, work, args.timeout, args.mem_mb * 2**20,
                                                  args.retry_timeout), jobs))
    wall = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)

    classes = ["ok", "clean error", "traceback", "messy error", "hang", "memory", "silent wrong"]
    table: dict[str, Counter] = defaultdict(Counter)
    failures = []
    for (mode, case, _), (outcome, last, seconds) in zip(jobs, results):
        must = getattr(case, "refuse", "")
        if outcome == "ok" and (must == "open" or (must == "read" and mode == "images/api")):
            outcome = "silent wrong"
        table[mode][outcome] += 1
        if outcome not in ("ok", "clean error"):
            failures.append({"mode": mode, "kind": case.kind, "note": case.note, "file": case.path.name,
                             "outcome": outcome, "last_line": last, "seconds": round(seconds, 2)})
    print(f"\n{'mode':18s} {'cases':>6s} " + " ".join(f"{c:>12s}" for c in classes))
    for mode, cnt in table.items():
        print(f"{mode:18s} {sum(cnt.values()):6d} " + " ".join(f"{cnt[c]:12d}" for c in classes))
    by_kind = Counter((f["mode"], f["kind"], f["outcome"]) for f in failures)
    if by_kind:
        print("\nnot clean, by input class:")
        for (mode, kind, outcome), n in sorted(by_kind.items()):
            print(f"  {mode:18s} {kind:16s} {outcome:12s} {n}")
    print(f"\n{wall:.0f} s wall on {os.cpu_count()} cores ({platform.node()})")

    out = ROOT / "benchmarks" / "results" / f"fuzz_cli{'_' + args.label if args.label else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "labkit_root": str(root), "seed": args.seed, "counts": {"photron": args.photron, "protocol": args.protocol,
                                                                  "rig": args.rig, "images": args.images},
        "timeout_s": args.timeout, "retry_timeout_s": args.retry_timeout, "load_avg": os.getloadavg(), "mem_mb": args.mem_mb, "wall_s": round(wall, 1), "cpus": os.cpu_count(),
        "table": {m: dict(c) for m, c in table.items()}, "failures": failures}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
