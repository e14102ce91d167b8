"""The local worker pool: every task's result once, in the caller; a killed worker's tasks redone."""

import os
import signal
import time

import pytest

from labkit.campaign.pool import run_tasks
from labkit.errors import LabkitError


def square(x):
    return x * x, os.getpid()


def die_once(x, marker):
    """Kills its own process the first time any task runs (the marker file says it happened)."""
    if not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return x, os.getpid()


def always_die(x):
    os.kill(os.getpid(), signal.SIGKILL)


def fail_on(x, bad):
    if x == bad:
        raise ValueError(f"task {x} is bad")
    return x


def sleep_unless_first(x):
    if x:
        time.sleep(60)
    return x, os.getpid()


def test_every_result_once_in_the_caller():
    got = {}
    pools = run_tasks(square, [(i,) for i in range(7)], 2, lambda i, out: got.setdefault(i, out))
    assert pools == 1 and sorted(got) == list(range(7))
    assert all(v == i * i for i, (v, _) in got.items())
    pids = {pid for _, pid in got.values()}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_a_killed_workers_tasks_are_redone(tmp_path):
    got = []
    pools = run_tasks(die_once, [(i, str(tmp_path / "died")) for i in range(5)], 2, lambda i, out: got.append(i))
    assert (tmp_path / "died").exists() and pools == 2
    assert sorted(got) == list(range(5))  # each result handed over once


def test_a_worker_that_always_dies_is_given_up_with_a_clear_error():
    got = []
    with pytest.raises(LabkitError, match=r"died 2 times in a row.*3 task\(s\) left undone"):
        run_tasks(always_die, [(i,) for i in range(3)], 2, lambda i, out: got.append(i), max_fruitless_restarts=1)
    assert got == []


def test_a_tasks_exception_is_raised_here():
    got = []
    with pytest.raises(ValueError, match="task 2 is bad"):
        run_tasks(fail_on, [(i, 2) for i in range(3)], 1, lambda i, out: got.append(out))
    assert 2 not in got


def test_an_interrupt_in_the_caller_stops_the_workers():
    """KeyboardInterrupt (Ctrl-C) while the pool is busy: raised at once, the busy worker stopped."""
    seen = []

    def on_result(i, out):
        seen.append(out[1])
        raise KeyboardInterrupt

    t = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        run_tasks(sleep_unless_first, [(0,), (1,)], 2, on_result)
    assert time.perf_counter() - t < 30  # the 60 s task was not waited for
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):  # the worker that ran the first task is gone with the pool
        os.kill(seen[0], 0)


def test_bad_worker_counts_are_refused():
    with pytest.raises(LabkitError, match="workers 0"):
        run_tasks(square, [(1,)], 0, lambda i, out: None)
