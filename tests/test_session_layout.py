"""Session file format 2: self-describing datasets, atomic per-frame results, repair of partial frames, strict JSON."""

import json
import shutil
import textwrap

import h5py
import numpy as np
import pytest

from labkit import jsonutil
from labkit.errors import SessionError
from labkit.io import photron
from labkit.io.session import FORMAT_VERSION, Session, _label

from killing import kill_writer


def _export(folder, name, n=3):
    return photron.write(folder / name, np.zeros((n, 8, 16), np.uint16), fps=7500, bit_depth=12)


def _every_dataset(f):
    out = []
    f.visititems(lambda name, obj: out.append((name, obj)) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_every_dataset_has_units_and_tables_have_columns(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    s.add_recording(_export(tmp_path, "a"), copy_frames=True)
    s.journal_append({"event": "run_start"})
    s.write_group("measurements/rec_00001", {"beta": np.ones((4, 2)), "contact_angles_deg": np.ones((4, 3))},
                  {"V_GT_mm3": 4.7})
    s.write_group("calibration/crosstalk", {"matrix": np.eye(3), "gains": np.ones(3)})
    s.store_frame("reconstruction/rec_00001/run", {"frame": 0, "t_s": 0.0, "ok": True, "reason": "",
                                                   "volume_mm3": 4.6},
                  {"in_plane_xz": np.zeros((6, 2)), "out_of_plane_yz": np.zeros((4, 2))}, mesh=tmp_path / "m.ply")
    with h5py.File(s.path, "r") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION == 3
        prov = json.loads(f.attrs["provenance"][5:])
        assert {"command_line", "labkit_version", "numpy_version", "torch_version"} <= set(prov)
        assert f.attrs["created"][-6] in "+-" and f.attrs["created"][-3] == ":"  # ISO offset +HH:MM
        names = []
        for name, ds in _every_dataset(f):
            names.append(name)
            assert "units" in ds.attrs and "description" in ds.attrs, name
        assert "journal" in names
        assert f["recordings/rec_00001/frames"].attrs["units"] == "DN"  # the external frame copy
        beta = f["measurements/rec_00001/beta"]
        assert list(beta.attrs["columns"]) == ["frame", "beta"] and list(beta.attrs["units"]) == ["1", "1"]
        ca = f["measurements/rec_00001/contact_angles_deg"]
        assert list(ca.attrs["columns"]) == ["frame", "left_deg", "right_deg"]
        assert f["reconstruction/rec_00001/run/volume_mm3"].attrs["units"] == "mm^3"
        assert f["reconstruction/rec_00001/run/t_s"].attrs["units"] == "s"
        assert f["reconstruction/rec_00001/run/ok"].dtype == bool
        cg = f["reconstruction/rec_00001/run_contours"]  # every frame's sections in one dataset each
        assert list(cg["in_plane_xz"].attrs["columns"]) == ["x_mm", "z_mm"] and cg["in_plane_xz"].shape == (6, 2)
        assert cg["in_plane_xz_index"][0].tolist() == [0, 6] and cg["out_of_plane_yz_index"][0].tolist() == [0, 4]
        assert list(cg["in_plane_xz_index"].attrs["columns"]) == ["start", "stop"]
        assert cg["frame"][()].tolist() == [0] and cg["mesh"].asstr()[0] == "m.ply"  # relative
        rec = f["recordings/rec_00001"].attrs
        assert rec["header_path"] == "a.cihx" and "header_path_abs" not in rec
        assert rec["frames_file"] == "s.frames/rec_00001.h5"


def test_session_moves_with_its_exports(tmp_path):
    """Paths are relative: a folder copied elsewhere still finds its exports."""
    (tmp_path / "a").mkdir()
    s = Session.create(tmp_path / "a" / "s.h5")
    s.add_recording(_export(tmp_path / "a", "x"))
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    shutil.rmtree(tmp_path / "a")
    s2 = Session(tmp_path / "b" / "s.h5")
    assert s2.export_path(s2.recording("rec_00001")) == tmp_path / "b" / "x.cihx"
    assert s2.find_recording(tmp_path / "b" / "x.cihx") == "rec_00001"


def test_format_1_absolute_paths_still_read(tmp_path):
    hp = _export(tmp_path, "x")
    s = Session.create(tmp_path / "sub" / "s.h5")
    s.add_recording(hp)
    with h5py.File(s.path, "r+") as f:  # what format 1 wrote
        f.attrs["format_version"] = 1
        g = f["recordings/rec_00001"]
        g.attrs["header_path"] = str(hp.resolve())
        g.attrs["header_path_abs"] = str(hp.resolve())
    s1 = Session(s.path)
    assert s1.export_path(s1.recording("rec_00001")) == hp.resolve()
    assert s1.find_recording(hp) == "rec_00001"
    rid, new = s1.add_recording(hp)
    assert (rid, new) == ("rec_00001", False)


def test_store_frame_is_idempotent(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    w = "reconstruction/rec_00001/run"
    s.store_frame(w, {"frame": 3, "ok": False, "reason": "no drop in the view", "volume_mm3": np.nan})
    s.store_frame(w, {"frame": 1, "ok": True, "reason": "", "volume_mm3": 2.0}, {"in_plane_xz": np.ones((2, 2))})
    n = s.store_frame(w, {"frame": 1, "ok": True, "reason": "", "volume_mm3": 2.5}, {"in_plane_xz": np.ones((4, 2))})
    assert n == 2
    arrays, _ = s.read_group(w)
    assert list(arrays["frame"]) == [3, 1] and list(arrays["volume_mm3"][1:]) == [2.5]
    assert list(arrays["reason"]) == ["no drop in the view", ""]
    assert s.sections(w, 1)["in_plane_xz"].shape == (4, 2) and s.sections(w, 3) is None
    st = s.frame_status(w)
    assert st.complete == {1, 3} and st.clean


def test_a_batch_of_frames_is_stored_as_the_frames_one_by_one(tmp_path):
    """store_frames (one resize and write per column) stores what store_frame does frame by frame:
    replacements, a frame given twice in a batch (the last wins), a column first seen mid-run,
    defaults for missing values of each type."""
    w = "reconstruction/rec_00001/run"
    first = [{"frame": 0, "ok": True, "reason": "", "volume_mm3": 1.0, "components": 1},
             {"frame": 1, "ok": False, "reason": "no drop in the view", "volume_mm3": np.nan}]
    batch = [({"frame": 2, "ok": True, "reason": "", "volume_mm3": 3.0, "detached": True, "note": "x"},
              {"in_plane_xz": np.full((4, 2), 2.0)}, None),
             ({"frame": 0, "ok": True, "reason": "", "volume_mm3": 1.5, "components": 2},
              {"in_plane_xz": np.ones((2, 2))}, None),
             ({"frame": 3, "ok": True, "reason": "", "volume_mm3": 4.0}, {"in_plane_xz": np.ones((6, 2))}, None),
             ({"frame": 2, "ok": True, "reason": "", "volume_mm3": 3.5, "detached": True, "note": "y"},
              {"in_plane_xz": np.full((8, 2), 2.0)}, None)]
    one, many = Session.create(tmp_path / "one.h5"), Session.create(tmp_path / "many.h5")
    for s in (one, many):
        for row in first:
            s.store_frame(w, row, {"in_plane_xz": np.zeros((2, 2))} if row["ok"] else None)
    for row, contours, mesh in batch:
        one.store_frame(w, row, contours, mesh)
    assert many.store_frames(w, batch) == 4
    a, b = one.read_group(w)[0], many.read_group(w)[0]
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
    assert list(b["frame"]) == [0, 1, 2, 3] and list(b["volume_mm3"][[0, 2, 3]]) == [1.5, 3.5, 4.0]
    assert list(b["note"]) == ["", "", "y", ""] and list(b["detached"]) == [False, False, True, False]
    assert list(b["components"]) == [2, 0, 0, 0]
    assert many.sections(w, 2)["in_plane_xz"].tolist() == np.full((8, 2), 2.0).tolist()
    for fr in range(4):
        x, y = one.sections(w, fr), many.sections(w, fr)
        assert (x is None) == (y is None) and (x is None or {k: v.tolist() for k, v in x.items()} ==
                                               {k: v.tolist() for k, v in y.items()}), fr
    assert many.frame_status(w).clean and many.frame_status(w).complete == {0, 1, 2, 3}


def test_a_frame_stored_again_flagged_loses_its_sections_and_shapes_are_checked(tmp_path):
    w = "reconstruction/rec_00001/run"
    s = Session.create(tmp_path / "s.h5")
    s.store_frames(w, [({"frame": i, "ok": True, "reason": "", "volume_mm3": 1.0},
                        {"in_plane_xz": np.full((2 + i, 2), float(i))}, tmp_path / f"m{i}.ply") for i in range(3)])
    s.store_frame(w, {"frame": 1, "ok": False, "reason": "no drop in the view"})
    assert s.sections(w, 1) is None and s.sections(w, 2)["in_plane_xz"].tolist() == [[2.0, 2.0]] * 4
    assert s.section_meshes(w) == {0: "m0.ply", 2: "m2.ply"} and s.frame_status(w).clean
    with pytest.raises(SessionError, match="in_plane_xz"):
        s.store_frame(w, {"frame": 5, "ok": True, "reason": ""}, {"in_plane_xz": np.ones((4, 3))})
    assert s.frame_status(w).complete == {0, 1, 2}  # the refused frame left nothing behind


def test_values_that_do_not_fit_a_column_are_refused_and_nothing_is_stored(tmp_path):
    w = "reconstruction/rec_00001/run"
    s = Session.create(tmp_path / "s.h5")
    s.store_frame(w, {"frame": 0, "ok": True, "reason": "", "queries": 10}, {"in_plane_xz": np.ones((2, 2))})
    for row, says in (({"frame": 1, "ok": True, "reason": None}, "reason holds text"),
                      ({"frame": 1, "ok": True, "reason": "", "queries": np.nan}, "queries holds whole numbers"),
                      ({"frame": 1, "ok": True, "reason": "", "queries": None}, "queries holds int64")):
        with pytest.raises(SessionError, match=says):
            s.store_frame(w, row, {"in_plane_xz": np.ones((2, 2))})
    assert s.read_group(w)[0]["frame"].tolist() == [0] and s.frame_status(w).clean


def test_sections_of_no_rows_and_a_file_of_format_2_taking_a_ragged_run(tmp_path):
    """An empty first section does not fix the section's shape; a format 2 file whose run has an
    empty `_contours` group (its only frame stored again flagged) becomes format 3 when ragged
    sections go in, so that a format 2 labkit refuses it rather than misreads it."""
    w = "reconstruction/rec_00001/run"
    s = Session.create(tmp_path / "s.h5")
    s.store_frame(w, {"frame": 0, "ok": True, "reason": ""}, {"in_plane_xz": np.zeros(0)})
    s.store_frame(w, {"frame": 1, "ok": True, "reason": ""}, {"in_plane_xz": np.ones((3, 2))})
    assert s.sections(w, 0)["in_plane_xz"].shape[0] == 0 and s.sections(w, 1)["in_plane_xz"].shape == (3, 2)
    with pytest.raises(SessionError, match="single number"):
        s.store_frame(w, {"frame": 2, "ok": True, "reason": ""}, {"in_plane_xz": 1.0})
    with h5py.File(s.path, "r+") as f:  # what format 2 left
        f.attrs["format_version"] = 2
        f.create_group("reconstruction/rec_00002/run_contours")
        f.create_group("reconstruction/rec_00002/run")
    s = Session(s.path)
    s.store_frame("reconstruction/rec_00002/run", {"frame": 0, "ok": True, "reason": ""}, {"in_plane_xz": np.ones((2, 2))})
    assert s.info["format_version"] == 3


def test_damaged_ragged_points_are_refused_in_one_line(tmp_path):
    w = "reconstruction/rec_00001/run"
    s = Session.create(tmp_path / "s.h5")
    s.store_frame(w, {"frame": 0, "ok": True, "reason": ""}, {"in_plane_xz": np.ones((2, 2))})
    with h5py.File(s.path, "r+") as f:
        del f[w + "_contours/in_plane_xz"]
        f[w + "_contours/in_plane_xz"] = 1.0
    with pytest.raises(SessionError, match="in_plane_xz"):
        Session(s.path).sections(w, 0)


def test_a_run_begun_in_format_2_keeps_its_layout(tmp_path):
    """A run whose frames' sections are groups (format 2, written here with h5py's high-level
    calls, as format 2 wrote them) gets its next frames in that layout, their attributes of the
    same HDF5 types; both layouts read back alike."""
    w = "reconstruction/rec_00001/run"
    s = Session.create(tmp_path / "s.h5")
    s.store_frame(w, {"frame": 0, "ok": True, "reason": "", "volume_mm3": 1.0})
    with h5py.File(s.path, "r+") as f:
        r = f.create_group(w + "_contours/frame_00000")
        _label(r.create_dataset("in_plane_xz", data=np.arange(8.0).reshape(4, 2)))
        _label(r.create_dataset("footprint_xy", data=np.zeros((0, 2))))
        r.attrs["mesh"], r.attrs["reason"] = "meshes/m.ply", ""
    s.store_frame(w, {"frame": 1, "ok": True, "reason": "", "volume_mm3": 1.0},
                  {"in_plane_xz": np.arange(8.0).reshape(4, 2), "footprint_xy": np.zeros((0, 2))},
                  mesh=tmp_path / "meshes" / "m.ply")
    assert s.frame_status(w).complete == {0, 1} and s.frame_status(w).clean
    assert s.section_meshes(w) == {0: "meshes/m.ply", 1: "meshes/m.ply"}
    assert {k: v.tolist() for k, v in s.sections(w, 1).items()} == {k: v.tolist() for k, v in s.sections(w, 0).items()}
    with h5py.File(s.path, "r") as f:
        g, ref = f[w + "_contours/frame_00001"], f[w + "_contours/frame_00000"]
        for obj, want in [(g, ref)] + [(g[k], ref[k]) for k in ref]:
            assert sorted(obj.attrs) == sorted(want.attrs), obj.name
            for name in obj.attrs:
                got_t, want_t = (h5py.h5a.open(o.id, name.encode()).get_type() for o in (obj, want))
                assert got_t == want_t, f"{obj.name}@{name}"
                assert np.array_equal(np.asarray(obj.attrs[name], dtype=object),
                                      np.asarray(want.attrs[name], dtype=object)), f"{obj.name}@{name}"
        for k in ref:
            assert g[k].dtype == ref[k].dtype and g[k].shape == ref[k].shape


def test_partial_frame_from_format_1_is_found_and_repaired(tmp_path):
    """Format 1 wrote the row and the contours in two transactions; a kill between them left a partial frame."""
    s = Session.create(tmp_path / "s.h5")
    w = "reconstruction/rec_00001/run"
    for i in range(3):
        s.append_rows(w, {"frame": i, "ok": 1, "volume_mm3": 1.0 + i})
        if i != 1:  # frame 1: killed before its contours
            s.write_group(f"{w}_contours/frame_{i:05d}", {"in_plane_xz": np.ones((2, 2))})
    s.append_rows(w, {"frame": 2, "ok": 1, "volume_mm3": 9.0})  # and one stored twice
    st = s.frame_status(w)
    assert st.partial == {1} and st.duplicates == [2] and st.complete == {0, 2}
    assert s.repair_run(w) == [1, 2]
    arrays, _ = s.read_group(w)
    assert list(arrays["frame"]) == [0, 2] and list(arrays["volume_mm3"]) == [1.0, 9.0]
    assert s.frame_status(w).clean and s.repair_run(w) == []


def test_killed_between_frames_never_leaves_a_partial_frame(tmp_path):
    """SIGKILL at random moments of a store_frame loop: every stored frame has its contours."""
    path = tmp_path / "s.h5"
    Session.create(path)
    script = textwrap.dedent(f"""
        import numpy as np
        from labkit.io.session import Session
        s = Session({str(path)!r})
        i = 0
        while True:
            s.store_frame("reconstruction/r/run", {{"frame": i, "ok": True, "reason": "", "volume_mm3": 1.0}},
                          {{"in_plane_xz": np.ones((8, 2)), "out_of_plane_yz": np.ones((8, 2))}})
            print(i, flush=True)
            i += 1
    """)
    completed = kill_writer(script, 0.3)
    st = Session(path).frame_status("reconstruction/r/run")
    assert completed > 0 and st.clean
    assert st.complete in (set(range(completed)), set(range(completed + 1)))


def test_json_is_strict():
    text = jsonutil.dumps({"a": float("nan"), "b": [np.float32(1.5), np.inf], "c": np.arange(2), "d": np.int64(3)})
    assert json.loads(text) == {"a": None, "b": [1.5, None], "c": [0, 1], "d": 3}
    assert "NaN" not in text and "Infinity" not in text


def test_json_attrs_hold_no_nan(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    s.write_group("measurements/x", {}, {"line": {"residual": float("nan")}})
    with h5py.File(s.path, "r") as f:
        raw = f["measurements/x"].attrs["line"]
    assert "NaN" not in raw and json.loads(raw[5:]) == {"residual": None}


def test_runs_name_their_model_without_machine_paths(tmp_path):
    """A bundled model is named by file (its site-packages path means nothing elsewhere); a user's
    model file is stored relative to the session file."""
    from labkit.recon.infer import BUNDLED
    from labkit.recon.pipeline import model_reference

    assert model_reference(BUNDLED / "pifu_small_C.pt") == "bundled:pifu_small_C.pt"
    s = Session.create(tmp_path / "sess" / "s.h5")
    assert model_reference(tmp_path / "models" / "m.pt", s.relpath) == "../models/m.pt"
    assert model_reference(tmp_path / "models" / "m.pt") == str((tmp_path / "models" / "m.pt").resolve())
