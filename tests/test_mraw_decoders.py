"""The two .mraw decoders (numpy, numba-compiled) give identical values; small reads never load numba."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from labkit.errors import PhotronFormatError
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



@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("bits,per_group", [(8, 1), (10, 4), (12, 2), (16, 1)])
def test_file_decode_in_threaded_chunks(bits, per_group, compiled, tmp_path, monkeypatch):
    """Reading a file piece by piece (on threads) loses nothing at chunk edges, a short last chunk
    or an offset, and a file cut short while open is an error naming the file, not zeros."""
    monkeypatch.setattr(mraw_codec, "THREADED_ABOVE_BYTES", 100)
    monkeypatch.setattr(mraw_codec, "CHUNK_BYTES", 30 * 4)  # whole groups of 1, 2, 3 and 5 bytes
    monkeypatch.setattr(mraw_codec, "PLAIN_PAGES_ABOVE_BYTES", 0)  # the output from an anonymous map
    monkeypatch.setattr(mraw_codec, "_threads", lambda: 4)  # threads also on a 1-core runner
    monkeypatch.setattr(mraw_codec, "_state", {**mraw_codec._state, "pool": None})
    real = mraw_codec._decoder

    def yielding(bits, nbytes):  # give the other threads a chance between read and decode
        fn, threads = real(bits, nbytes)
        return (lambda raw, out: (time.sleep(0.0005), fn(raw, out))), (4 if threads > 1 or bits in (8, 16) else 1)
    monkeypatch.setattr(mraw_codec, "_decoder", yielding)
    values = np.random.default_rng(bits).integers(0, 1 << bits, 4001 * per_group, dtype=np.uint16)
    raw = mraw_codec.pack(values, bits)
    assert raw.size % mraw_codec.CHUNK_BYTES  # the last chunk is a short one
    path = tmp_path / "x.mraw"
    path.write_bytes(b"\x01" * 10 + raw.tobytes())
    try:
        mraw_codec.use_compiled(compiled)
        np.testing.assert_array_equal(mraw_codec.unpack_file(path, 10, raw.size, bits), values)
        with pytest.raises(PhotronFormatError, match="x.mraw: ended at byte"):
            mraw_codec.unpack_file(path, 10 + 30 * 4, raw.size, bits)
    finally:
        mraw_codec.use_compiled(None)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork is POSIX")
def test_forked_child_reads_and_owns_its_arrays(tmp_path, monkeypatch):
    """After a threaded read, a forked child still reads (the parent's pool has no threads in it),
    and a large output is the child's own copy, as an np.empty array would be."""
    import multiprocessing

    monkeypatch.setattr(mraw_codec, "THREADED_ABOVE_BYTES", 100)
    monkeypatch.setattr(mraw_codec, "CHUNK_BYTES", 30 * 4)
    monkeypatch.setattr(mraw_codec, "PLAIN_PAGES_ABOVE_BYTES", 0)
    monkeypatch.setattr(mraw_codec, "_threads", lambda: 2)
    values = np.random.default_rng(5).integers(0, 4096, 2000, dtype=np.uint16)
    path = tmp_path / "x.mraw"
    path.write_bytes(mraw_codec.pack(values, 12).tobytes())
    try:
        mraw_codec.use_compiled(False)
        parent = mraw_codec.unpack_file(path, 0, path.stat().st_size, 12)
        ctx = multiprocessing.get_context("fork")
        q = ctx.Queue()

        def child():
            got = mraw_codec.unpack_file(path, 0, path.stat().st_size, 12)
            parent[:10] = 7  # the child's copy only
            q.put(bool((got == values).all()))
        p = ctx.Process(target=child)
        p.start()
        p.join(30)
        alive = p.is_alive()
        if alive:
            p.kill()
        assert not alive, "the forked child hung on its read"
        assert q.get(timeout=5) is True
        np.testing.assert_array_equal(parent, values)
    finally:
        mraw_codec.use_compiled(None)
