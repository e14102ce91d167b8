"""Ctrl-C at safe points: a first SIGINT is recorded and acted on between units of work.

    with deferred_interrupt() as stop:
        for export in exports:
            register(export)          # an HDF5 transaction: never cut in the middle
            stop.check()              # raises KeyboardInterrupt here if Ctrl-C was pressed

A KeyboardInterrupt raised inside a C callback (h5py's, numba's, a decoder's) can be swallowed
there and the work simply goes on; a handler that only records the signal cannot be lost. The
first Ctrl-C is recorded (the unit in progress completes); a second one raises KeyboardInterrupt
at once, and is recorded too, so that even if that one is swallowed the next `check()` stops.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator


class Interrupt:
    """What `deferred_interrupt` yields: `pressed` counts Ctrl-Cs, `check()` acts on them."""

    def __init__(self):
        self.pressed = 0

    def _handler(self, signum, frame):
        self.pressed += 1
        if self.pressed > 1:
            raise KeyboardInterrupt

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C was pressed since the block began."""
        if self.pressed:
            raise KeyboardInterrupt


@contextlib.contextmanager
def deferred_interrupt() -> Iterator[Interrupt]:
    """Record SIGINT inside the block (see the module docstring); on leaving, a recorded Ctrl-C that
    no `check()` acted on is raised as KeyboardInterrupt. Outside the main thread it does nothing."""
    stop = Interrupt()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    old = signal.signal(signal.SIGINT, stop._handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, old)
    stop.check()
