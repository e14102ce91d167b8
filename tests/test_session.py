"""HDF5 session store and capture: layout, idempotent ingest, watch, crash safety, damaged files."""

import textwrap
import threading
import time

import h5py
import numpy as np
import pytest

from labkit import capture
from labkit.errors import SessionError
from labkit.io import photron
from labkit.io.session import FORMAT_VERSION, Session

from killing import kill_writer


def _export(folder, name, n=3, value=0):
    frames = np.full((n, 8, 16), value, np.uint16)
    return photron.write(folder / name, frames, fps=7500, bit_depth=12)


def test_create_and_layout(tmp_path):
    s = Session.create(tmp_path / "s.h5", name="demo", rig_yaml="simulated: true\n")
    with h5py.File(s.path, "r") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION
        assert set(f) >= {"recordings", "calibration", "measurements", "reconstruction"}
    assert s.info["rig_yaml"].startswith("simulated")
    with pytest.raises(SessionError, match="already exists"):
        Session.create(tmp_path / "s.h5")


def test_not_a_session(tmp_path):
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["a"] = 1
    with pytest.raises(SessionError, match="no 'format_version'"):
        Session(tmp_path / "x.h5")
    (tmp_path / "y.h5").write_text("hello")
    with pytest.raises(SessionError, match="not a readable HDF5"):
        Session(tmp_path / "y.h5")
    with pytest.raises(SessionError, match="not found"):
        Session(tmp_path / "z.h5")


def test_ingest_idempotent_with_metadata(tmp_path):
    exports = tmp_path / "exports"
    for i in range(3):
        _export(exports, f"drop_{i:03d}", value=i)
    s = Session.create(tmp_path / "s.h5")
    s.expect({"substrate": "PDMS", "alpha_deg": 45.0, "drop_index": 7, "protocol_step": "steps[2]",
              "leds": {"red": {"width_us": 20}}})
    rep = capture.ingest(s, exports, defaults={"substrate": "SiOx"})
    assert len(rep.added) == 3 and not rep.known
    recs = s.recordings()
    assert [r["substrate"] for r in recs] == ["PDMS", "SiOx", "SiOx"]
    assert recs[0]["alpha_deg"] == 45.0 and recs[0]["leds"]["red"]["width_us"] == 20
    assert recs[0]["drop_index"] == 7 and recs[0]["protocol_step"] == "steps[2]"
    assert set(recs[0]["sha256"]) == {"drop_000.cihx", "drop_000.mraw"}
    assert recs[0]["header"]["frames"] == 3
    rep2 = capture.ingest(s, exports)
    assert not rep2.added and len(rep2.known) == 3
    assert len(s.recordings()) == 3


def test_changed_export_is_refused(tmp_path):
    hp = _export(tmp_path, "a")
    s = Session.create(tmp_path / "s.h5")
    s.add_recording(hp)
    photron.write(tmp_path / "a", np.ones((3, 8, 16), np.uint16), fps=7500, bit_depth=12, overwrite=True)
    with pytest.raises(SessionError, match="files changed"):
        s.add_recording(hp)
    assert len(s.recordings()) == 1


def test_incomplete_export_skipped(tmp_path):
    hp = _export(tmp_path, "a")
    m = hp.with_suffix(".mraw")
    m.write_bytes(m.read_bytes()[:-3])
    s = Session.create(tmp_path / "s.h5")
    rep = capture.ingest(s, tmp_path)
    assert not rep.added and "a.cihx" in rep.incomplete and "truncated" in rep.incomplete["a.cihx"]


def test_copy_frames(tmp_path):
    hp = _export(tmp_path, "a", value=5)
    s = Session.create(tmp_path / "s.h5")
    rid, _ = s.add_recording(hp, copy_frames=True)
    with h5py.File(s.path, "r") as f:
        np.testing.assert_array_equal(f[f"recordings/{rid}/frames"][:], photron.open(hp)[:])


def test_watch_registers_when_complete(tmp_path):
    exports = tmp_path / "exports"
    exports.mkdir()
    s = Session.create(tmp_path / "s.h5")

    def camera():
        time.sleep(0.3)
        with photron.MrawWriter(exports / "late", 16, 8, bit_depth=12) as w:
            for _ in range(3):
                w.append(np.zeros((8, 16), np.uint16))
                time.sleep(0.2)  # a slow export: partial .mraw.part, no header yet
    t = threading.Thread(target=camera)
    t.start()
    ids = capture.watch(s, exports, poll_s=0.1, settle_s=0.3, timeout_s=10, max_exports=1)
    t.join()
    assert ids == ["rec_00001"]
    assert s.recording("rec_00001")["header"]["frames"] == 3


