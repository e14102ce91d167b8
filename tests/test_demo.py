"""`labkit demo` and `labkit demo --quick`: every step on the simulated rig, on a few frames.

The quick demo itself (30 frames at 64^3) takes under a minute; these tests run the same
pipeline on 8 frames (4 before contact) at 32^3, and the CLI's --quick mapping on top of it.
"""

from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner

from labkit.errors import LabkitError

TINY = {"frames": 8, "pre_trigger_frames": 4, "resolution": 32}


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    """A demo run on 8 frames at 32^3 with the bundled model: (output folder, summary, log lines)."""
    from labkit.demo import run_demo

    out = tmp_path_factory.mktemp("demo")
    lines = []
    summ = run_demo(out, log=lines.append, **TINY)
    return out, summ, lines


def test_tiny_demo_records_measures_reconstructs_and_plots(tiny_demo):
    from labkit.io.session import Session

    out, summ, lines = tiny_demo
    s = Session(out / "session.h5")
    recs = s.recordings()
    assert [r["id"] for r in recs] == ["rec_00001"] and summ["recording"] == "rec_00001"
    assert recs[0]["header"]["frames"] == 8 and recs[0]["header"]["start_frame"] == -4
    assert (out / recs[0]["header_path"]).exists()  # the simulated camera's Photron export
    # measured from the frames in flight, contact at the first frame after them
    assert summ["measurement"]["contact_frame"] == 4
    assert summ["measurement"]["V_GT_mm3"] == pytest.approx(4.70, rel=0.02)
    # the run is stored in the session, one row per frame, and evaluated against the camera's truth
    with h5py.File(s.path, "r") as f:
        runs = [k for k in f["reconstruction/rec_00001"] if not k.endswith("_contours")]
        assert runs == [summ["run"]] and "_r32_" in summ["run"]
        assert sorted(f[f"reconstruction/rec_00001/{summ['run']}/frame"][()].tolist()) == list(range(8))
    assert summ["frames"] == 8 and summ["resolution"] == 32
    assert summ["reconstructed"] > 0 and summ["mean_iou"] > 0.5
    assert (out / "volume.png").stat().st_size > 1000 and summ["plot"] == str(out / "volume.png")
    assert list((out / "meshes").rglob("*.ply"))
    # every step says what it did
    text = "\n".join(lines)
    for step in ("simulated rig: forming a drop", "(auto-confirmed)", "rec_00001 registered", "measured: V_GT",
                 "reconstructing 8 frames on a 32^3 grid with the bundled model"):
        assert step in text, step


def test_demo_again_continues_and_refuses_other_settings(tiny_demo):
    from labkit.demo import run_demo

    out, summ, _ = tiny_demo
    lines = []
    again = run_demo(out, log=lines.append, **TINY)  # nothing recorded or reconstructed anew
    assert again["run"] == summ["run"] and again["stored_now"] == 0
    assert not any("forming a drop" in m for m in lines)
    with pytest.raises(LabkitError, match=r"holds a demo recording of 8 frames \(4 before contact\), not 40 "
                                          r"\(15 before contact\): give another --out"):
        run_demo(out, frames=40, pre_trigger_frames=15, resolution=64, log=lambda m: None)


def test_quick_option_runs_the_demo_with_the_quick_settings(tiny_demo, monkeypatch, tmp_path):
    import labkit.demo
    from labkit.cli import cli
    from labkit.commands.demo import QUICK

    calls = []

    def fake_run_demo(out, case, alpha, frames, resolution, variant, model, log, progress, pre_trigger_frames):
        calls.append({"out": out, "frames": frames, "resolution": resolution,
                      "pre_trigger_frames": pre_trigger_frames})
        return tiny_demo[1]

    monkeypatch.setattr(labkit.demo, "run_demo", fake_run_demo)
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(cli, ["demo", "--quick"])
    assert r.exit_code == 0, r.output
    assert calls == [{"out": Path("labkit_demo_quick"), **QUICK}]
    assert QUICK == {"frames": 30, "pre_trigger_frames": 12, "resolution": 64}  # as the README says
    assert "quick demo done in" in r.output and "(30 frames at 64^3)" in r.output
    assert "the full demo (110 frames at 128^3, about a minute on 2 cores): labkit demo" in r.output
    r = CliRunner().invoke(cli, ["demo", "--quick", "--resolution", "32", "--frames", "24", "--out", "q"])
    assert r.exit_code == 0, r.output
    assert calls[-1] == {"out": Path("q"), "frames": 24, "resolution": 32, "pre_trigger_frames": 12}
    r = CliRunner().invoke(cli, ["demo", "--quick", "--frames", "20"])
    assert r.exit_code == 2 and "x>=22" in r.output and len(calls) == 2
