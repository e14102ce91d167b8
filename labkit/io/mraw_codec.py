"""Bit packing of Photron `.mraw` pixel data.

`.mraw` holds frames back to back with no header. 8-bit data is one byte a value, 16-bit is
little-endian uint16; 12-bit packs two values in three bytes MSB-first
(`p0 = b0<<4 | b1>>4`, `p1 = (b1&15)<<8 | b2`) and 10-bit four values in five bytes, MSB-first.

Two decoders give the same values: numpy (big-endian 16-bit windows over the packed bytes, one
shift/mask per value: no compiler, nothing to load) and numba-compiled parallel loops
(`_mraw_kernels`: about 1.6x faster in a warm process, but slow to load in a fresh one: numba's
import, its on-disk cache and the parallel runtime; figures in BENCHMARKS.md). Large numpy decodes
run in cache-sized chunks on a few threads (numpy's ufuncs release the GIL), which also spreads
the first-touch page faults of the map and of the output over the cores. A process decodes with
numpy until it has decoded COMPILED_AFTER_BYTES in all, then loads the compiled kernels and keeps
them: a first frame or a one-off whole-file read in a new process (a worker, `labkit inspect`)
pays no start-up, a long-running reader gets the compiled speed. `unpack_file` reads and decodes
a file's bytes piece by piece (what the `.mraw` reader uses); `unpack` decodes bytes in memory. `use_compiled(True/False)`
forces either.
"""

from __future__ import annotations

import builtins
import os
import sys
import threading

import numpy as np

from ..errors import PhotronFormatError

#: packed bytes a process decodes with numpy before it loads the compiled kernels (the request
#: at hand is decoded by numpy if the total so far is below it): the kernels' load in a fresh
#: process (about 0.3 s) buys back only after a few GB of decoding (chunked, threaded numpy ran
#: at about 0.6-0.7 GB/s against numba's 1.0 GB/s on 2 cores), so a one-off whole-file read of
#: a large export stays on numpy, and a worker that goes on reading switches.
COMPILED_AFTER_BYTES = 1 * 2**30

#: numpy decodes above this many packed bytes are split into CHUNK_BYTES pieces on threads
THREADED_ABOVE_BYTES = 8 * 2**20
CHUNK_BYTES = 15 * 2**16  # a whole number of 2-, 3- and 5-byte groups (16, 12, 10 bit), ~1 MB

_state = {"decoded": 0, "force": None, "pool": None}


def use_compiled(flag: bool | None) -> None:
    """Force the compiled kernels on (True) or off (False); None: decide by volume (the default)."""
    _state["force"] = flag


def _kernels(nbytes: int):
    """The compiled kernel module if it should be used for a decode of `nbytes`, else None."""
    force = _state["force"]
    if force is False:
        return None
    mod = sys.modules.get("labkit.io._mraw_kernels")
    if mod is None and (force or _state["decoded"] >= COMPILED_AFTER_BYTES):
        from . import _mraw_kernels as mod
    return mod


def _threads() -> int:
    """Decode threads: up to 4 of the cores, fewer where OMP_NUM_THREADS says so (a Dask worker's 1)."""
    try:
        cap = int(os.environ.get("OMP_NUM_THREADS", "4"))
    except ValueError:
        cap = 4
    return max(1, min(4, cap, os.cpu_count() or 1))


def _forget_pool() -> None:
    # a forked child inherits the pool object but not its threads: work put on it would never run
    _state["pool"] = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _windows(raw: np.ndarray, group: int, count: int, offset: int) -> np.ndarray:
    """Big-endian uint16 at byte `offset` of each `group`-byte group (a strided view, no copy)."""
    return np.ndarray((count,), dtype=">u2", buffer=raw, offset=offset, strides=(group,))


def _unpack12_numpy(raw: np.ndarray, out: np.ndarray) -> None:
    g = raw.size // 3
    if not g:
        return
    o = out.reshape(g, 2)
    np.right_shift(_windows(raw, 3, g, 0), 4, out=o[:, 0], casting="unsafe")           # b0<<4 | b1>>4
    np.bitwise_and(_windows(raw, 3, g, 1), 0x0FFF, out=o[:, 1], casting="unsafe")      # (b1&15)<<8 | b2


