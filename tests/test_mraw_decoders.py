"""The two .mraw decoders (numpy, numba-compiled) give identical values; small reads never load numba."""

import subprocess
import sys

import numpy as np
import pytest

from labkit.io import mraw_codec


@pytest.mark.parametrize("bits,per_group", [(12, 2), (10, 4)])
@pytest.mark.parametrize("groups", [0, 1, 7, 100003])
def test_numpy_and_compiled_decoders_agree(bits, per_group, groups):
    values = np.random.default_rng(bits * groups).integers(0, 1 << bits, groups * per_group, dtype=np.uint16)
    values[:per_group] = (1 << bits) - 1 if groups else values[:0]  # all bits set in the first group
    raw = mraw_codec.pack(values, bits)
    try:
        mraw_codec.use_compiled(False)
        a = mraw_codec.unpack(raw, bits)
        mraw_codec.use_compiled(True)
        b = mraw_codec.unpack(raw, bits)
    finally:
        mraw_codec.use_compiled(None)
    np.testing.assert_array_equal(a, values)
    np.testing.assert_array_equal(b, values)


def test_reading_a_frame_loads_neither_numba_nor_cv2(photron_dir):
    """A fresh process reading one frame of a real 12-bit camera export imports no numba, no cv2."""
    code = ("import sys; from labkit.io import photron\n"
            f"r = photron.open({str(photron_dir / 'ball_12bit.cihx')!r}); x = r[0]\n"
            "print(int(x.sum()), 'numba' in sys.modules, 'cv2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1:] == ["False", "False"]
    import pyMRAW

    video, _ = pyMRAW.load_video(str(photron_dir / "ball_12bit.cihx"))  # the third-party reader agrees
    assert int(out[0]) == int(video[0].astype(np.int64).sum())
