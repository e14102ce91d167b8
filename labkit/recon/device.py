"""Where torch runs and how: the device (CUDA when present, else CPU) and denormal flushing.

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
