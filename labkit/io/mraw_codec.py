"""Bit packing of Photron `.mraw` pixel data.

`.mraw` holds frames back to back with no header. 8-bit data is one byte a value, 16-bit is
little-endian uint16; 12-bit packs two values in three bytes MSB-first
(`p0 = b0<<4 | b1>>4`, `p1 = (b1&15)<<8 | b2`) and 10-bit four values in five bytes, MSB-first.

The 10/12-bit kernels are numba-compiled and parallel: a pure-numpy unpack is an order of
magnitude slower (benchmarks/bench_photron.py, figures in BENCHMARKS.md).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..errors import PhotronFormatError


@nb.njit(parallel=True, cache=True, nogil=True)
def _unpack12(src, out):
    for i in nb.prange(src.shape[0] // 3):
        b0 = np.uint16(src[3 * i])
        b1 = np.uint16(src[3 * i + 1])
        b2 = np.uint16(src[3 * i + 2])
        out[2 * i] = (b0 << 4) | (b1 >> 4)
        out[2 * i + 1] = ((b1 & 15) << 8) | b2


@nb.njit(parallel=True, cache=True, nogil=True)
def _pack12(src, out):
    for i in nb.prange(src.shape[0] // 2):
        p0 = src[2 * i]
        p1 = src[2 * i + 1]
        out[3 * i] = np.uint8((p0 >> 4) & 255)
        out[3 * i + 1] = np.uint8(((p0 & 15) << 4) | ((p1 >> 8) & 15))
        out[3 * i + 2] = np.uint8(p1 & 255)


@nb.njit(parallel=True, cache=True, nogil=True)
def _unpack10(src, out):
    for i in nb.prange(src.shape[0] // 5):
        b0 = np.uint16(src[5 * i])
        b1 = np.uint16(src[5 * i + 1])
        b2 = np.uint16(src[5 * i + 2])
        b3 = np.uint16(src[5 * i + 3])
        b4 = np.uint16(src[5 * i + 4])
        out[4 * i] = (b0 << 2) | (b1 >> 6)
        out[4 * i + 1] = ((b1 & 63) << 4) | (b2 >> 4)
        out[4 * i + 2] = ((b2 & 15) << 6) | (b3 >> 2)
        out[4 * i + 3] = ((b3 & 3) << 8) | b4


@nb.njit(parallel=True, cache=True, nogil=True)
def _pack10(src, out):
    for i in nb.prange(src.shape[0] // 4):
        p0 = src[4 * i]
        p1 = src[4 * i + 1]
        p2 = src[4 * i + 2]
        p3 = src[4 * i + 3]
        out[5 * i] = np.uint8((p0 >> 2) & 255)
        out[5 * i + 1] = np.uint8(((p0 & 3) << 6) | ((p1 >> 4) & 63))
        out[5 * i + 2] = np.uint8(((p1 & 15) << 4) | ((p2 >> 6) & 15))
        out[5 * i + 3] = np.uint8(((p2 & 63) << 2) | ((p3 >> 8) & 3))
        out[5 * i + 4] = np.uint8(p3 & 255)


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
    elif bits == 12:
        _unpack12(raw, out)
    else:
        _unpack10(raw, out)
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
    (_pack12 if bits == 12 else _pack10)(flat, out)
    return out
