"""Photron reader and writer: real exports against pyMRAW, round trips of every format, bad input."""

import shutil

import cv2
import numpy as np
import pytest

from labkit.errors import PhotronFormatError, RecordingError
from labkit.io import mraw_codec, photron

import pyMRAW  # test-only reference reader (pyproject: [test] extra)


@pytest.mark.parametrize("name", ["ball_12bit.cihx", "beam.cihx"])
def test_real_exports_match_pymraw(photron_dir, name):
    path = photron_dir / name
    ref, _ = pyMRAW.load_video(str(path))
    rec = photron.open(path)
    assert len(rec) == ref.shape[0]
    for i in range(len(rec)):
        np.testing.assert_array_equal(rec[i], ref[i])
    np.testing.assert_array_equal(rec[:], ref)
    # opening by the .mraw finds the same header
    np.testing.assert_array_equal(photron.open(path.with_suffix(".mraw"))[2], ref[2])


def test_ball_header_units(photron_dir):
    h = photron.open(photron_dir / "ball_12bit.cihx").header
    assert (h.width, h.height, h.frames, h.bit_depth, h.color) == (384, 384, 15, 12, "Raw")
    assert h.fps == 30000.0
    assert h.shutter_s == pytest.approx(1 / 50000)  # a denominator, not seconds
    assert h.start_frame == 52
    assert h.time_s(0) == pytest.approx(52 / 30000)


def test_chunks_and_slices(photron_dir):
    rec = photron.open(photron_dir / "ball_12bit.cihx")
    blocks = list(rec.iter_chunks(frames=4))
    assert [s for s, _ in blocks] == [0, 4, 8, 12]
    np.testing.assert_array_equal(np.concatenate([b for _, b in blocks]), rec[:])
    np.testing.assert_array_equal(rec[::5], rec[:][::5])
    np.testing.assert_array_equal(rec[-1], rec[14])
    with pytest.raises(IndexError):
        rec[15]


@pytest.mark.parametrize("bits", [8, 10, 12, 16])
def test_codec_round_trip(bits):
    rng = np.random.default_rng(bits)
    v = rng.integers(0, 2**bits, size=4 * 999, dtype=np.uint16)
    np.testing.assert_array_equal(mraw_codec.unpack(mraw_codec.pack(v, bits), bits), v)


def test_codec_12bit_layout():
    # p0 = b0<<4 | b1>>4 ; p1 = (b1&15)<<8 | b2   (DESIGN.md, checked on the ball fixture)
    raw = np.array([0xAB, 0xCD, 0xEF], np.uint8)
    assert list(mraw_codec.unpack(raw, 12)) == [0xABC, 0xDEF]
    raw10 = np.array([0b11111111, 0b11000000, 0, 0, 0b00000001], np.uint8)
    assert list(mraw_codec.unpack(raw10, 10)) == [0x3FF, 0, 0, 1]


def test_codec_refuses_values_too_large():
    with pytest.raises(PhotronFormatError, match="does not fit in 12 bits"):
        mraw_codec.pack(np.array([4096, 0], np.uint16), 12)


@pytest.mark.parametrize("color,bits,shape", [
    ("Mono", 8, (5, 6, 8)), ("Mono", 10, (5, 6, 8)), ("Mono", 12, (5, 6, 8)), ("Mono", 16, (5, 6, 8)),
    ("Color", 24, (3, 6, 8, 3)), ("Color", 36, (3, 6, 8, 3)), ("Color", 48, (3, 6, 8, 3)),
    ("Raw", 12, (2, 6, 8)),
])
@pytest.mark.parametrize("header", ["cihx", "cih"])
def test_writer_round_trip(tmp_path, color, bits, shape, header):
    per = bits // (3 if color == "Color" else 1)
    frames = np.random.default_rng(1).integers(0, 2**per, size=shape, dtype=np.uint16)
    hp = photron.write(tmp_path / "x", frames, fps=7500, bit_depth=bits, color=color, header=header,
                       start_frame=-2, trigger_frame=0, shutter_s=1 / 50000)
    rec = photron.open(hp)
    np.testing.assert_array_equal(rec[:], frames)
    assert rec.header.start_frame == -2 and rec.header.fps == 7500
    assert rec.header.shutter_s == pytest.approx(2e-5)


