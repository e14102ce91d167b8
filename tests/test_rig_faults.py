"""The rig's fault matrix: every fault kind x every serial device of the simulated
rig (the NE-1000 pump as a second dispenser), the camera's faults and four scenarios (an alarm
whose first reset is discarded, Ctrl-C in a long prime, a garbled status report, a closed
terminal at a prompt), each followed by a resumed run (simulators.fault_matrix; the table:
benchmarks/rig_faults.py)."""

import pytest

from simulators.fault_matrix import CASES, DROPS, run_case


@pytest.mark.parametrize("device,fault", CASES)
def test_fault_then_resume(tmp_path, device, fault):
    r = run_case(tmp_path, device, fault)
    assert r["injected"], r  # the fault really happened during the run
    if r["expect_stop"]:
        assert r["stopped_by"] == "LabkitError" and r["one_line"], r
    else:  # a fault the driver recovers from: the run goes on to the end, nothing to resume
        assert r["stopped_by"].startswith("completed") and r["one_line"], r
        assert r["recordings_before_resume"] == DROPS
    assert r["motion_stopped"] and r["leds_off"], r  # in the simulators' own state
    assert r["message_true"], r["message"]  # it claims nothing it did not confirm
    assert r["recordings_before_resume"] >= 1  # the drop done before the fault is kept
    assert not r["resume_error"], r["resume_error"]
    assert r["each_drop_once"] and r["labels_ok"], r
    assert len(r['message']) < 600
