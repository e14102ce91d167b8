"""labkit.io.tiffstack: multi-page TIFF stacks written by tifffile (as ImageJ/Fiji and camera
software write them), their ImageJ calibration, and the stacks that are refused."""

import os

import numpy as np
import pytest
import tifffile

from labkit.io import tiffstack


def _frames(n=5, h=20, w=30, top=4000):
    return (np.linspace(0, top, n * h * w).reshape(n, h, w)).astype(np.uint16)


def test_imagej_calibration_gives_frame_rate_and_scale(tmp_path):
    p = tmp_path / "ij.tif"
    f = _frames()
    tifffile.imwrite(p, f, imagej=True, resolution=(1 / 4.13, 1 / 4.13),
                     metadata={"finterval": 1 / 20538, "unit": "micron", "axes": "TYX"})
    rec = tiffstack.open(p)
    assert rec.fps == pytest.approx(20538) and rec.mm_per_px == pytest.approx(0.00413)
    assert rec.header.effective_bit_depth == 12 and np.array_equal(rec[1:3], f[1:3])
    assert tiffstack.open(p, fps=1000, mm_per_px=0.01).mm_per_px == 0.01  # given values come first


def test_plain_resolution_tags_are_not_a_scale(tmp_path):
    p = tmp_path / "dpi.tif"
    tifffile.imwrite(p, _frames(), photometric="minisblack", resolution=(72, 72))
    assert tiffstack.open(p, fps=100).mm_per_px is None


def test_rgb_stacks_and_sidecar_settings(tmp_path):
    p = tmp_path / "rgb.tif"
    f = np.random.default_rng(1).integers(0, 255, (3, 20, 30, 3), dtype=np.uint8)
    tifffile.imwrite(p, f, photometric="rgb")
    with pytest.raises(tiffstack.TiffStackError, match="no frame rate"):
        tiffstack.open(p)
    side = tiffstack.store_settings(p, fps=500, mm_per_px=0.02)
    rec = tiffstack.open(p)
    assert rec.fps == 500 and rec.mm_per_px == 0.02 and rec.files == [p, side]
    assert rec.is_colour and np.array_equal(rec[2], f[2])


def test_refused_stacks_name_what_is_wrong(tmp_path):
    mixed = tmp_path / "mixed.tif"
    with tifffile.TiffWriter(mixed) as w:
        w.write(np.zeros((20, 30), np.uint16), photometric="minisblack")
        w.write(np.zeros((10, 30), np.uint16), photometric="minisblack")
    with pytest.raises(tiffstack.TiffStackError, match="pages of different shapes"):
        tiffstack.open(mixed, fps=10)
    flt = tmp_path / "float.tif"
    tifffile.imwrite(flt, np.zeros((3, 20, 30), np.float32), photometric="minisblack")
    with pytest.raises(tiffstack.TiffStackError, match="float32 samples; expected 8- or 16-bit"):
        tiffstack.open(flt, fps=10)
    planar = tmp_path / "planar.tif"
    tifffile.imwrite(planar, np.zeros((3, 20, 30), np.uint8), photometric="rgb", planarconfig="separate")
    with pytest.raises(tiffstack.TiffStackError, match="separate planes"):
        tiffstack.open(planar, fps=10)
    cut = tmp_path / "cut.tif"
    tifffile.imwrite(cut, _frames(n=8), photometric="minisblack")
    data = cut.read_bytes()
    cut.write_bytes(data[:len(data) - 700])
    with pytest.raises(tiffstack.TiffStackError, match=r"cut\.tif: (TIFF stack is truncated|not a readable TIFF)"):
        tiffstack.open(cut, fps=10)


def test_values_beyond_the_stacks_bits_are_refused_on_read(tmp_path):
    p = tmp_path / "b.tif"
    f = _frames(n=7)
    f[5, 0, 0] = 60000  # frames 0, 3 and 6 are probed at open; frame 5 is not
    tifffile.imwrite(p, f, photometric="minisblack")
    rec = tiffstack.open(p, fps=10)
    assert rec.header.effective_bit_depth == 12
    rec[4]
    with pytest.raises(tiffstack.TiffStackError, match="frame 5: value 60000 does not fit the recording's 12"):
        rec[5]


def test_a_sidecar_that_is_a_device_is_refused(tmp_path):
    p = tmp_path / "s.tif"
    tifffile.imwrite(p, _frames(), photometric="minisblack")
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    os.symlink("/dev/zero", tiffstack.sidecar_path(p))
    with pytest.raises(tiffstack.TiffStackError, match="not a regular file"):
        tiffstack.open(p)
