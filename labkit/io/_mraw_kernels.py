"""numba-compiled, parallel 10/12-bit kernels for `labkit.io.mraw_codec` (imported only when worth it).

Loading them is slow in a fresh process (numba's import, the on-disk cache and the parallel
runtime's start), so `mraw_codec` decodes with numpy until a process has decoded enough data for
the faster compiled loop to pay that back (figures in BENCHMARKS.md).
"""

from __future__ import annotations

import numba as nb
import numpy as np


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