@pytest.mark.parametrize("bits", [8, 12, 16])
@pytest.mark.parametrize("header", ["cihx", "cih"])
def test_writer_output_reads_identically_in_pymraw(tmp_path, bits, header):
    frames = np.random.default_rng(2).integers(0, 2**bits, size=(4, 16, 24), dtype=np.uint16)
    hp = photron.write(tmp_path / "p", frames, fps=1000, bit_depth=bits, header=header)
    ref, cih = pyMRAW.load_video(str(hp))
    np.testing.assert_array_equal(np.asarray(ref), frames)
    assert cih["Total Frame"] == 4


def test_demosaic_phases(tmp_path):
    rgb = (1000, 2000, 3000)
    layout = {"RGGB": [[0, 1], [1, 2]], "BGGR": [[2, 1], [1, 0]], "GRBG": [[1, 0], [2, 1]], "GBRG": [[1, 2], [0, 1]]}
    for phase, p in layout.items():
        plane = np.zeros((1, 8, 8), np.uint16)
        for i in range(2):
            for j in range(2):
                plane[0, i::2, j::2] = rgb[p[i][j]]
        hp = photron.write(tmp_path / phase, plane, fps=100, bit_depth=12, color="Bayer")
        out = photron.open(hp, cfa=phase)[0]
        assert out.shape == (8, 8, 3)
        assert tuple(out[4, 4]) == rgb, phase
        assert photron.cfa_check(plane[0]) > 0.5
    with pytest.raises(RecordingError, match="CFA phase"):
        photron.open(hp, cfa="XYZW")


def test_cfa_refused_on_mono(photron_dir):
    with pytest.raises(RecordingError, match="only Raw/Bayer"):
        photron.open(photron_dir / "beam.cihx", cfa="RGGB")
    assert photron.cfa_check(photron.open(photron_dir / "ball_12bit.cihx")[0]) < 0.02


@pytest.mark.parametrize("fmt,bits", [("tiff", 16), ("png", 16), ("bmp", 8)])
@pytest.mark.parametrize("rgb", [False, True])
def test_image_sequence(tmp_path, fmt, bits, rgb):
    shape = (3, 10, 12, 3) if rgb else (3, 10, 12)
    frames = np.random.default_rng(3).integers(0, 2**bits, size=shape, dtype=np.uint16)
    hp = photron.write_sequence(tmp_path / "seq", frames, fps=500, fmt=fmt, bit_depth=bits)
    rec = photron.open(hp)
    assert rec.header.is_sequence and len(rec) == 3
    np.testing.assert_array_equal(rec[:], frames)


def test_sequence_missing_frame(tmp_path):
    hp = photron.write_sequence(tmp_path / "seq", np.zeros((3, 4, 4), np.uint16), fps=500, fmt="png")
    (tmp_path / "seq000002.png").unlink()
    with pytest.raises(PhotronFormatError, match="totalFrame=3 but 2"):
        photron.open(hp)


# ------------------------------------------------------------------ bad input
def _copy(photron_dir, tmp_path, name="ball_12bit"):
    for ext in (".cihx", ".mraw"):
        shutil.copy(photron_dir / (name + ext), tmp_path / (name + ext))
    return tmp_path / (name + ".cihx")


def test_truncated_mraw(photron_dir, tmp_path):
    hp = _copy(photron_dir, tmp_path)
    m = hp.with_suffix(".mraw")
    m.write_bytes(m.read_bytes()[:-100])
    with pytest.raises(PhotronFormatError, match=r"ball_12bit\.mraw: file is truncated.*totalFrame=15"):
        photron.open(hp)


