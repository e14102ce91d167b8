"""The per-drop judge (labkit.protocol.judge): checks on drawn frames, and repeat_bad on the simulated rig."""

import math
import textwrap

import numpy as np
import pytest

from labkit.errors import ConfigError
from labkit.protocol.judge import Thresholds, judge_frames
from labkit.protocol.schema import load_protocol

BG, DARK = 1000.0, 40.0
MM_PER_PX, FPS = 0.05, 2000.0


def _disc(H, W, cx, cy, r, ss=4):
    """Coverage (H, W) of a disc, antialiased by ss x ss supersampling."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    yy = np.arange(H)[:, None, None, None] + o[None, None, :, None]
    xx = np.arange(W)[None, :, None, None] + o[None, None, None, :]
    return (((xx - cx) ** 2 + (yy - cy) ** 2) <= r * r).mean((2, 3))


def _sequence(n=10, H=64, W=64, R=8.0, line=56, v=3.0, contact=6, satellite=False, smear=0.0, sigma=0.0):
    """Backlit frames (n, H, W) of a drop falling at v px/frame onto a dark substrate below `line`,
    touching it in frame `contact`; options: a satellite trailing it, a vertical smear of `smear` px
    (motion blur), a Gaussian blur of `sigma` px (defocus)."""
    from scipy import ndimage

    out = np.full((n, H, W), BG)
    for i in range(n):
        cy = line - R + 0.5 - v * (contact - i)
        shifts = np.linspace(-smear / 2, smear / 2, 9) if smear else [0.0]
        cover = np.mean([_disc(H, W, W / 2, cy + s, R) for s in shifts], 0)
        if satellite:
            cover = np.maximum(cover, _disc(H, W, W / 2, cy - 3.5 * R, 2.2))
        g = BG - (BG - DARK) * cover
        if sigma:
            g = ndimage.gaussian_filter(g, sigma)
        g[line:] = DARK
        out[i] = g
    return out


def _judge(frames, **kw):
    return judge_frames(frames, MM_PER_PX, FPS, line_row=56.0, **kw)


def test_clean_drop_passes_with_its_numbers():
    v = _judge(_sequence())
    assert v.ok, v.line()
    assert v.contact_frame == 6
    assert v.pre_frames_used == 5
    assert v.D0_mm == pytest.approx(16 * MM_PER_PX, rel=0.03)
    assert v.V_GT_uL == pytest.approx(math.pi / 6 * v.D0_mm ** 3, rel=1e-6)
    assert v.U0_m_s == pytest.approx(3 * MM_PER_PX * 1e-3 * FPS, rel=0.05)
    assert v.We > 0 and v.edge_side_px < 2.0 and abs(v.blur_px) < 1.0
    assert v.line().startswith(f"drop: D0 {v.D0_mm:.3f} mm, U0 ") and "contact frame 6: ok" in v.line()


def test_cut_by_top_border_fails():
    # a large drop falling fast in a short frame: its top is out of view until it lands
    v = judge_frames(_sequence(H=40, line=32, R=14, v=6.0), MM_PER_PX, FPS, line_row=32.0)
    assert "out_of_frame" in v.reasons and "top" in v.details["out_of_frame"]
    assert not v.ok and v.attrs()["judged_bad"].startswith("out_of_frame")


def test_satellite_fails():
    v = _judge(_sequence(satellite=True))
    assert v.reasons == ["satellite"], v.line()
    assert v.satellites == 1
    assert v.D0_mm == pytest.approx(16 * MM_PER_PX, rel=0.03)  # the main drop is still measured


def test_motion_blur_fails_and_is_told_from_defocus():
    v = _judge(_sequence(smear=6.0))
    assert v.reasons == ["motion_blur"], v.line()
    assert v.blur_px > Thresholds().max_blur_px and v.edge_side_px < Thresholds().max_edge_px
    f = _judge(_sequence(sigma=3.0))
    assert f.reasons == ["out_of_focus"], f.line()
    assert abs(f.blur_px) < 1.0


def test_empty_and_late_and_early_sequences_fail():
    empty = _sequence()
    empty[:, :56] = BG
    v = _judge(empty)
    assert v.reasons == ["no_drop"] and v.contact_frame == -1
    assert "BAD no_drop" in v.line()
    assert _judge(np.zeros((0, 8, 8))).reasons == ["no_drop"]
    late = _judge(_sequence(contact=1))
    assert "late_trigger" in late.reasons
    early = _judge(_sequence(contact=14))  # the clip ends before the drop lands
    assert early.reasons == ["no_contact"]


def test_static_speck_in_frame_zero_is_no_satellite():
    f = _sequence(n=14, contact=12)
    f[:, 5:8, 5:8] = DARK  # dust on the window: in every frame, frame 0 included
    v = _judge(f)
    assert v.ok, v.line()


def test_long_recording_is_sampled_not_read_whole(monkeypatch):
    from labkit.protocol import judge

    f = _sequence(n=400, v=0.5, contact=300, H=220, W=40, line=200, R=6)
    v = judge_frames(f, MM_PER_PX, FPS, line_row=200.0)
    assert v.ok and abs(v.contact_frame - 300) <= 2, v.line()
    assert v.frames_read < 60
    monkeypatch.setattr(judge, "SCAN_ALL_FRAMES", 10**6)  # every frame scanned: the same contact frame
    assert judge_frames(f, MM_PER_PX, FPS, line_row=200.0).contact_frame == v.contact_frame


def _proto(tmp_path, text):
    p = tmp_path / "p.yaml"
    p.write_text(textwrap.dedent(text))
    return load_protocol(p)


def test_repeat_bad_is_validated(tmp_path):
    with pytest.raises(ConfigError, match=r"steps\[0\]\.drop_series\.repeat_bad: Input should be greater"):
        _proto(tmp_path, "steps:\n  - drop_series: {drops: 1, repeat_bad: -1}\n")
    with pytest.raises(ConfigError, match="repeat_bad needs wait_export: true"):
        _proto(tmp_path, "steps:\n  - drop_series: {drops: 1, repeat_bad: 1, wait_export: false}\n")
    p = _proto(tmp_path, "steps:\n  - drop_series: {drops: 2}\n  - campaign: {substrates: [A], repeat_bad: 2}\n")
    assert p.steps[0].drop_series.repeat_bad == 0 and p.steps[1].campaign.repeat_bad == 2


def _run_simulated(tmp_path, text, drop_faults):
    """Run protocol `text` on the simulated rig (fast camera, 48x40 px, 12 frames) whose camera
    draws the flaws `drop_faults` ({export number: "satellite" | "late_trigger"}); (report, session, log)."""
    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from labkit.io.session import Session
    from labkit.protocol.plan import session_rig_yaml
    from labkit.protocol.runner import Runner
    from test_protocol import _rig_file

    cfg = load_rig(_rig_file(tmp_path))
    cfg.camera.export_timeout_s = 60  # a loaded machine may take a while to write the first export
    rig = open_rig(cfg)
    rig.dispenser.stall_s = 0.3
    rig.simulation.grbl.settings[122] = "1000.000"  # a brisk plunger keeps the test short
    rig.simulation.camera.drop_faults = drop_faults
    s = Session.create(tmp_path / "s.h5", name="judged", rig_yaml=session_rig_yaml(cfg))  # as labkit run does
    lines = []
    try:
        rep = Runner(_proto(tmp_path, text), rig, s, confirm=lambda m: None, log=lines.append).run()
    finally:
        rig.close()
    return rep, s, lines


def test_repeat_bad_on_the_simulated_rig(tmp_path):
    rep, s, lines = _run_simulated(tmp_path, "name: judged\nsteps:\n  - drop_series: {drops: 2, repeat_bad: 1}\n",
                                   {1: "satellite"})  # the first export shows a satellite
    recs = s.recordings()
    assert len(recs) == 3 and len(rep.recordings) == 3
    bad, again, second = recs
    assert bad["judged_bad"] == "satellite" and bad["judge_verdict"] == "bad" and rep.judged_bad == [bad["id"]]
    assert again["protocol_step"] == bad["protocol_step"] == "steps[0].drop_series.drop0"
    assert again["extra"]["attempt"] == 1 and again["extra"]["repeat_of"] == bad["id"]
    assert "judged_bad" not in again and again["judge_verdict"] == "good"
    assert second["protocol_step"] == "steps[0].drop_series.drop1" and second["judge_verdict"] == "good"
    for r in recs:  # the simulated drop: D0 of its detached volume, U0 of its fall (25 mm)
        assert r["judge_D0_mm"] == pytest.approx((6 * r["extra"]["pushed_ul"] / math.pi) ** (1 / 3), rel=0.15)
        assert r["judge_U0_m_s"] == pytest.approx(math.sqrt(2 * 9.81 * 0.025), rel=0.2)
        assert r["judge_units"]["D0_mm"] == "mm" and r["judge_We"] > 0
    assert sum("BAD satellite" in x for x in lines) == 1 and sum(": ok" in x for x in lines) == 2
    assert any("repeating the drop (1 of at most 1)" in x for x in lines)
    journal = s.journal()
    done = [e for e in journal if e.get("event") == "unit_done"]
    assert [e["unit"] for e in done] == ["steps[0].drop_series.drop0", "steps[0].drop_series.drop1"]
    assert done[0]["recording"] == again["id"]
    assert [(e["judged_bad"], e["reason"]) for e in journal if e.get("event") == "drop_repeat"] == \
        [(bad["id"], "satellite")]


def test_repeat_bad_gives_up_after_n_and_keeps_every_recording(tmp_path):
    rep, s, lines = _run_simulated(tmp_path, "name: judged\nsteps:\n  - drop_series: {drops: 2, repeat_bad: 1}\n",
                                   {1: "satellite", 2: "late_trigger"})
    recs = s.recordings()
    assert [r.get("judged_bad") for r in recs] == ["satellite", "late_trigger", None]
    assert [r["protocol_step"][-5:] for r in recs] == ["drop0", "drop0", "drop1"]
    assert recs[1]["judge_contact_frame"] < 3
    assert sum("repeating" in x for x in lines) == 1  # one repeat allowed, then the unit is done


def test_a_bad_drop_with_repeats_left_is_not_done_on_resume():
    from labkit.protocol.runner import Runner
    from labkit.protocol.schema import Protocol

    class Registered:  # a session whose journal lost the unit_done entries
        def __init__(self, recs):
            self.recs = recs

        def journal(self):
            return []

        def recordings(self):
            return self.recs

    proto = Protocol.model_validate({"steps": [{"drop_series": {"drops": 2, "repeat_bad": 1}}]})
    u0, u1 = "steps[0].drop_series.drop0", "steps[0].drop_series.drop1"
    bad = {"protocol_step": u0, "judged_bad": "satellite"}
    assert Runner(proto, None, Registered([bad])).done_units() == set()  # to be recorded again
    assert Runner(proto, None, Registered([bad, dict(bad)])).done_units() == {u0}  # its one repeat was used
    assert Runner(proto, None, Registered([bad, {"protocol_step": u1}])).done_units() == {u1}


def test_resume_after_an_interrupted_repeat_keeps_the_repeat_budget(tmp_path):
    """A campaign of 3 drops with repeat_bad: 1 interrupted between drop1's bad recording and its
    repeat: the resumed run records drop1 once more as its repeat (attempt 1), not as a fresh drop
    with a new budget, so the session holds 1 + 1 recordings of drop1 and one per good drop."""
    from labkit.config import load_rig
    from labkit.errors import LabkitError
    from labkit.hardware.rig import open_rig
    from labkit.io.session import Session
    from labkit.protocol.plan import session_rig_yaml
    from labkit.protocol.runner import Runner
    from test_protocol import _rig_file

    text = "name: judged\nsteps:\n  - campaign: {substrates: [A], alphas_deg: [0], drops: 3, repeat_bad: 1}\n"
    cfg = load_rig(_rig_file(tmp_path))
    cfg.camera.export_timeout_s = 60
    s = Session.create(tmp_path / "s.h5", name="judged", rig_yaml=session_rig_yaml(cfg))

    def runner(drop_faults, resume, log):
        rig = open_rig(cfg)
        rig.dispenser.stall_s = 0.3
        rig.simulation.grbl.settings[122] = "1000.000"
        rig.simulation.camera.drop_faults = drop_faults  # export numbers count on across runs (one folder)
        return Runner(_proto(tmp_path, text), rig, s, resume=resume, confirm=lambda m: None, log=log), rig

    def interrupt_at_repeat(line):
        if "repeating the drop" in line:
            raise KeyboardInterrupt  # Ctrl-C just before the repeat of drop1 is triggered
    r, rig = runner({2: "satellite"}, False, interrupt_at_repeat)
    with pytest.raises(LabkitError, match="interrupted"):
        r.run()
    rig.close()
    assert [x.get("judged_bad") for x in s.recordings()] == [None, "satellite"]
    lines = []
    r, rig = runner({3: "satellite"}, True, lines.append)  # the repeat is bad too: drop1 has used its budget
    try:
        rep = r.run()
    finally:
        rig.close()
    recs = s.recordings()
    steps = [x["protocol_step"].rsplit(".", 1)[1] for x in recs]
    assert steps == ["drop0", "drop1", "drop1", "drop2"], steps
    assert [x.get("judged_bad") for x in recs] == [None, "satellite", "satellite", None]
    assert recs[2]["extra"]["attempt"] == 1 and recs[2]["extra"]["repeat_of"] == recs[1]["id"]
    assert "attempt" not in recs[3]["extra"]
    assert len(rep.recordings) == 2 and rep.repeats == 1
    assert sum("repeating the drop (1 of at most 1)" in x for x in lines) == 1
    assert any("judged bad in an earlier run" in x for x in lines)
    rep_entries = [e for e in s.journal() if e.get("event") == "drop_repeat"]
    assert [(e["attempt"], e["judged_bad"], e.get("resumed", False)) for e in rep_entries] == \
        [(1, recs[1]["id"], True)]
