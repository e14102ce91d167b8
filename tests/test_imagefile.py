"""labkit.io.imagefile and the image-folder checks built on it: every frame's header checked,
truncated files refused by frame number, folders that mix depths or channels refused, values
beyond the recording's bits refused, the sidecar read with a size limit.

Frames are written with OpenCV (a library nobody here wrote), then damaged by byte surgery."""

import os
import struct

import cv2
import numpy as np
import pytest

from labkit.errors import RecordingError
from labkit.io import imagefile, images


def _ramp(h=40, w=50, top=200, dtype=np.uint8):
    return (np.linspace(0, top, h * w).reshape(h, w)).astype(dtype)


def _folder(tmp_path, ext="png", n=5, dtype=np.uint8, top=200, name="f"):
    d = tmp_path / name
    d.mkdir()
    for i in range(n):
        cv2.imwrite(str(d / f"img{i:03d}.{ext}"), _ramp(top=top, dtype=dtype))
    return d


def _cut(p, keep):
    data = p.read_bytes()
    p.write_bytes(data[:keep] if keep > 0 else data[:len(data) + keep])


@pytest.mark.parametrize("ext", ["jpg", "png", "bmp", "tif"])
def test_a_truncated_frame_is_refused_by_number(tmp_path, ext):
    d = _folder(tmp_path, ext=ext)
    assert len(images.open(d, fps=100)) == 5
    victim = sorted(d.iterdir())[3]
    _cut(victim, -max(200, victim.stat().st_size // 3))
    if ext == "tif":  # OpenCV writes a TIFF's directory last: the header itself is gone, refused at open
        with pytest.raises(images.ImageFolderError, match=r"frame 3: .*img003\.tif: not a readable image"):
            images.open(d, fps=100)
        return
    rec = images.open(d, fps=100)  # frame 3 is not among the frames probed at open (0, 2, 4)
    assert np.array_equal(rec[2], _ramp()) or ext == "jpg"  # (JPEG is lossy)
    with pytest.raises(images.ImageFolderError, match=r"frame 3: .*img003\.\w+: (image file is truncated|not a readable)"):
        rec[3]
    with pytest.raises(images.ImageFolderError, match="frame 3"):
        rec[:]


def test_complete_files_pass_and_padding_after_the_jpeg_end_is_tolerated(tmp_path):
    p = tmp_path / "a.jpg"
    cv2.imwrite(str(p), _ramp())
    imagefile.check_complete(p)
    p.write_bytes(p.read_bytes() + b"\x00" * 100)
    imagefile.check_complete(p)
    info = imagefile.probe(p)
    assert (info.width, info.height, info.channels, info.bits) == (50, 40, 1, 8)


def test_headers_say_depth_and_channels(tmp_path):
    cases = {"m8.png": _ramp(), "m16.png": _ramp(top=4000, dtype=np.uint16), "m16.tif": _ramp(top=4000, dtype=np.uint16),
             "c8.png": np.dstack([_ramp()] * 3), "c16.tif": np.dstack([_ramp(top=4000, dtype=np.uint16)] * 3),
             "c8.bmp": np.dstack([_ramp()] * 3), "m8.bmp": _ramp()}
    want = {"m8.png": (1, 8), "m16.png": (1, 16), "m16.tif": (1, 16), "c8.png": (3, 8), "c16.tif": (3, 16),
            "c8.bmp": (3, 8), "m8.bmp": (1, 8)}
    for name, img in cases.items():
        cv2.imwrite(str(tmp_path / name), img)
        info = imagefile.probe(tmp_path / name)
        dec = imagefile.decode(tmp_path / name)
        assert (info.channels, info.bits) == want[name], name
        assert (1 if dec.ndim == 2 else dec.shape[2], dec.itemsize * 8) == want[name], name  # OpenCV agrees


def test_a_folder_mixing_depths_or_channels_is_refused_at_open(tmp_path):
    d = _folder(tmp_path, ext="png", n=6)
    cv2.imwrite(str(d / "img003.png"), _ramp(top=3000, dtype=np.uint16))  # not a probed frame
    with pytest.raises(images.ImageFolderError, match=r"img003\.png: frame is 50x40 px, mono, 16-bit, but "
                                                       r"img000\.png is 50x40 px, mono, 8-bit"):
        images.open(d, fps=100)
    d2 = _folder(tmp_path, ext="png", n=6, name="g")
    cv2.imwrite(str(d2 / "img001.png"), np.dstack([_ramp(), _ramp() // 2, _ramp()]))
    with pytest.raises(images.ImageFolderError, match=r"img001\.png: frame is .*colour"):
        images.open(d2, fps=100)


def test_a_colour_frame_in_a_folder_read_as_mono_is_refused(tmp_path):
    d = tmp_path / "rgbgrey"
    d.mkdir()
    for i in range(5):
        g = _ramp()
        img = np.dstack([g, g, g]) if i != 1 else np.dstack([g, g // 3, g])
        cv2.imwrite(str(d / f"img{i}.png"), img)
    rec = images.open(d, fps=100)
    assert rec.frame_shape == (40, 50)  # equal channels in the probed frames: mono
    with pytest.raises(images.ImageFolderError, match="frame 1: .*colour frame in a folder read as mono"):
        rec[1]


def test_values_beyond_the_recordings_bits_are_refused(tmp_path):
    d = _folder(tmp_path, ext="png", n=5, dtype=np.uint16, top=4000)  # 12-bit data in 16-bit files
    cv2.imwrite(str(d / "img001.png"), _ramp(top=20000, dtype=np.uint16))
    rec = images.open(d, fps=100)
    assert rec.header.effective_bit_depth == 12
    rec[0]
    with pytest.raises(images.ImageFolderError, match=r"frame 1: .*value 20000 does not fit the recording's 12"):
        rec[1]
    assert images.open(d, fps=100, bits=16)[1].max() == 20000  # given the depth, it is read


def test_the_sidecar_is_read_with_a_size_limit(tmp_path):
    d = _folder(tmp_path)
    if os.path.exists("/dev/zero"):
        os.symlink("/dev/zero", d / images.SIDECAR)
        with pytest.raises(images.ImageFolderError, match="not a regular file"):
            images.open(d)
        os.remove(d / images.SIDECAR)
    (d / images.SIDECAR).write_text(" " * (images.MAX_SIDECAR_BYTES + 1))
    with pytest.raises(images.ImageFolderError, match="more than"):
        images.open(d)
    os.remove(d / images.SIDECAR)
    os.symlink(d / "gone.json", d / images.SIDECAR)
    with pytest.raises(images.ImageFolderError, match="not found"):
        images.open(d)


def test_one_unnumbered_image_names_the_real_reason(tmp_path):
    d = tmp_path / "one"
    d.mkdir()
    cv2.imwrite(str(d / "image.bmp"), _ramp())
    with pytest.raises(images.ImageFolderError, match="no numbered TIFF/PNG/JPEG/BMP frames"):
        images.open(d, fps=100)


def test_a_frame_over_the_pixel_cap_is_refused_from_its_header(tmp_path):
    p = tmp_path / "big.png"
    cv2.imwrite(str(p), _ramp(8, 8))
    data = bytearray(p.read_bytes())
    struct.pack_into(">II", data, 16, 9000, 9000)  # IHDR claims 81 MP (the CRC no longer matches)
    p.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"big\.png: (header claims|not a readable image)"):
        imagefile.probe(p)


def test_a_decoder_error_is_a_recording_error(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 100)
    with pytest.raises(RecordingError, match=r"x\.png"):
        imagefile.decode(p)


def test_a_tiff_whose_strips_run_past_its_end_is_refused(tmp_path):
    import tifffile  # writes the directory first and the strips after it

    p = tmp_path / "s.tif"
    tifffile.imwrite(p, _ramp(top=4000, dtype=np.uint16))
    imagefile.check_complete(p)
    _cut(p, -500)
    with pytest.raises(RecordingError, match=r"s\.tif: image file is truncated .*strips reach byte"):
        imagefile.check_complete(p)


def test_a_gap_in_the_frame_numbers_is_refused_and_an_even_step_is_not(tmp_path):
    d = tmp_path / "gap"
    d.mkdir()
    for i in (1, 2, 3, 5, 6):
        cv2.imwrite(str(d / f"shot{i}.png"), _ramp())
    with pytest.raises(images.ImageFolderError, match="frame numbers jump from 3 to 5 where the others step by 1"):
        images.open(d, fps=100)
    every10 = tmp_path / "every10"
    every10.mkdir()
    for i in (0, 10, 20, 30):
        cv2.imwrite(str(every10 / f"shot{i}.png"), _ramp())
    assert len(images.open(every10, fps=100)) == 4