def test_rows_and_groups(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    s.write_group("calibration/crosstalk", {"T": np.eye(3)}, {"cond": 1.0})
    arrays, attrs = s.read_group("calibration/crosstalk")
    np.testing.assert_array_equal(arrays["T"], np.eye(3))
    assert attrs["cond"] == 1.0 and "written_at" in attrs
    for i in range(3):
        assert s.append_rows("reconstruction/rec_1/run", {"frame": i, "volume_ul": 1.0 + i}) == i + 1
    arrays, _ = s.read_group("reconstruction/rec_1/run")
    np.testing.assert_array_equal(arrays["volume_ul"], [1, 2, 3])
    with pytest.raises(SessionError, match="nothing stored at calibration/none"):
        s.read_group("calibration/none")


def test_killed_writer_leaves_readable_file(tmp_path):
    """A writer process killed at random moments leaves a file that opens with every completed record."""
    path = tmp_path / "s.h5"
    Session.create(path)
    script = textwrap.dedent(f"""
        import sys
        from labkit.io.session import Session
        s = Session({str(path)!r})
        i = 0
        while True:
            s.journal_append({{"proc": int(sys.argv[1]), "n": i}})
            print(i, flush=True)
            i += 1
    """)
    for proc_no, kill_after in enumerate((0.0, 0.13, 0.41)):
        completed = kill_writer(script, kill_after, str(proc_no))
        got = [e["n"] for e in Session(path).journal() if e.get("proc") == proc_no]
        assert completed > 0
        # every completed append is there, in order; the one in flight may or may not have landed
        assert got in (list(range(completed)), list(range(completed + 1)))


def test_damaged_structure_refused_in_one_line(tmp_path):
    """A top-level group that is a dataset: the file opens (for `session check`), every read and
    write refuses it naming the file and what is wrong, and nothing is written."""
    from labkit.analysis.session_check import check_session

    s = Session.create(tmp_path / "S.h5")
    with h5py.File(s.path, "r+") as f:
        del f["recordings"]
        f["recordings"] = np.zeros(3)
    before = s.path.read_bytes()
    s2 = Session(s.path)
    msg = (f"{s.path}: 'recordings' is a dataset, expected a group; not a labkit session "
           f"(check it with 'labkit session check {s.path}')")
    for call in (s2.recordings, s2.journal, lambda: s2.journal_append({"x": 1}), s2.compact,
                 lambda: s2.write_group("calibration/x", {}, {})):
        with pytest.raises(SessionError) as exc:
            call()
        assert str(exc.value) == msg
    assert s.path.read_bytes() == before
    assert ("error", "recordings", "'recordings' is a dataset, expected a group") in \
        [(p.level, p.where, p.what) for p in check_session(s2)]


@pytest.mark.parametrize("value,says", [("2", "'2' (str)"), (np.array([2, 2]), "an array of shape (2,)"),
                                        (np.nan, "nan"), (2.5, "2.5"), (True, "True"), (0, "0 is not one"),
                                        (10 ** 18, "is newer")])
def test_format_version_must_be_a_readable_integer(tmp_path, value, says):
    s = Session.create(tmp_path / "s.h5")
    with h5py.File(s.path, "r+") as f:
        f.attrs["format_version"] = value
    with pytest.raises(SessionError, match="format_version") as exc:
        Session(s.path)
    assert says in str(exc.value) and "\n" not in str(exc.value)


def test_recording_attribute_of_wrong_type_is_named(tmp_path):
    s = Session.create(tmp_path / "s.h5")
    rid, _ = s.add_recording(_export(tmp_path, "a"))
    with h5py.File(s.path, "r+") as f:
        f[f"recordings/{rid}"].attrs["alpha_deg"] = np.arange(3.0)
    with pytest.raises(SessionError, match=r"attribute 'alpha_deg' of recordings/rec_00001 is an array of shape "
                                           r"\(3,\) \(float64\), expected a number"):
        Session(s.path).recordings()
    with h5py.File(s.path, "r+") as f:
        f[f"recordings/{rid}"].attrs["alpha_deg"] = 30.0
        f[f"recordings/{rid}"].attrs["sha256"] = "json:{broken"
    with pytest.raises(SessionError, match=r"attribute 'sha256' of /recordings/rec_00001 does not decode"):
        Session(s.path).recordings()


def test_h5py_errors_become_session_errors_but_labkit_bugs_do_not(tmp_path):
    """Inside read(): a KeyError raised by h5py (an object the file lacks) is a SessionError naming the
    file; a KeyError raised by the caller's own code passes through unchanged."""
    s = Session.create(tmp_path / "s.h5")
    with pytest.raises(SessionError, match=r"s\.h5: reading: h5py could not read an object \(KeyError"):
        with s.read() as f:
            f["recordings/missing"]
    with pytest.raises(KeyError, match="mine"):
        with s.read():
            {}["mine"]
