"""Fuzz tests: seeded mutations of real inputs must end in a one-line LabkitError, in bounded time and memory.

The mutations (tests/fuzzing.py) start from the real Photron headers in tests/data/photron and the
shipped protocols/*.yaml and rig file, and cover each class of bad input issue 16 found: integer
fields as 1e400/inf/400 digits, non-finite or negative fps/shutter/effective bits, deep XML and
YAML, control bytes, image sequences whose channels disagree with the header, non-UTF-8 and
non-regular files (FIFO, /dev/urandom, folders), unknown simulator faults, NUL in names, and
protocols that expand into millions of units. Most cases run in this process under a wall-clock
alarm; the classes that used to hang or exhaust memory run in a child process with an address-space
limit. A few cases run as real `labkit` processes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

import fuzzing
from labkit.paths import safe_name

ROOT = Path(__file__).resolve().parent.parent
N_CASES = {"photron": 180, "protocol": 100, "rig": 60}
CASE_TIMEOUT_S = 5.0  # generous for a shared 2-core machine; a good case takes milliseconds
GUARDED = ("not_regular", "memory", "big_count", "deep_yaml", "deep_xml")


def _cases(corpus, tmp_path, n, seed=1):
    gen = {"photron": fuzzing.photron_cases, "protocol": fuzzing.protocol_cases, "rig": fuzzing.rig_cases}[corpus]
    return gen(tmp_path / corpus, n, seed)


def _check(outcomes):
    """Every outcome is 'ok' or a one-line LabkitError; the failures are listed by class."""
    bad = [(kind, note, outcome, msg) for kind, note, outcome, msg in outcomes if outcome not in ("ok", "error")]
    assert not bad, "\n".join(f"{k} [{n}]: {o}: {m}" for k, n, o, m in bad[:20])


@pytest.mark.parametrize("corpus", ["photron", "protocol", "rig"])
def test_mutations_end_in_one_line_errors(corpus, tmp_path):
    cases = [c for c in _cases(corpus, tmp_path, N_CASES[corpus]) if c.kind not in ("memory", "not_regular")]
    outcomes = []
    for c in cases:
        outcome, msg, _ = fuzzing.run_guarded(fuzzing.api_case, c, corpus, timeout_s=CASE_TIMEOUT_S)
        outcomes.append((c.kind, c.note, outcome, msg))
    _check(outcomes)
    kinds = Counter(k for k, _, o, _ in outcomes if o == "error")
    # each class is exercised and refused at least sometimes (a generator that stopped mutating fails here)
    for kind in {c.kind for c in cases} - {"markup", "control_bytes", "lines", "name", "bytes", "cih_bytes"}:
        assert kinds[kind] > 0, f"no {kind} case was refused"


def test_header_text_reaches_no_terminal_unescaped(tmp_path):
    """Control bytes (ESC, CSI, BEL) in header fields are escaped at parse time; markup text is kept as is."""
    from labkit.io.cih import read_header

    seen = 0
    for c in _cases("photron", tmp_path, 90):
        if c.kind not in ("control_bytes", "markup"):
            continue
        outcome, _, _ = fuzzing.run_guarded(read_header, c.path, timeout_s=CASE_TIMEOUT_S)
        if outcome != "ok":
            continue  # NUL/ESC are not allowed in XML at all: refused, also fine
        seen += 1
        h = read_header(c.path)
        for value in [*h.summary().values(), *h.extra.values(), *h.extra]:
            if isinstance(value, str):
                assert not any(ord(ch) < 32 or 0x7F <= ord(ch) <= 0x9F for ch in value), repr(value)
    assert seen >= 10


def test_effective_bit_depth_1e400_is_a_clear_error(tmp_path):
    from labkit.errors import PhotronFormatError
    from labkit.io import photron

    raw = (fuzzing.PHOTRON / "beam.cihx").read_bytes().replace(b"<depth>12</depth>", b"<depth>1e400</depth>")
    (tmp_path / "beam.cihx").write_bytes(raw)
    os.symlink(fuzzing.PHOTRON / "beam.mraw", tmp_path / "beam.mraw")
    with pytest.raises(PhotronFormatError, match=r"'imageDataInfo/effectiveBit/depth' has value '1e400', expected a "
                                                 r"finite number"):
        photron.open(tmp_path / "beam.cihx")


_CHILD = r"""
import json, resource, sys
sys.path.insert(0, {tests!r})
import fuzzing
from pathlib import Path
# 1.5 GiB of address space above what the imports took: a blow-up becomes a MemoryError, not a swap storm
soft = int(open("/proc/self/statm").read().split()[0]) * resource.getpagesize() + 1536 * 2**20
resource.setrlimit(resource.RLIMIT_AS, (soft, resource.RLIM_INFINITY))
out = []
for corpus, kind, note, path, rig in json.loads(sys.argv[1]):
    case = fuzzing.Case(kind, Path(path), note, Path(rig) if rig else None)
    outcome, msg, seconds = fuzzing.run_guarded(fuzzing.api_case, case, corpus, timeout_s={timeout})
    out.append([corpus, kind, note, outcome, msg])
