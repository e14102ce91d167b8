"""Reconstruction runs: named by their settings, one writer for reconstruct and reprocess, settings
that persist, and ground truth only when given (labkit.analysis.runs, labkit.analysis.evaluate)."""

import json

import numpy as np
import pytest

from labkit.analysis.reconstruct import reconstruct
from labkit.analysis.runs import RunSpec, differences, runs_of
from labkit.errors import LabkitError
from labkit.io.session import Session
from labkit.recon.evaluate import TruthError, load_truth_file
from labkit.synth.camera import CameraSettings, record_impact, truth_path_for
from labkit.synth.impact import sequence_for

FRAMES = (50, 54)  # after contact: the drop is in view
RES = 32


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=56, pre_trigger_frames=50)
    return record_impact(d / "drop", sequence_for("flat"), st, seed=2), st


def _session(tmp_path, export, name="s.h5", scale=True):
    hp, st = export
    s = Session.create(tmp_path / name)
    if scale:
        s.write_group("calibration/scale", {}, {"mm_per_px": st.mm_per_px})
    rid, _ = s.add_recording(hp, {"substrate": "SiOx", "alpha_deg": 0.0})
    return s, rid


def test_other_settings_start_a_new_run_and_say_how_it_differs(export, tiny_model, tmp_path):
    s, rid = _session(tmp_path, export)
    a = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES, carve=False)[rid]
    b = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES)[rid]
    assert a["run"] != b["run"] and sorted(runs_of(s, rid)) == sorted([a["run"], b["run"]])
    assert a["frames"] == b["frames"] == 4  # the second run redid every frame: none borrowed from the first
    assert any("options.carve: false -> true" in n for n in b["notes"]), b["notes"]
    # the same settings again resume the same run and store nothing
    c = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES)[rid]
    assert c["run"] == b["run"] and c["stored_now"] == 0
    _, attrs = s.read_group(f"reconstruction/{rid}/{b['run']}")
    spec = attrs["spec"]  # structured attributes read back as dicts
    assert spec["options"]["carve"] is True and spec["mm_per_px"] == pytest.approx(export[1].mm_per_px)
    assert RunSpec.from_dict(spec).name == b["run"]  # the name follows from the stored spec alone


def test_differences_names_nested_settings():
    assert differences({"options": {"carve": True, "resolution": 64}, "mm_per_px": 0.02},
                       {"options": {"carve": False, "resolution": 64}, "mm_per_px": 0.02}) == [
        "options.carve: false -> true"]


def test_a_scale_given_once_is_kept_with_the_recording(export, tiny_model, tmp_path):
    s, rid = _session(tmp_path, export, scale=False)
    with pytest.raises(LabkitError, match="scale"):
        reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES)
    first = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES, mm_per_px=0.04)[rid]
    again = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES)[rid]  # no scale given: the stored one
    assert again["run"] == first["run"] and again["stored_now"] == 0
    assert "reconstruct" in first["mm_per_px_source"]


def test_no_truth_is_read_from_beside_the_export(export, tiny_model, tmp_path):
    hp, _ = export
    assert truth_path_for(hp).exists()  # the simulated camera wrote one
    s, rid = _session(tmp_path, export)
    summ = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES)[rid]
    rows, _ = s.read_group(f"reconstruction/{rid}/{summ['run']}")
    assert np.isnan(rows["true_volume_mm3"]).all() and summ["mean_iou"] is None
    given = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES, truth=truth_path_for(hp), carve=False)[rid]
    rows, _ = s.read_group(f"reconstruction/{rid}/{given['run']}")
    assert np.isfinite(rows["true_volume_mm3"]).all() and given["mean_iou"] is not None


def test_truth_files_are_checked(export, tmp_path):
    hp, _ = export
    foreign = tmp_path / "other.truth.json"
    foreign.write_text(json.dumps({"volume": 4.2, "frames": [{"t": 0}]}))  # another program's sidecar
    with pytest.raises(TruthError, match="not a labkit truth file"):
        load_truth_file(foreign)
    good = json.loads(truth_path_for(hp).read_text())
    good["frames"][3]["volume_mm3"] = -1.0
    bad = tmp_path / "neg.truth.json"
    bad.write_text(json.dumps(good))
    with pytest.raises(TruthError, match=r"frames\.3\.volume_mm3"):
        load_truth_file(bad)
    (tmp_path / "junk.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(TruthError, match="not JSON"):
        load_truth_file(tmp_path / "junk.json")


def test_truth_of_another_recording_is_refused(export, tiny_model, tmp_path):
    hp, _ = export
    other = json.loads(truth_path_for(hp).read_text())
    for f in other["frames"]:
        f["t_s"] += 0.01  # the same frames, 10 ms later: another recording
    p = tmp_path / "shifted.truth.json"
    p.write_text(json.dumps(other))
    s, rid = _session(tmp_path, export)
    with pytest.raises(TruthError, match="belongs to another recording"):
        reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES, truth=p)


