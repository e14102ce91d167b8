"""The session store's commits (labkit.io.store): journaled, applied in place, recovered after a kill,
readers never see half a commit, lock waits name the holder, free space reused or compacted."""

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest

from labkit.errors import SessionError
from labkit.io import store
from labkit.io.session import Session

ROOT = Path(__file__).resolve().parents[1]
WHERE = "reconstruction/rec_00001/run"


def _row(i):
    return {"frame": i, "t_s": i * 1e-4, "ok": True, "reason": "", "volume_mm3": 4.0 + 0.001 * i}


def _contours(i):
    return {"in_plane_xz": np.full((6, 2), float(i)), "out_of_plane_yz": np.full((4, 2), float(i))}


def _python(code: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    full = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=full, capture_output=True, text=True,
                          timeout=timeout)


def _filled(tmp_path, n=20) -> Session:
    s = Session.create(tmp_path / "s.h5")
    s.store_frames(WHERE, [(_row(i), _contours(i), None) for i in range(n)], run_attrs={"variant": "C"})
    return s


def test_a_failed_transaction_changes_nothing(tmp_path):
    s = _filled(tmp_path)
    before = s.path.read_bytes()
    with pytest.raises(RuntimeError):
        with s.transaction() as f:
            del f[WHERE]
            f.attrs["name"] = "changed"
            raise RuntimeError("boom")
    assert s.path.read_bytes() == before and not store.journal_path(s.path).exists()
    assert s.frame_status(WHERE).complete == set(range(20))


def test_a_commit_writes_what_it_changes_not_the_file(tmp_path):
    s = _filled(tmp_path, 400)
    size = s.path.stat().st_size
    pf = store.PagedFile(s.path)
    with h5py.File(pf, "r+") as f:
        f["reconstruction/rec_00001/run/volume_mm3"][5] = 1.0
    try:
        assert 0 < pf.changed_bytes <= 16 * store.PAGE < size  # a few pages of a file many times larger
    finally:
        pf.close()


def test_a_torn_journal_is_dropped_and_the_file_kept(tmp_path):
    s = _filled(tmp_path)
    before = s.path.read_bytes()
    r = _python(f"""
        from labkit.io.session import Session
        s = Session({str(s.path)!r})
        s.store_frame({WHERE!r}, {{"frame": 99, "ok": False, "reason": "x"}})
        """, env={"LABKIT_STORE_CRASH_IN_JOURNAL": "200"})
    assert r.returncode == 9, r.stderr
    assert store.journal_path(s.path).exists() and s.path.read_bytes() == before
    assert 99 not in Session(s.path).frame_status(WHERE).complete  # opening dropped the torn journal
    assert not store.journal_path(s.path).exists()


@pytest.mark.parametrize("after_pages", [0, 1, 3])
def test_a_kill_during_the_apply_is_replayed(tmp_path, after_pages):
    """Killed after the journal's commit marker, part way through writing pages in place: the next
    open replays the commit, so nothing committed is lost and no frame is half there."""
    s = _filled(tmp_path)
    r = _python(f"""
        import numpy as np
        from labkit.io.session import Session
        s = Session({str(s.path)!r})
        s.store_frames({WHERE!r}, [({{"frame": i, "ok": True, "reason": "", "volume_mm3": 5.0}},
                                    {{"in_plane_xz": np.zeros((6, 2))}}, None) for i in range(20, 60)])
        """, env={"LABKIT_STORE_CRASH_AFTER_PAGES": str(after_pages)})
    assert r.returncode == 9, r.stderr
    assert store.journal_path(s.path).exists()
    st = Session(s.path).frame_status(WHERE)
    assert st.clean and st.complete == set(range(60))
    assert not store.journal_path(s.path).exists()
    with h5py.File(s.path, "r") as f:  # plain h5py reads it afterwards
        assert len(f[WHERE]["frame"]) == 60


def test_readers_see_whole_commits_while_another_process_writes(tmp_path):
    s = _filled(tmp_path, 5)
    writer = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import numpy as np
        from labkit.io.session import Session
        s = Session({str(s.path)!r})
        for i in range(5, 125):
            s.store_frame({WHERE!r}, {{"frame": i, "ok": True, "reason": "", "volume_mm3": 4.0}},
                          {{"in_plane_xz": np.zeros((6, 2))}})
        """)], env=dict(os.environ, PYTHONPATH=str(ROOT)))
    seen = []
    try:
        while writer.poll() is None:
            st = s.frame_status(WHERE)
            assert st.clean, st  # never a row without its contours
            seen.append(len(st.complete))
    finally:
        writer.wait(timeout=300)
    assert writer.returncode == 0
    assert seen == sorted(seen) and len(set(seen)) > 3  # reads happened during the writes, and only grew
    assert s.frame_status(WHERE).complete == set(range(125))


def test_a_lock_wait_names_the_holder_and_gives_up(tmp_path):
    s = _filled(tmp_path, 2)
    ready = tmp_path / "ready"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import pathlib, time
        from labkit.io.session import Session
        with Session({str(s.path)!r}).transaction() as f:
            pathlib.Path({str(ready)!r}).write_text("x")
            time.sleep(20)
        """)], env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        for _ in range(600):
            if ready.exists():
                break
            threading.Event().wait(0.05)
        with pytest.raises(SessionError, match=rf"still locked after 0.5 s by pid {holder.pid} on .*since"):
            with s.transaction(lock_timeout_s=0.5):
                pass
        assert s.frame_status(WHERE).complete == {0, 1}  # reading goes on while another process writes
    finally:
        holder.kill()
        holder.wait()


def test_frame_commits_cost_bounded_space_and_compact_returns_it(tmp_path):
    """100 frames stored one commit each: a bounded overhead per commit over 100 frames stored in one
    (HDF5 leaves a few kB of freed metadata per commit; an unchanged 20 kB attribute passed again is
    not rewritten), and compact brings the file back to about the one-commit size."""
    one = Session.create(tmp_path / "one.h5")
    one.store_frames(WHERE, [(_row(i), _contours(i), None) for i in range(100)], run_attrs={"variant": "C"})
    each = Session.create(tmp_path / "each.h5")
    setup = {"variant": "C", "setup": {"blob": "x" * 20000}}
    for i in range(100):
        each.store_frame(WHERE, _row(i), _contours(i), run_attrs=setup if i % 10 == 0 else None)
    size_one, size_each = one.path.stat().st_size, each.path.stat().st_size
    assert (size_each - size_one - 20000) / 100 < 8000, (size_each, size_one)  # bytes per commit
    before, after = each.compact()
    assert before == size_each and after < 1.3 * (size_one + 20000) and after == each.path.stat().st_size
    assert Session(each.path).frame_status(WHERE).complete == set(range(100))


def test_a_claim_refuses_a_second_holder_by_name_and_is_released(tmp_path):
    from labkit.errors import SessionError
    from labkit.io import store

    p = tmp_path / "s.h5"
    p.write_bytes(b"")
    with store.claim(p, "reprocess"):
        with pytest.raises(SessionError, match=r"s\.h5: another labkit runs reprocess on it: held by pid \d+ on "):
            with store.claim(p, "reprocess"):
                pass
        with store.claim(p, "export"):  # another purpose is independent
            pass
    with store.claim(p, "reprocess"):  # released when the first holder is done
        pass
