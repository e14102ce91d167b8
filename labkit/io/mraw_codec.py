"""Bit packing of Photron `.mraw` pixel data.

`.mraw` holds frames back to back with no header. 8-bit data is one byte a value, 16-bit is
little-endian uint16; 12-bit packs two values in three bytes MSB-first
(`p0 = b0<<4 | b1>>4`, `p1 = (b1&15)<<8 | b2`) and 10-bit four values in five bytes, MSB-first.

Two decoders give the same values: numpy (big-endian 16-bit windows over the packed bytes, one
shift/mask per value: no compiler, nothing to load) and numba-compiled parallel loops
(`_mraw_kernels`: faster on large reads, but slow to load in a fresh process: numba's import,
its on-disk cache and the parallel runtime; figures in BENCHMARKS.md). A
process decodes with numpy until it has decoded COMPILED_AFTER_BYTES in all, or a single call
asks for at least that much, then loads the compiled kernels and keeps them: a first frame or a
one-off whole-file read in a new process (a worker, `labkit inspect`) pays no start-up, a
long-running reader gets the compiled speed. `use_compiled(True/False)` forces either.
"""

from __future__ import annotations

import sys

import numpy as np

from ..errors import PhotronFormatError

#: packed bytes a process decodes with numpy before it loads the compiled kernels (counting the
#: request at hand): about the data numpy decodes in the time the kernels take to load, so neither
#: choice loses much. In a fresh process numpy's 12-bit unpack (with the output's first-touch page
#: faults) ran at about 0.33 GB/s and the kernels' load took about 0.3 s (BENCHMARKS.md, Photron
#: cold start), so 64 MiB; a first frame stays on numpy and needs no numba at all.
COMPILED_AFTER_BYTES = 64 * 2**20

_state = {"decoded": 0, "force": None}


def use_compiled(flag: bool | None) -> None:
    """Force the compiled kernels on (True) or off (False); None: decide by volume (the default)."""
    _state["force"] = flag


def _kernels(nbytes: int):
    """The compiled kernel module if it should be used for a decode of `nbytes`, else None."""
    force = _state["force"]
    if force is False:
        return None
    mod = sys.modules.get("labkit.io._mraw_kernels")
    if mod is None and (force or _state["decoded"] + nbytes >= COMPILED_AFTER_BYTES):
        from . import _mraw_kernels as mod
    return mod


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
