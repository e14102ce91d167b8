"""Exports matched to their drops: stale or foreign exports are left alone, labels
survive interruptions, and real processes killed with SIGKILL at random points resume to exactly
one recording per drop with its own label and no leftover partial files."""

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from labkit import capture
from labkit.config import load_rig
from labkit.errors import LabkitError
from labkit.hardware.rig import open_rig
from labkit.io.photron_write import MrawWriter
from labkit.io.session import Session
from labkit.protocol.runner import Runner
from labkit.protocol.schema import load_protocol

ROOT = Path(__file__).resolve().parents[1]


def _rig_file(tmp_path, **extra):
    data = {"name": "resume rig", "simulated": True,
            "dispenser": {"timeout_s": 0.4, "drop": {"step_ul": 1.6, "rate_ul_s": 20.0, "max_ul": 15}},
            "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1, "settle_s": 0.0,
                       "export_timeout_s": 10},
            "simulation": {"camera_mode": "fast", "frames": 12, "pre_trigger_frames": 6}}
    data.update(extra)
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _proto(tmp_path, drops=5):
    p = tmp_path / "proto.yaml"
    p.write_text(f"name: labelled\nsteps:\n  - campaign: {{substrates: [SiOx], alphas_deg: [0, 45], drops: {drops}}}\n")
    return p


def _runner(tmp_path, session, resume=False):
    rig = open_rig(load_rig(_rig_file(tmp_path)))
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"
    return Runner(load_protocol(_proto(tmp_path)), rig, session, resume=resume, confirm=lambda m: None,
                  log=lambda m: None), rig


def _check_labels(session, drops=5):
    recs = session.recordings()
    steps = [r["protocol_step"] for r in recs]
    want = [f"steps[0].campaign.SiOx.alpha{a}.rep0.drop{k}" for a in (0, 45) for k in range(drops)]
    assert sorted(steps) == sorted(want), steps  # each drop exactly once
    for r in recs:  # and with its own label
        alpha = int(r["protocol_step"].split(".alpha")[1].split(".")[0])
        k = int(r["protocol_step"].rsplit("drop", 1)[1])
        assert r["alpha_deg"] == alpha and r["drop_index"] == k + (drops if alpha == 45 else 0)


def _foreign_export(folder: Path, name: str, w=64, h=32, fps=5000.0, frames=4):
    folder.mkdir(parents=True, exist_ok=True)
    with MrawWriter(folder / name, w, h, bit_depth=12, color="Mono", fps=fps, camera="another camera") as wr:
        for _ in range(frames):
            wr.append(np.zeros((h, w), np.uint16))


def test_stale_and_foreign_exports_are_reported_and_left_alone(tmp_path):
    _foreign_export(tmp_path / "exports", "drop_0000")  # there before the run, another camera
    # a minute old: written just before the run, the first trigger can follow within the 50 ms
    # clock tolerance of the stale rule and the export is then refused as foreign, not as stale
    old = time.time() - 60.0
    for f in (tmp_path / "exports").glob("drop_0000.*"):
        os.utime(f, (old, old))
    s = Session.create(tmp_path / "s.h5")
    runner, rig = _runner(tmp_path, s)
    logged = []
    runner.log = logged.append
    runner.run()
    rig.close()
    _check_labels(s)
    names = {Path(r["header_path"]).name for r in s.recordings()}
    assert not any(n.startswith("drop_0000.") for n in names)
    assert (tmp_path / "exports" / "drop_0000.cihx").exists()  # left alone
    assert any("drop_0000" in m and "stale" in m for m in logged), logged