print(json.dumps(out))
"""


def test_hang_and_memory_classes_under_limits(tmp_path):
    """FIFOs, /dev/urandom, huge sequence headers, alias bombs, 10**7-drop protocols: bounded time and memory."""
    jobs = []
    for corpus, n in N_CASES.items():
        for c in _cases(corpus, tmp_path, n // 2, seed=2):
            if c.kind in GUARDED:
                jobs.append([corpus, c.kind, c.note, str(c.path), str(c.rig) if c.rig else None])
    assert {j[1] for j in jobs} >= {"not_regular", "memory", "big_count"}
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    code = _CHILD.format(tests=str(ROOT / "tests"), timeout=CASE_TIMEOUT_S)
    res = subprocess.run([sys.executable, "-c", code, json.dumps(jobs)], capture_output=True, text=True,
                         timeout=120, env=env, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    outcomes = [(kind, note, outcome, msg) for _, kind, note, outcome, msg in json.loads(res.stdout)]
    assert len(outcomes) == len(jobs)
    _check(outcomes)
    assert all(o == "error" for k, _, o, _ in outcomes if k in ("not_regular", "memory", "big_count"))


def _labkit(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", COLUMNS="200")
    return subprocess.Popen([sys.executable, "-m", "labkit.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)


def test_cli_processes_exit_1_with_one_line(tmp_path):
    """`labkit inspect` and `labkit run --dry-run` on bad files: exit 1, one line on stderr, no traceback."""
    by_kind = {}
    for c in _cases("photron", tmp_path, 40, seed=3):
        if c.kind in ("int_overflow", "deep_xml", "effective_bits", "not_regular", "channels", "bad_float"):
            by_kind.setdefault((c.kind, c.note), c)
    inspect_cases = [c for c in by_kind.values()
                     if fuzzing.run_guarded(fuzzing.api_photron, c.path, timeout_s=CASE_TIMEOUT_S)[0] == "error"][:4]
    protos = {}
    for c in _cases("protocol", tmp_path, 40, seed=3):
        protos.setdefault(c.kind, c)
    rigs = {}
    for c in _cases("rig", tmp_path, 20, seed=3):
        rigs.setdefault(c.kind, c)
    runs = [["run", protos[k].path, "--rig", protos[k].rig, "--dry-run"]
            for k in ("big_count", "non_utf8", "not_regular") if k in protos]
    runs += [["run", fuzzing.PROTOCOLS / "drop_series.yaml", "--rig", rigs[k].path, "--dry-run"]
             for k in ("faults", "leds") if k in rigs]
    assert len(inspect_cases) >= 4 and len(runs) >= 5
    procs = [(["inspect", c.path], _labkit("inspect", c.path, cwd=tmp_path)) for c in inspect_cases]
    procs += [(args, _labkit(*args, cwd=tmp_path)) for args in runs]
    for args, p in procs:
        out, err = p.communicate(timeout=60)
        shown = f"labkit {' '.join(map(str, args))}: rc {p.returncode}, stderr {err!r}"
        assert p.returncode == 1, shown
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, shown
        assert err.startswith("error:"), shown


@pytest.mark.parametrize("name,expected", [
    ("PDMS orientation campaign", "PDMS_orientation_campaign"), ("../../..", "unnamed"), ("/etc/passwd", "etc_passwd"),
    ("a\x00b", "a_b"), ("..hidden", "hidden"), ("", "unnamed"), ("x" * 300, "x" * 100), ("Küvette 1", "Kuvette_1"),
])
def test_safe_name_stays_in_its_folder(name, expected, tmp_path):
    got = safe_name(name)
    assert got == expected
    assert (tmp_path / f"{got}.h5").resolve().parent == tmp_path.resolve()


def test_session_of_a_traversing_protocol_name_stays_beside_the_exports(tmp_path):
    """A protocol named "../../.." gets its default session in the export folder, nowhere else."""
    from click.testing import CliRunner

    from labkit.cli import cli

    work = tmp_path / "a" / "b" / "c"
    work.mkdir(parents=True)
    (work / "rig.yaml").write_text((fuzzing.PROTOCOLS / fuzzing.RIG_FILE).read_text())
    (work / "p.yaml").write_text('name: "../../.."\nsteps:\n  - prompt: {message: "Mount [/] the [red substrate"}\n')
    res = CliRunner().invoke(cli, ["run", str(work / "p.yaml"), "--rig", str(work / "rig.yaml"), "--yes"])
    assert res.exit_code == 0, res.output
    assert "Mount [/] the [red substrate" in res.output  # printed as text, not read as markup
    assert [p.relative_to(tmp_path) for p in tmp_path.rglob("*.h5")] == [Path("a/b/c/exports/session.h5")]


def test_cli_prints_bracketed_names_as_text(tmp_path):
    """`[/]` in a header field, a file name or a substrate is data: printed as is, never a MarkupError."""
    raw = (fuzzing.PHOTRON / "beam.cihx").read_bytes().replace(b"<date>2017/7/13</date>", b"<date>[/]</date>")
    (tmp_path / "x[b]y.cihx").write_bytes(raw)
    os.symlink(fuzzing.PHOTRON / "beam.mraw", tmp_path / "x[b]y.mraw")
    (tmp_path / "p[red].yaml").write_text("name: '[bold]x[/]'\nsteps:\n  - drop_series: {drops: 1, substrate: '[/]'}\n")
    (tmp_path / "bad[i].yaml").write_text("steps: 5\n")
    rig = fuzzing.PROTOCOLS / fuzzing.RIG_FILE
    procs = [_labkit("inspect", tmp_path / "x[b]y.cihx", cwd=tmp_path),
             _labkit("run", tmp_path / "p[red].yaml", "--rig", rig, "--dry-run", cwd=tmp_path),
             _labkit("run", tmp_path / "bad[i].yaml", "--rig", rig, "--dry-run", cwd=tmp_path)]
    (out0, err0), (out1, err1), (out2, err2) = [p.communicate(timeout=60) for p in procs]
    assert procs[0].returncode == 0 and "[/]" in out0 and "x[b]y.cihx" in out0, err0
    assert procs[1].returncode == 0 and "[bold]x[/]" in out1 and "[/]" in out1, err1
    assert procs[2].returncode == 1 and err2.count("\n") == 1 and "bad[i].yaml: steps" in err2, err2


def _run_all(cases, cwd, timeout_s=60, parallel=2):
    """(case, returncode, stdout, stderr, seconds) of each CliCase as a real `labkit` process, `parallel` at a time."""
    import time

    results = []
    for i in range(0, len(cases), parallel):
        batch = [(c, time.perf_counter(), _labkit(*c.args, cwd=cwd)) for c in cases[i:i + parallel]]
        for c, t0, p in batch:
            try:
                out, err = p.communicate(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
                results.append((c, "timeout", out, err, time.perf_counter() - t0))
                continue
            results.append((c, p.returncode, out, err, time.perf_counter() - t0))
    return results


def test_paths_and_options_refused_before_work(tmp_path):
    """Over-long names, special files as outputs and non-finite options: refused by name in one line.

    Real `labkit` processes; each refusal comes before any work (no report folder appears, a
    reconstruction does not start), so each process ends within seconds.
    """
    import re
    import stat

    cases = fuzzing.path_cases(tmp_path, 16, seed=4)
    kinds = Counter(c.kind for c in cases)
    assert kinds["long_name"] == 16 and kinds["special_file"] >= 10 and kinds["option_value"] >= 20
    failures = []
    for c, rc, out, err, seconds in _run_all(cases, tmp_path):
        text = err.strip()
        problems = []
        if rc != c.rc:
            problems.append(f"rc {rc}, expected {c.rc}")
        if "Traceback" in err:
            problems.append("traceback")
        if c.rc == 1 and len(text.splitlines()) != 1:
            problems.append(f"{len(text.splitlines())} lines on stderr")
        if not re.search(c.expect, " ".join(text.split())):
            problems.append(f"does not say {c.expect!r}")
        if seconds > 30:
            problems.append(f"took {seconds:.0f} s")
        problems += [f"{p} was written" for p in c.untouched if p.exists()]
        if problems:
            failures.append(f"{c.kind} [{c.note}]: {'; '.join(problems)}: {text[-300:]!r}")
    assert not failures, "\n".join(failures)
    # nothing written through the special files, and no long-named file or folder appeared
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    assert stat.S_ISFIFO(os.lstat(tmp_path / "pipe.html").st_mode)
    assert os.readlink(tmp_path / "link.html") == str(tmp_path / "s.h5")
    assert (tmp_path / "plain.txt").read_text() == "a file\n"
    # (the session store's lock files, .s.h5.lock and .s.h5.rlock, are hidden beside the file)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(("rig_", "."))) == [
        "exports", "link.html", "pipe.html", "plain.txt", "s.h5"]


def test_a_refused_scale_is_not_stored(tmp_path):
    """`calibrate scale --mm-per-px nan` stores nothing: a later command still asks for a scale."""
    from labkit.errors import LabkitError
    from labkit.io.session import Session

    s = Session.create(tmp_path / "s.h5", name="x")
    for value in ("nan", "inf"):
        p = _labkit("calibrate", "scale", s.path, "--mm-per-px", value, cwd=tmp_path)
        _, err = p.communicate(timeout=60)
        assert p.returncode == 1 and "positive finite number" in err, err
    with pytest.raises(LabkitError):
        s.read_group("calibration/scale")


@pytest.mark.parametrize("name,expected", [
    ("../../../tmp/x", "tmp_x"), ("./.x", "x"), ("_.._.hidden", "hidden"), (".", "unnamed"), ("a/../b", "a_.._b"),
])
def test_safe_name_is_never_hidden(name, expected):
    got = safe_name(name)
    assert got == expected and not got.startswith((".", "_"))


def test_safe_name_seeded_never_hidden_or_escaping(tmp_path):
    import random

    rng = random.Random(5)
    alphabet = "./_\\x\x00é-"
    for _ in range(500):
        name = "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 30)))
        got = safe_name(name)
        assert got and not got.startswith((".", "_")) and "/" not in got and "\\" not in got, (name, got)
        assert (tmp_path / got).resolve().parent == tmp_path.resolve()


def test_double_ctrl_c_is_one_line_not_a_traceback(tmp_path):
    """Two SIGINTs in quick succession while `session watch` runs: no traceback and no death by the
    signal. Ctrl-C is how a watch is stopped: either the watch stops ("stopped", exit 0, the second
    Ctrl-C ignored) or, when the second one lands while the first is being handled, "aborted" (130)."""
    import signal
    import time

    from labkit.io.session import Session

    Session.create(tmp_path / "s.h5", name="x")
    (tmp_path / "exports").mkdir()
    p = _labkit("session", "watch", tmp_path / "s.h5", tmp_path / "exports", "--poll", "0.05", cwd=tmp_path)
    assert p.stdout.readline().startswith("watching")  # started: the Ctrl-Cs reach labkit, not the imports
    time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert "Traceback" not in err, err
    assert (p.returncode == 0 and "stopped" in out and not err.strip()) or \
        (p.returncode == 130 and err.strip().splitlines()[-1] == "aborted"), (p.returncode, out, err)


def test_deferred_interrupt_acts_at_the_check():
    """A first Ctrl-C inside the block is recorded and raised only at `check()`; the unit in progress finishes."""
    import signal

    from labkit.interrupts import deferred_interrupt

    done = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            done.append("unit finished")  # not cut short by the signal
            assert stop.pressed == 1
            stop.check()
    assert done == ["unit finished"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