def test_overlong_mraw(photron_dir, tmp_path):
    hp = _copy(photron_dir, tmp_path)
    with hp.with_suffix(".mraw").open("ab") as f:
        f.write(b"\0" * 10)
    with pytest.raises(PhotronFormatError, match="longer than its header says"):
        photron.open(hp)


def test_missing_partner(photron_dir, tmp_path):
    hp = _copy(photron_dir, tmp_path)
    hp.with_suffix(".mraw").unlink()
    with pytest.raises(PhotronFormatError, match=r"ball_12bit\.mraw is missing"):
        photron.open(hp)
    (tmp_path / "b").mkdir()
    hp2 = _copy(photron_dir, tmp_path / "b")
    hp2.unlink()
    with pytest.raises(PhotronFormatError, match="no header beside it"):
        photron.open(hp2.with_suffix(".mraw"))


def test_unknown_bit_depth(photron_dir, tmp_path):
    hp = _copy(photron_dir, tmp_path)
    hp.write_bytes(hp.read_bytes().replace(b"<bit>12</bit>", b"<bit>14</bit>"))
    with pytest.raises(PhotronFormatError, match="bit depth 14 is not supported"):
        photron.open(hp)


def test_undecodable_header(photron_dir, tmp_path):
    hp = _copy(photron_dir, tmp_path)
    hp.write_bytes(hp.read_bytes().replace(b"</frameInfo>", b"</frameInfoX>"))
    with pytest.raises(PhotronFormatError, match="XML cannot be parsed"):
        photron.open(hp)
    hp.write_bytes(b"\x00\x01garbage")
    with pytest.raises(PhotronFormatError, match="no <cih>"):
        photron.open(hp)


def test_missing_field(photron_dir, tmp_path):
    hp = _copy(photron_dir, tmp_path)
    hp.write_bytes(hp.read_bytes().replace(b"<totalFrame>15</totalFrame>", b""))
    with pytest.raises(PhotronFormatError, match="frameInfo/totalFrame"):
        photron.open(hp)


def test_cih_shift_jis(tmp_path):
    frames = np.arange(2 * 4 * 4, dtype=np.uint16).reshape(2, 4, 4)
    hp = photron.write(tmp_path / "j", frames, fps=100, bit_depth=16, header="cih")
    text = hp.read_text(encoding="utf-8").replace("written by labkit", "液滴の衝突")
    hp.write_bytes(text.encode("cp932"))
    rec = photron.open(hp)
    assert rec.header.extra["Comment Text"] == "液滴の衝突"
    np.testing.assert_array_equal(rec[:], frames)


def test_writer_refuses_to_overwrite(tmp_path):
    frames = np.zeros((2, 4, 8), np.uint16)
    photron.write(tmp_path / "a", frames, fps=100)
    before = (tmp_path / "a.mraw").read_bytes()
    with pytest.raises(PhotronFormatError, match="refusing to overwrite"):
        photron.write(tmp_path / "a", frames + 1, fps=100)
    assert (tmp_path / "a.mraw").read_bytes() == before


def test_writer_abort_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with photron.MrawWriter(tmp_path / "a", 8, 4, bit_depth=12) as w:
            w.append(np.zeros((4, 8), np.uint16))
            raise RuntimeError("camera unplugged")
    assert list(tmp_path.iterdir()) == []


def test_chunks_kept_by_the_caller_are_not_overwritten(photron_dir):
    rec = photron.open(photron_dir / "ball_12bit.cihx")
    kept = [block for _, block in rec.iter_chunks(frames=2)]  # the caller keeps every block
    np.testing.assert_array_equal(np.concatenate(kept), rec[:])
    views = [block[0] for _, block in rec.iter_chunks(frames=2)]  # views of blocks the caller dropped
    np.testing.assert_array_equal(np.stack(views), rec[::2])
    firsts = [block[0].copy() for _, block in rec.iter_chunks(frames=2, reuse=True)]  # memory reused
    np.testing.assert_array_equal(np.stack(firsts), rec[::2])