def test_export_that_does_not_fit_the_armed_camera_is_not_taken(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    runner, rig = _runner(tmp_path, s)
    sim = rig.simulation
    real = sim.camera.trigger

    def foreign_first(*a, **kw):  # another camera writes into the folder right after the trigger
        # complete before the drop's own export starts, so the scan sees it whatever the load
        _foreign_export(tmp_path / "exports", f"other_{time.monotonic_ns()}")
        return real(*a, **kw)
    sim.camera.trigger = foreign_first
    logged = []
    runner.log = logged.append
    runner.run()
    rig.close()
    _check_labels(s)
    assert any("does not fit the armed camera (64x32 px, armed 48x40" in m for m in logged)


def test_interrupt_then_resume_keeps_every_label(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    for stop_at in (3, 6):
        runner, rig = _runner(tmp_path, s, resume=stop_at != 3)

        def interrupt(k, n, uid, stop_at=stop_at):
            if k == stop_at:
                raise KeyboardInterrupt
        runner.progress = interrupt
        with pytest.raises(LabkitError, match="interrupted"):
            runner.run()
        rig.close()
    runner, rig = _runner(tmp_path, s, resume=True)
    runner.run()
    rig.close()
    _check_labels(s)


CHILD = textwrap.dedent("""
    import sys
    import simulators
    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from labkit.io.session import Session
    from labkit.protocol.runner import Runner
    from labkit.protocol.schema import load_protocol
    rig_file, proto_file, session_file = sys.argv[1:4]
    s = Session.create(session_file, exist_ok=True)
    rig = open_rig(load_rig(rig_file))
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"
    resume = any(e.get("event") == "run_start" for e in s.journal())
    Runner(load_protocol(proto_file), rig, s, resume=resume, confirm=lambda m: None, log=lambda m: None).run()
    rig.close()
    print("DONE")
""")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sigkill_at_random_points_then_resume(tmp_path, seed):
    rng = random.Random(seed)
    child = tmp_path / "child.py"
    child.write_text(CHILD)
    args = [sys.executable, str(child), str(_rig_file(tmp_path)), str(_proto(tmp_path, 3)), str(tmp_path / "s.h5")]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    kills = 0
    for attempt in range(12):
        proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        if kills < 2:
            try:
                proc.wait(timeout=rng.uniform(1.6, 3.0))  # ~1.5 s of imports, then drops
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
                continue
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err.decode()[-2000:]
        assert b"DONE" in out
        break
    else:
        pytest.fail("the run never completed")
    s = Session(tmp_path / "s.h5")
    _check_labels(s, 3)
    assert not list((tmp_path / "exports").glob("*.part"))
    assert not list(tmp_path.glob(".*.txn"))
    assert kills >= 1


def test_rig_file_frames_are_what_a_real_camera_export_must_have(tmp_path):
    """camera.frames arms the frame count for real cameras; on the simulated rig it must agree with
    the simulated camera's, and an export with another count is named as not fitting."""
    p = tmp_path / "real.yaml"
    p.write_text(yaml.safe_dump({"name": "real", "camera": {"export_folder": "exports", "width": 64, "height": 32,
                                                             "fps": 5000, "frames": 8}}))
    rig = open_rig(load_rig(p))
    assert rig.camera_frames == 8
    rig.close()
    armed = capture.Armed(64, 32, 5000.0, 8)
    _foreign_export(tmp_path / "exports", "short", frames=4)
    from labkit.io import photron
    assert armed.mismatch(photron.open(tmp_path / "exports" / "short.cihx").header) == "4 frames, armed 8"
    with pytest.raises(LabkitError, match=r"camera.frames = 8 but simulation.frames = 12: the simulated camera"):
        load_rig(_rig_file(tmp_path, camera={"export_folder": "exports", "width": 48, "height": 40, "frames": 8}))
    assert load_rig(p, simulate=True).simulation.frames == 8  # --simulate on the real file: the camera's count


@pytest.mark.parametrize("direction", ["+Z", "-Z"])
def test_the_simulated_rig_is_wired_as_the_rig_file_says(tmp_path, direction):
    """dispenser.syringe.push_direction reaches the simulated syringe: either wiring pushes liquid out."""
    from labkit.config import RigConfig
    from labkit.demo import demo_rig
    from labkit.hardware.rig import open_rig

    d = demo_rig(tmp_path, 8).model_dump()
    d["dispenser"]["syringe"]["push_direction"] = direction
    rig = open_rig(RigConfig.model_validate(d)).connect()
    try:
        rig.dispenser.dispense(1.0, 2.0)
        assert rig.simulation.grbl.syringe.push_sign == (1 if direction == "+Z" else -1)
        assert rig.simulation.grbl.syringe.pendant_ul == pytest.approx(1.0, abs=0.01)  # pushed out, not sucked in
    finally:
        rig.close()