def _unpack10_numpy(raw: np.ndarray, out: np.ndarray) -> None:
    g = raw.size // 5
    if not g:
        return
    o = out.reshape(g, 4)
    np.right_shift(_windows(raw, 5, g, 0), 6, out=o[:, 0], casting="unsafe")           # b0<<2 | b1>>6
    for k, shift in ((1, 4), (2, 2)):                                                    # straddle b1/b2, b2/b3
        np.right_shift(_windows(raw, 5, g, k), shift, out=o[:, k], casting="unsafe")
        o[:, k] &= 0x03FF
    np.bitwise_and(_windows(raw, 5, g, 3), 0x03FF, out=o[:, 3], casting="unsafe")      # (b3&3)<<8 | b4


_GROUP = {8: (1, 1), 10: (5, 4), 12: (3, 2), 16: (2, 1)}  # bits -> (bytes, values) per group


def unpack(raw: np.ndarray, bits: int, out: np.ndarray | None = None) -> np.ndarray:
    """Decode packed `.mraw` bytes into uint16 values.

    Parameters
    ----------
    raw : (n,) uint8 array
        Packed bytes; n must be a whole number of groups (3 bytes for 12-bit, 5 for 10-bit).
    bits : int
        Stored bits per value: 8, 10, 12 or 16.
    out : (m,) uint16 array, optional
        Destination with m = n * 8 // bits values.

    Returns
    -------
    (m,) uint16 array of values.
    """
    if bits not in _GROUP:
        raise PhotronFormatError(f"cannot decode {bits}-bit data (expected 8, 10, 12 or 16)")
    nbytes, nvals = _GROUP[bits]
    if raw.size % nbytes:
        raise PhotronFormatError(f"{raw.size} bytes are not a whole number of {bits}-bit groups")
    count = raw.size // nbytes * nvals
    if out is None:
        out = np.empty(count, dtype=np.uint16)
    elif out.size != count:
        raise ValueError(f"out has {out.size} values, expected {count}")
    if bits == 8:
        out[...] = raw
    elif bits == 16:
        out[...] = raw.view("<u2")
    else:
        raw = np.ascontiguousarray(raw)
        k = _kernels(raw.size)
        if k is not None:
            (k._unpack12 if bits == 12 else k._unpack10)(raw, out)
        else:
            (_unpack12_numpy if bits == 12 else _unpack10_numpy)(raw, out)
        _state["decoded"] += raw.size
    return out


def _decoder(bits: int, nbytes: int):
    """(decode(raw, out), threads) for a request of `nbytes` packed bytes."""
    if bits == 8:
        return (lambda raw, out: np.copyto(out, raw)), 1
    if bits == 16:
        return (lambda raw, out: np.copyto(out, raw.view("<u2"))), 1
    k = _kernels(nbytes)
    if k is not None:  # the kernels are parallel themselves
        return (k._unpack12 if bits == 12 else k._unpack10), 1
    fn = _unpack12_numpy if bits == 12 else _unpack10_numpy
    return fn, (_threads() if nbytes > THREADED_ABOVE_BYTES else 1)


#: outputs above this many bytes come from an anonymous map of ordinary pages (see _empty_uint16)
PLAIN_PAGES_ABOVE_BYTES = 64 * 2**20