def test_evaluate_a_stored_run_later(export, tiny_model, tmp_path):
    from labkit.analysis.evaluate import evaluate_run

    hp, _ = export
    s, rid = _session(tmp_path, export)
    summ = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES, out_dir=tmp_path / "m")[rid]
    res = evaluate_run(s, rid, truth_path_for(hp), samples=16)
    assert res["frames"] == 4 and res["frames_with_truth"] == 4
    assert res["frames_evaluated"] == summ["reconstructed"] > 0
    assert 0.0 <= res["mean_iou"] <= 1.0 and res["mean_abs_volume_error"] >= 0
    rows, attrs = s.read_group(res["where"])
    assert list(rows["frame"]) == list(range(*FRAMES)) and attrs["truth_sha256"] == res["truth_sha256"]
    # the run itself is unchanged: evaluation is a separate group, which the run's summary reads
    run_rows, _ = s.read_group(f"reconstruction/{rid}/{summ['run']}")
    assert np.isnan(run_rows["true_volume_mm3"]).all()
    from labkit.analysis.runs import summarize_run

    later = summarize_run(s, summ["where"])
    assert later["mean_iou"] == pytest.approx(res["mean_iou"]) and "labkit evaluate" in later["iou_source"]


def test_simulated_is_decided_per_recording_from_the_camera_name(export, tmp_path):
    """Only the simulated camera's own exports get the synthetic sensor's crosstalk and dark level:
    not an export written with labkit's public writer, not a real recording in a simulated rig's session."""
    import yaml

    from labkit.analysis.session_ops import crosstalk_with_source, is_simulated
    from labkit.io import photron

    hp, _ = export
    frames = np.full((3, 32, 48), 900, np.uint16)
    mine = photron.write(tmp_path / "rewritten", frames, fps=5000, bit_depth=12)  # e.g. a real sequence re-exported
    s = Session.create(tmp_path / "s.h5", rig_yaml=yaml.safe_dump({"simulated": True}))
    sim, _ = s.add_recording(hp)
    other, _ = s.add_recording(mine)
    assert is_simulated(s, sim) and not is_simulated(s, other)
    assert crosstalk_with_source(s, sim)[2] == "synthetic sensor (simulated camera)"
    assert "synthetic" not in crosstalk_with_source(s, other)[2]  # a mono export: no matrix, no synthetic dark


@pytest.mark.parametrize("commit_every_s", [0.0, 0.3])
def test_a_killed_reconstruct_resumes_with_nothing_lost_or_doubled(export, tiny_model, tmp_path, commit_every_s):
    """kill -9 a reconstruction at seeded moments (between and inside frame commits; a commit per
    frame, and several frames per commit), then resume: every frame stored once, each whole, and
    the run's summary counts them all."""
    import random
    import sys
    import textwrap
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from killing import kill_writer

    s, rid = _session(tmp_path, export)
    frames = (48, 56)
    script = textwrap.dedent(f"""
        from labkit.analysis import runs
        from labkit.analysis.reconstruct import reconstruct
        from labkit.io.session import Session
        runs.COMMIT_EVERY_S = {commit_every_s}
        reconstruct(Session({str(s.path)!r}), [{rid!r}], {str(tiny_model)!r}, "C", {RES}, frames={frames},
                    on_frame=lambda r, fr: print(fr.index, flush=True))
        """)
    rng = random.Random(7)
    stored_before = 0
    for _ in range(3):
        kill_writer(script, rng.uniform(0.0, 0.6))
        runs = runs_of(s, rid)
        if runs:
            st = s.frame_status(f"reconstruction/{rid}/{runs[0]}")
            assert st.clean, st  # never half a frame, never a frame twice
            assert len(st.complete) >= stored_before
            stored_before = len(st.complete)
    summ = reconstruct(s, [rid], tiny_model, "C", RES, frames=frames)[rid]
    st = s.frame_status(summ["where"])
    assert st.clean and st.complete == set(range(*frames))
    assert summ["complete"] and summ["frames"] == 8 and summ["stored_now"] == 8 - stored_before


def test_reconstruct_gathers_frames_into_timed_commits_and_keeps_them_on_ctrl_c(export, tiny_model, tmp_path,
                                                                                monkeypatch):
    """`RunWriter.add` commits the first frame at once and then one transaction per COMMIT_EVERY_S;
    an interruption commits what was buffered, so every frame reported is stored whole."""
    from labkit.analysis import runs
    from labkit.analysis.reconstruct import RunInterrupted

    monkeypatch.setattr(runs, "COMMIT_EVERY_S", 3600.0)
    commits = []
    real = Session.store_frames

    def counting(self, where, frames, run_attrs=None):
        if frames:
            commits.append(len(frames))
        return real(self, where, frames, run_attrs)

    monkeypatch.setattr(Session, "store_frames", counting)
    s, rid = _session(tmp_path, export)
    summ = reconstruct(s, [rid], tiny_model, "C", RES, frames=FRAMES)[rid]
    assert commits == [1, 3] and summ["stored_now"] == 4
    assert s.frame_status(summ["where"]).complete == set(range(*FRAMES))

    commits.clear()
    s2, rid2 = _session(tmp_path, export, name="s2.h5")
    seen = []

    def stop_at_third(r, fr):
        seen.append(fr.index)
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted):
        reconstruct(s2, [rid2], tiny_model, "C", RES, frames=FRAMES, on_frame=stop_at_third)
    where = f"reconstruction/{rid2}/{runs_of(s2, rid2)[0]}"
    st = s2.frame_status(where)
    assert st.clean and st.complete == set(seen) and commits == [1, 2]
