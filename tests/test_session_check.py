"""`labkit session check` and `session list` on good and broken session files (labkit.analysis.session_check)."""

import json

import h5py
import numpy as np
from click.testing import CliRunner

from labkit.analysis.session_check import check_session
from labkit.cli import cli
from labkit.io.session import Session

WHERE = "reconstruction/rec_00001/run"


def _session(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    s.store_frames(WHERE, [({"frame": i, "ok": True, "reason": "", "volume_mm3": 4.0},
                            {"in_plane_xz": np.zeros((4, 2))}, None) for i in range(5)],
                   run_attrs={"frames_requested": [0, 8]})
    return s


def test_a_clean_file_has_only_the_old_run_warning(tmp_path):
    s = _session(tmp_path)
    problems = check_session(s)
    assert [p.level for p in problems] == ["warning"] and "no spec" in problems[0].what
    r = CliRunner().invoke(cli, ["session", "check", str(s.path)])
    assert r.exit_code == 0 and "0 error(s), 1 warning(s)" in r.output


def test_broken_files_are_named(tmp_path):
    s = _session(tmp_path)
    with h5py.File(s.path, "r+") as f:  # what another program could do to the file
        cg = f[f"{WHERE}_contours"]
        for k in ("frame", "mesh", "in_plane_xz_index"):  # frame 4 loses its sections
            cg[k].resize((4,) + cg[k].shape[1:])
        cg["in_plane_xz_index"][0] = (0, 99)  # and frame 0's point past the stored points
        del f[WHERE]["volume_mm3"].attrs["units"]
        f[WHERE].attrs["spec"] = "json:{not json"
        f.create_dataset("recordings/x", data=[1])
    problems = {(p.level, p.where, p.what.split(":")[0]) for p in check_session(s)}
    assert ("error", WHERE, "partial frames (a row without sections)") in problems
    assert ("error", f"/{WHERE}/volume_mm3", "dataset without a 'units' attribute") in problems
    assert ("error", f"{WHERE}_contours/in_plane_xz_index", "rows outside the 20 points of in_plane_xz") in problems
    assert any(lvl == "error" and "not JSON" in what for lvl, _, what in
               {(p.level, p.where, p.what) for p in check_session(s)})
    r = CliRunner().invoke(cli, ["session", "check", str(s.path), "--json"])
    assert r.exit_code == 1 and "error(s)" in str(r.exception)
    assert len(json.loads(r.output)["problems"]) >= 3


def test_list_shows_incomplete_runs_and_no_sentinels(tmp_path):
    from labkit.io import photron

    s = _session(tmp_path)
    hp = photron.write(tmp_path / "drop", np.full((3, 16, 16), 500, np.uint16), fps=1000, bit_depth=12)
    s.add_recording(hp)  # no alpha, no drop index: stored as absent, listed as blank
    r = CliRunner().invoke(cli, ["session", "list", str(s.path), "--json"])
    assert r.exit_code == 0, r.output
    rec = json.loads(r.output)[0]
    assert rec["alpha_deg"] is None and rec["drop_index"] is None
    assert rec["runs"] == [{"run": "run", "frames": 5, "frames_expected": 8, "frames_missing": 3,
                            "complete": False}]
    r = CliRunner(env={"COLUMNS": "200"}).invoke(cli, ["session", "list", str(s.path)])
    assert "run: 5/8 (incomplete)" in r.output and "nan" not in r.output and " -1 " not in r.output