def _empty_uint16(count: int) -> np.ndarray:
    """An uninitialised (count,) uint16 array; large ones on ordinary 4 KiB pages.

    numpy asks the kernel for transparent huge pages on large arrays; on a machine whose memory is
    fragmented (a full page cache) each huge-page fault may wait for compaction, and a fresh 0.5 GB
    output then took 1.3-4.4 s to touch against 0.66-0.80 s on ordinary pages faulted in by the
    decoding threads (BENCHMARKS.md). The map is freed with the array.
    """
    if count * 2 <= PLAIN_PAGES_ABOVE_BYTES:
        return np.empty(count, np.uint16)
    import mmap

    if not hasattr(mmap, "MAP_PRIVATE"):  # Windows: no huge pages to avoid, anonymous maps are private
        return np.frombuffer(mmap.mmap(-1, count * 2), np.uint16)
    # private: a forked child gets a copy, as with np.empty (an anonymous map is shared by default)
    m = mmap.mmap(-1, count * 2, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    if hasattr(m, "madvise") and hasattr(mmap, "MADV_NOHUGEPAGE"):
        m.madvise(mmap.MADV_NOHUGEPAGE)  # also where transparent huge pages are "always"
    return np.frombuffer(m, np.uint16)


def unpack_file(path, offset: int, nbytes: int, bits: int, out: np.ndarray | None = None) -> np.ndarray:
    """Decode `nbytes` packed bytes that start at byte `offset` of the file at `path`.

    The file is read in CHUNK_BYTES pieces into small reused buffers (on a few threads for large
    requests, each with its own handle) and each piece is decoded at once, while it is in cache.
    Reading, not mapping: a map costs a page fault per 4 KiB touched, which in a fresh process
    took longer than the decoding itself (BENCHMARKS.md, Photron cold start).

    Returns the (nbytes * 8 // bits,) uint16 values (in `out` if given).
    """
    if bits not in _GROUP:
        raise PhotronFormatError(f"cannot decode {bits}-bit data (expected 8, 10, 12 or 16)")
    group, nvals = _GROUP[bits]
    if nbytes % group:
        raise PhotronFormatError(f"{nbytes} bytes are not a whole number of {bits}-bit groups")
    count = nbytes // group * nvals
    if out is None:
        out = _empty_uint16(count)
    elif out.size != count:
        raise ValueError(f"out has {out.size} values, expected {count}")
    decode, threads = _decoder(bits, nbytes)
    local = threading.local()
    handles = []

    def piece(start: int) -> None:
        stop = min(nbytes, start + CHUNK_BYTES)
        if not hasattr(local, "f"):
            local.f = builtins.open(path, "rb", buffering=0)
            local.buf = np.empty(min(CHUNK_BYTES, nbytes), np.uint8)
            handles.append(local.f)
        view = local.buf[:stop - start]
        local.f.seek(offset + start)
        got, mv = 0, memoryview(view)
        while got < len(mv):  # network and FUSE file systems may return less than asked
            n = local.f.readinto(mv[got:])
            if not n:
                raise PhotronFormatError(f"{path}: ended at byte {offset + start + got}; expected "
                                         f"{offset + nbytes} bytes (was the file cut short while open?)")
            got += n
        decode(view, out[start // group * nvals:stop // group * nvals])

    try:
        if threads == 1 or nbytes <= CHUNK_BYTES:
            for start in range(0, nbytes, CHUNK_BYTES):
                piece(start)
        else:
            from concurrent.futures import wait

            if _state["pool"] is None:
                from concurrent.futures import ThreadPoolExecutor

                _state["pool"] = ThreadPoolExecutor(_threads(), thread_name_prefix="mraw-decode")
            futures = [_state["pool"].submit(piece, s) for s in range(0, nbytes, CHUNK_BYTES)]
            # every piece finishes (or fails) before the handles close and before this returns:
            # no thread reads a closed handle or writes into `out` after the caller has it
            wait(futures)
            for fut in futures:
                fut.result()  # the first error, in file order
    finally:
        for f in handles:
            f.close()
    if bits in (10, 12):
        _state["decoded"] += nbytes
    return out


def pack(values: np.ndarray, bits: int) -> np.ndarray:
    """Encode uint16 values into `.mraw` bytes (the inverse of `unpack`).

    Values must fit in `bits`; a value that does not is an error, not silently masked.
    """
    if bits not in _GROUP:
        raise PhotronFormatError(f"cannot encode {bits}-bit data (expected 8, 10, 12 or 16)")
    flat = np.ascontiguousarray(values).reshape(-1)
    if flat.size and int(flat.max()) >= (1 << bits):
        raise PhotronFormatError(f"value {int(flat.max())} does not fit in {bits} bits")
    nbytes, nvals = _GROUP[bits]
    if flat.size % nvals:
        raise PhotronFormatError(f"{flat.size} values are not a whole number of {bits}-bit groups")
    if bits == 8:
        return flat.astype(np.uint8)
    if bits == 16:
        return flat.astype("<u2").view(np.uint8)
    flat = flat.astype(np.uint16, copy=False)
    out = np.empty(flat.size // nvals * nbytes, dtype=np.uint8)
    from . import _mraw_kernels as k  # writing: the simulated camera and tests, not a cold-start path

    (k._pack12 if bits == 12 else k._pack10)(flat, out)
    return out
