"""The rig's fault matrix: every fault kind x every serial device of the simulated
rig, and the camera's faults, each followed by a resumed run (simulators.fault_matrix; the table:
benchmarks/rig_faults.py)."""

import pytest

from simulators.fault_matrix import CASES, DROPS, run_case


@pytest.mark.parametrize("device,fault", CASES)
def test_fault_then_resume(tmp_path, device, fault):
    r = run_case(tmp_path, device, fault)
    assert r["stopped_by"] == "LabkitError" and r["one_line"], r
    assert r["motion_stopped"] and r["leds_off"], r  # in the simulators' own state
    assert r["message_true"], r["message"]  # it claims nothing it did not confirm
    assert r["recordings_before_resume"] >= 1  # the drop done before the fault is kept
    assert not r["resume_error"], r["resume_error"]
    assert r["each_drop_once"] and r["labels_ok"], r
    assert len(r['message']) < 600
