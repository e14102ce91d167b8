"""Test helper: run a Python writer loop in a child process and SIGKILL it mid-write."""

from __future__ import annotations

import os
import subprocess
import sys
import time


def kill_writer(script: str, kill_after_s: float, *args: str) -> int:
    """Start `script` (which prints one line per completed write), wait for its first completed
    write (imports are slow on a busy CI machine), let it run `kill_after_s` more, SIGKILL it.
    Returns how many writes it reported complete."""
    proc = subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    first = proc.stdout.readline()
    time.sleep(kill_after_s)
    proc.kill()
    out, _ = proc.communicate()
    return len((first + out).split())
