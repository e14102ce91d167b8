"""labkit.io.recording: one reader interface, readers registered by what they open, and every
path into labkit (open, inspect, session ingest/watch, the calibration) going through it."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from labkit import capture
from labkit.analysis.session_ops import crosstalk_with_source, open_export
from labkit.cli import cli
from labkit.errors import RecordingError
from labkit.io import recording
from labkit.io.session import Session

DATA = Path(__file__).parent / "data" / "photron"


def _stack(path, n=4, **kw):
    frames = (np.arange(n * 30 * 40).reshape(n, 30, 40) % 3000).astype(np.uint16)
    tifffile.imwrite(path, frames, **({"photometric": "minisblack"} | kw))
    return frames


def _image_folder(path, n=3):
    path.mkdir()
    for i in range(n):
        cv2.imwrite(str(path / f"f{i:02d}.png"), np.full((30, 40), 10 * i + 5, np.uint8))
    return path


def test_each_format_opens_through_the_registry(tmp_path):
    assert {"photron", "image-folder", "tiff-stack"} <= set(recording.readers())
    rec = recording.open(DATA / "ball_12bit.cihx")
    assert rec.format == "photron" and len(rec) == 15 and rec.fps == 30000 and rec.mm_per_px is None
    assert recording.open(DATA / "ball_12bit.mraw").header_path.name == "ball_12bit.cihx"
    frames = _stack(tmp_path / "s.tif")
    st = recording.open(tmp_path / "s.tif", fps=1000)
    assert st.format == "tiff-stack" and np.array_equal(st[:], frames)
    folder = recording.open(_image_folder(tmp_path / "imgs"), fps=50)
    assert folder.format == "image-folder" and folder[2].max() == 25
    for r in (rec, st, folder):  # one interface
        assert isinstance(r, recording.Recording) and r.provenance["format"] == r.format
        assert r.files[0].exists() and len(r[0:2]) == 2 and r.frame_shape == r[0].shape


def test_what_no_reader_takes_is_named(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(RecordingError, match=r"notes\.txt: not a recording labkit reads \(it reads folders of numbered .*Photron .*TIFF"):
        recording.open(tmp_path / "notes.txt")
    with pytest.raises(RecordingError, match="gone.cihx: header file not found"):
        recording.open(tmp_path / "gone.cihx")
    with pytest.raises(RecordingError, match=r"option\(s\) fps do not apply to Photron"):
        recording.open(DATA / "ball_12bit.cihx", fps=10)


def test_a_reader_from_outside_plugs_in_through_the_registry(tmp_path):
    """A new format is one module: a Recording subclass and a registration (here a .npy stack)."""

    class NpyRecording(recording.Recording):
        format = "npy-stack"

        def __init__(self, path, fps):
            self.data = np.load(path, mmap_mode="r")
            n, h, w = self.data.shape
            super().__init__(recording.RecordingHeader(width=w, height=h, frames=n, bit_depth=16, fps=fps,
                                                       file_format="Npy", source=str(path)), path)

        @property
        def files(self):
            return [self.header_path]

        def _read(self, a, b, out=None):
            return np.asarray(self.data[a:b], np.uint16)

    reader = recording.Reader(name="npy-stack", description="NumPy stacks (.npy)",
                              claims=lambda p: p.suffix == ".npy", open=lambda p, fps=100.0: NpyRecording(p, fps),
                              find=lambda folder: sorted(folder.glob("*.npy")), options=frozenset({"fps"}))
    recording.register(reader)
    try:
        np.save(tmp_path / "a.npy", np.ones((3, 8, 9), np.uint16))
        rec = recording.open(tmp_path / "a.npy", fps=20)
        assert rec.format == "npy-stack" and rec.fps == 20 and rec[1].shape == (8, 9)
        assert tmp_path / "a.npy" in recording.find(tmp_path)
        s = Session.create(tmp_path / "s.h5")
        rid, new = s.add_recording(tmp_path / "a.npy")
        assert new and s.recording(rid)["format"] == "npy-stack" and len(open_export(s, rid)) == 3
    finally:
        recording._READERS.pop("npy-stack")


def test_an_export_folder_lists_every_format_and_ingest_registers_them(tmp_path):
    exports = tmp_path / "exports"
    exports.mkdir()
    for f in ("ball_12bit.cihx", "ball_12bit.mraw"):
        shutil.copy(DATA / f, exports / f)
    _stack(exports / "drop_02.tif", imagej=True, metadata={"finterval": 1e-3, "axes": "TYX"})
    tifffile.imwrite(exports / "single.tif", np.zeros((30, 40), np.uint16))  # one page: not a stack
    _image_folder(exports / "drop_03")
    names = [p.name for p in capture.find_headers(exports)]
    assert names == ["ball_12bit.cihx", "drop_02.tif", "drop_03"]
    s = Session.create(tmp_path / "s.h5")
    rep = capture.ingest(s, exports)
    assert len(rep.added) == 2 and "drop_03" in rep.incomplete  # the image folder has no frame rate yet
    assert "frame rate" in rep.incomplete["drop_03"]
    assert sorted(r["format"] for r in s.recordings()) == ["photron", "tiff-stack"]


def test_a_mono_cameras_raw_export_is_mono_frames_calibrated_as_mono(tmp_path):
    """ball_12bit.cihx: colour type "Raw" from a Nova S16 1100K-M (a monochrome model); pyMRAW
    reads it as (H, W) frames, labkit too, and the calibration agrees: no crosstalk needed."""
    import pyMRAW

    rec = recording.open(DATA / "ball_12bit.cihx")
    assert rec.header.color == "Raw" and rec.frame_shape == (384, 384) and not rec.is_colour
    theirs, _ = pyMRAW.load_video(str(DATA / "ball_12bit.cihx"))
    assert theirs.shape == (15, 384, 384) and np.array_equal(np.asarray(theirs[3]), rec[3])
    s = Session.create(tmp_path / "s.h5")
    rid, _ = s.add_recording(DATA / "ball_12bit.cihx")
    matrix, dark, source = crosstalk_with_source(s, rid)
    assert np.array_equal(matrix, np.eye(3)) and "mono frames: a Raw export read without a CFA phase" in source


def test_cli_inspect_and_ingest_take_a_tiff_stack(tmp_path):
    _stack(tmp_path / "drop.tif")
    r = CliRunner().invoke(cli, ["inspect", str(tmp_path / "drop.tif"), "--json"])
    assert r.exit_code == 1 and "no frame rate" in str(r.exception)  # no ImageJ interval, no sidecar
    Session.create(tmp_path / "s.h5")
    r = CliRunner().invoke(cli, ["session", "ingest", str(tmp_path / "s.h5"), str(tmp_path / "drop.tif"),
                                  "--fps", "2500", "--mm-per-px", "0.01"])
    assert r.exit_code == 0, r.output
    assert "tiff-stack" in r.output
    side = json.loads((tmp_path / "drop.tif.labkit.json").read_text())
    assert side == {"fps": 2500.0, "mm_per_px": 0.01}
    r = CliRunner().invoke(cli, ["inspect", str(tmp_path / "drop.tif"), "--json"])
    info = json.loads(r.output)
    assert r.exit_code == 0 and info["format"] == "tiff-stack" and info["fps"] == 2500 and info["frames"] == 4
    s = Session(tmp_path / "s.h5")
    (rec,) = s.recordings()
    assert rec["format"] == "tiff-stack" and "drop.tif.labkit.json" in rec["files"]
