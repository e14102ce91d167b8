"""The rig's fault matrix as a table: every fault kind x every serial device of the simulated rig
(GRBL dispenser, pulse generator, NE-1000 pump), the camera's faults and the scenarios, each
followed by --resume (simulators.fault_matrix). Prints the table, writes
benchmarks/results/rig_faults.json.

    python benchmarks/rig_faults.py [--faults a,b] [--devices dispenser,leds]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from simulators.fault_matrix import CASES, run_case  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faults", help="comma-separated fault kinds (default: every one that applies)")
    ap.add_argument("--devices", help="comma-separated devices (default: dispenser, leds, camera)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rig_faults.json"))
    args = ap.parse_args(argv)
    rows = []
    t0 = time.monotonic()
    for device, fault in CASES:
        if (args.devices and device not in args.devices.split(",")) or (args.faults and fault not in args.faults.split(",")):
            continue
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(run_case(tmp, device, fault))
    cols = ["device", "fault", "outcome", "motion_stopped", "leds_off", "message_true", "claims_motion_stopped",
            "claims_leds_off", "recordings_before_resume", "each_drop_once", "labels_ok", "seconds_to_stop",
            "seconds_total"]
    short = {"motion_stopped": "stopped", "leds_off": "LEDs off", "message_true": "msg true",
             "claims_motion_stopped": "says stopped", "claims_leds_off": "says off",
             "recordings_before_resume": "kept", "each_drop_once": "once", "labels_ok": "labels",
             "seconds_to_stop": "t stop s", "seconds_total": "t total s"}
    for r in rows:
        r["outcome"] = "stopped" if r["stopped_by"] == "LabkitError" else "went on"
    head = [short.get(c, c) for c in cols]
    widths = [max(len(h), *(len(str(r[c])) for r in rows)) for h, c in zip(head, cols)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    for r in rows:
        print("  ".join(str(r[c]).ljust(w) for c, w in zip(cols, widths)))
    ok = all(r["injected"] and (r["stopped_by"] == "LabkitError") == r["expect_stop"] and r["motion_stopped"] and r["leds_off"] and r["message_true"] and r["each_drop_once"] and r["labels_ok"]
             and r["one_line"] for r in rows)
    print(f"\n{len(rows)} cases, all safe and resumed correctly: {ok}  ({time.monotonic() - t0:.0f} s)")
    for r in rows:
        print(f"- {r['device']}/{r['fault']}: {r['message'][:220]}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"cases": rows, "all_ok": ok}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
