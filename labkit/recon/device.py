"""Where torch runs and how: the device (CUDA when present, else CPU), denormal flushing and the
allocator of a process that reconstructs.

Denormal floats (below 1.2e-38) are computed in microcode on x86 cores, several times slower
(`benchmarks/bench_denormal.py`). Training sets flushing for its whole process
(`flush_denormals`); inference flushes only inside its own loops (`denormals_flushed`) and leaves
the process as it found it.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch

_GLOBAL_FLUSH = False
_MALLOC_TUNED: bool | None = None  # None: not tried yet in this process


def pick_device() -> torch.device:
    """CUDA when present, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def flush_denormals() -> None:
    """Treat denormal floats as zero on the CPU for the rest of the process (training loops)."""
    global _GLOBAL_FLUSH
    _GLOBAL_FLUSH = True
    torch.set_flush_denormal(True)


@contextlib.contextmanager
def denormals_flushed() -> Iterator[None]:
    """Flush denormals inside the block only; a process that set it for good (`flush_denormals`) keeps it."""
    if _GLOBAL_FLUSH:
        yield
        return
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def roomy_malloc() -> bool:
    """Let this process keep the memory it frees for its next frame (glibc only; process-wide, so
    called by the processes that reconstruct: the CLI's commands and reprocess's workers, not by
    the library functions).

    glibc returns a freed block above its mmap threshold to the system at once, so a frame's large
    temporaries (grids, feature maps, meshes) are fresh mmaps and page faults every frame: raising
    the mmap threshold to 64 MB and the trim threshold to 128 MB made a frame at 128^3 10-15 %
    faster in `labkit reconstruct` (0.25 -> 0.23 s at 2 threads, 0.34 -> 0.29 s at 1; benchmarks/
    bench_reprocess.py's plain loop, 24 frames). In Dask workers it matters twice over: the nanny
    sets MALLOC_TRIM_THRESHOLD_=65536, which also pins the mmap threshold at 128 kB, and a frame
    cost twice its CPU time there. The memory kept is bounded by a frame's peak. Returns True
    where the thresholds were set."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED is None:
        _MALLOC_TUNED = False
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6")
            m_trim_threshold, m_mmap_threshold = -1, -3
            _MALLOC_TUNED = bool(libc.mallopt(m_mmap_threshold, 64 << 20) and libc.mallopt(m_trim_threshold, 128 << 20))
        except (OSError, AttributeError):  # not glibc: its allocator has its own rules
            pass
    return _MALLOC_TUNED
