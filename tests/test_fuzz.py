"""Fuzz tests: seeded mutations of real inputs must end in a one-line LabkitError, in bounded time and memory.

The mutations (tests/fuzzing.py) start from the real Photron headers in tests/data/photron and the
shipped protocols/*.yaml and rig file, and cover each class of bad input found in them: integer
fields as 1e400/inf/400 digits, non-finite or negative fps/shutter/effective bits, deep XML and
YAML, control bytes, image sequences whose channels disagree with the header, non-UTF-8 and
non-regular files (FIFO, /dev/urandom, folders), unknown simulator faults, NUL in names, and
protocols that expand into millions of units. Most cases run in this process under a wall-clock
alarm; the classes that used to hang or exhaust memory run in a child process with an address-space
limit. A few cases run as real `labkit` processes.

Hostile session files (TestHostileSessionFiles): copies of a valid session made with labkit's API,
damaged with h5py (top-level groups as datasets, missing or dangling links, format_version of
the wrong type, attributes of the wrong type, recordings as datasets, run columns of the wrong
kind, contours as datasets, and seeded random deletions and replacements), each through every
command that reads a session, via labkit's console entry point in child processes.

Damaged image folders (fuzzing.image_folder_cases): truncated frames, frames of another depth,
size or channel count, colour among grey RGB, values beyond the significant bits, huge headers,
damaged sidecars, gaps and duplicates in the numbering; read whole through the API and opened by
real `labkit inspect` processes. Model files and report strings have theirs beside the modules
they test (tests/test_modelfile.py, tests/test_report_html.py).
"""

from __future__ import annotations

import dataclasses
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
CASE_TIMEOUT_S = 15.0  # generous for a loaded 2-core machine; a good case takes milliseconds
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
                         timeout=300, env=env, cwd=tmp_path)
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
        if seconds > 120:  # a hang guard, not a speed check: a loaded machine takes 30 s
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


# ----------------------------------------------------------------------------- hostile session files
# Session files that h5py still opens but whose structure labkit's writer never produces: every
# command that reads a session refuses them in one line naming the file, and changes nothing.

SESSION_COMMANDS = {  # name -> arguments after the session path ({out}: a folder of the case's own)
    "session list": ["session", "list", "{s}"],
    "session check": ["session", "check", "{s}"],
    "calibrations list": ["calibrations", "list", "{s}"],
    "report": ["report", "{s}", "--out", "{out}"],
    "measure": ["measure", "{s}", "--recording", "rec_00001"],
    "evaluate": ["evaluate", "{s}", "--truth", "{truth}"],
    "calibrate scale": ["calibrate", "scale", "{s}", "--mm-per-px", "0.02"],
    "session compact": ["session", "compact", "{s}"],
}
WRITERS = ("measure", "calibrate scale", "session compact", "evaluate")


@dataclasses.dataclass
class SessionCase:
    kind: str
    note: str
    path: Path
    corrupt: bool = True   # the commands in `refused_by` must refuse it, `session check` naming what is wrong
    check_says: str = ""   # a word `session check`'s output must contain
    refused_by: tuple = tuple(SESSION_COMMANDS)  # the others may succeed: what they read is not damaged


def _base_session(folder: Path) -> Path:
    """A valid small session made with labkit's API: one Photron recording (tests/data/photron/beam),
    a scale calibration, stored settings, a journal and a 3-frame reconstruction run with contours."""
    import shutil

    import numpy as np

    from labkit.analysis.session_ops import store_settings
    from labkit.io.session import Session

    folder.mkdir(parents=True, exist_ok=True)
    for name in ("beam.cihx", "beam.mraw"):
        shutil.copy(fuzzing.PHOTRON / name, folder / name)
    s = Session.create(folder / "base.h5", name="fuzz", rig_yaml="camera: {mm_per_px: 0.01}\n")
    rid, _ = s.add_recording(folder / "beam.cihx", {"substrate": "PDMS", "alpha_deg": 30.0, "drop_index": 1})
    s.write_group("calibration/scale", {}, {"mm_per_px": 0.01, "source": "given"})
    store_settings(s, rid, "test", substrate_kind="dark")
    s.journal_append({"event": "fuzz base"})
    for i in range(3):
        s.store_frame(f"reconstruction/{rid}/run_a", {"frame": i, "t_s": i * 1e-4, "ok": True, "reason": "",
                                                       "volume_mm3": 1.0 + i},
                      {"in_plane_xz": np.zeros((4, 2)), "out_of_plane_yz": np.zeros((4, 2))})
    (folder / "truth.json").write_text("{}")
    return folder / "base.h5"


def _replace(f, name, data=None):
    """Replace object `name` of the open file `f` by a dataset (default: a small float array)."""
    import numpy as np

    del f[name]
    f[name] = np.arange(3.0) if data is None else data


def _structure_mutations():
    """(kind, note, mutate(f), check_says) for each structure class; `f` is the open h5py.File."""
    import h5py
    import numpy as np

    R = "recordings/rec_00001"
    RUN = "reconstruction/rec_00001/run_a"
    out = []
    for g in ("recordings", "calibration", "measurements", "reconstruction"):
        out.append(("top_dataset", f"{g} is a dataset", lambda f, g=g: _replace(f, g), g))
        out.append(("top_missing", f"{g} is missing", lambda f, g=g: f.__delitem__(g), g))
    out.append(("top_link", "recordings is a soft link to nothing",
                lambda f: (f.__delitem__("recordings"), f.__setitem__("recordings", h5py.SoftLink("/gone"))),
                "recordings"))
    out.append(("top_link", "reconstruction is an external link to a missing file",
                lambda f: (f.__delitem__("reconstruction"),
                           f.__setitem__("reconstruction", h5py.ExternalLink("missing.h5", "/x"))), "reconstruction"))
    for note, value in (("string", "2"), ("bytes", b"2"), ("array", np.array([2, 2])), ("huge", 1e300),
                        ("inf", np.inf), ("nan", np.nan), ("zero", 0), ("negative", -3), ("fraction", 2.5),
                        ("empty", h5py.Empty("f8")), ("bool", True), ("int64 max", np.iinfo(np.int64).max)):
        out.append(("format_version", f"format_version {note}",
                    lambda f, v=value: f.attrs.__setitem__("format_version", v), "format_version"))
    for attr, note, value in (("alpha_deg", "array", np.arange(3.0)), ("alpha_deg", "bytes", b"\xff\xfe"),
                              ("alpha_deg", "text", "steep"), ("drop_index", "NaN", np.nan),
                              ("drop_index", "array", np.arange(2)), ("header_path", "integer", 7),
                              ("header_path", "array", np.array(["a", "b"], dtype=h5py.string_dtype())),
                              ("sha256", "broken JSON", "json:{\"beam"), ("header", "JSON number", "json:5"),
                              ("sizes", "JSON list", "json:[1, 2]"), ("files", "integer", 3),
                              ("substrate", "empty", h5py.Empty("f8")), ("header", "bytes", b"\x80\x81")):
        out.append(("recording_attr", f"{attr} {note}", lambda f, a=attr, v=value: f[R].attrs.__setitem__(a, v), attr))
    for attr, note, value in (("rig_yaml", "array", np.arange(3)), ("rig_yaml", "bad YAML", "camera: [1,\n"),
                              ("provenance", "broken JSON", "json:{"), ("name", "bytes", b"\xff")):
        out.append(("root_attr", f"{attr} {note}", lambda f, a=attr, v=value: f.attrs.__setitem__(a, v), attr))
    out.append(("recording_dataset", "rec_00001 is a dataset", lambda f: _replace(f, R), "rec_00001"))
    out.append(("recording_dataset", "an extra rec_00002 dataset",
                lambda f: f.__setitem__("recordings/rec_00002", np.zeros(4)), "rec_00002"))
    out.append(("recording_link", "rec_00002 is a soft link to nothing",
                lambda f: f.__setitem__("recordings/rec_00002", h5py.SoftLink("/nowhere")), "rec_00002"))
    out.append(("recording_link", "rec_00002 is an external link to a missing file",
                lambda f: f.__setitem__("recordings/rec_00002", h5py.ExternalLink("gone.h5", "/g")), "rec_00002"))
    out.append(("run_table", "frame is text",
                lambda f: _replace(f, f"{RUN}/frame", np.array(["a", "b", "c"], dtype=h5py.string_dtype())), "frame"))
    out.append(("run_table", "frame is 2-D", lambda f: _replace(f, f"{RUN}/frame", np.zeros((3, 2), int)), "frame"))
    out.append(("run_table", "frame is a group",
                lambda f: (f.__delitem__(f"{RUN}/frame"), f.create_group(f"{RUN}/frame")), "frame"))
    out.append(("run_table", "ok is compound",
                lambda f: _replace(f, f"{RUN}/ok", np.zeros(3, dtype=[("a", "i4"), ("b", "f4")])), "ok"))
    out.append(("run_table", "run is a dataset", lambda f: _replace(f, RUN), "run_a"))
    out.append(("run_table", "reconstruction/rec_00001 is a dataset",
                lambda f: _replace(f, "reconstruction/rec_00001"), "rec_00001"))
    out.append(("contours", "run_a_contours is a dataset", lambda f: _replace(f, f"{RUN}_contours"), "contours"))
    out.append(("contours", "a section's index is text",
                lambda f: _replace(f, f"{RUN}_contours/in_plane_xz_index", np.array(["a", "b", "c"],
                                   dtype=h5py.string_dtype())), "in_plane_xz_index"))
    out.append(("contours", "a section's index has too few entries",
                lambda f: _replace(f, f"{RUN}_contours/out_of_plane_yz_index", np.zeros((1, 2), int)),
                "out_of_plane_yz_index"))
    out.append(("contours", "the sections' mesh list is missing",
                lambda f: f.__delitem__(f"{RUN}_contours/mesh"), "mesh"))
    out.append(("calibration", "calibration/scale is a dataset", lambda f: _replace(f, "calibration/scale"), "scale"))
    out.append(("calibration", "settings/rec_00001 is a dataset", lambda f: _replace(f, "settings/rec_00001"),
                "settings"))
    out.append(("journal", "journal is a group",
                lambda f: (f.__delitem__("journal"), f.create_group("journal")), "journal"))
    return out


def _hostile_copy(base: Path, name: str, mutate) -> Path:
    import shutil

    import h5py

    path = base.parent / f"{name}.h5"
    shutil.copy(base, path)
    with h5py.File(path, "r+") as f:
        mutate(f)
    return path


# damage only the commands that read it must refuse (a bad recording attribute does not stop
# `calibrations list`; a bad stored rig file matters to `measure` only; one frame's sections that
# are a dataset are read by `session check`, the HTML report and `evaluate` with meshes; the file's
# attribute values are decoded by the commands that read them, not at open)
READERS = {"recording_attr": ("session list", "session check", "report", "measure", "evaluate"),
           "rig_yaml": ("session check", "measure"),
           "contour_frame": ("session check",),
           "root_decode": ("session check", "measure")}  # the file's attributes are decoded where read


def _refused_by(kind: str, note: str) -> tuple:
    if kind == "recording_attr":
        return READERS["recording_attr"]
    if note.startswith("rig_yaml bad"):
        return READERS["rig_yaml"]
    if note in ("provenance broken JSON", "name bytes"):
        return READERS["root_decode"]
    if note == "a frame's sections are a dataset":
        return READERS["contour_frame"]
    return tuple(SESSION_COMMANDS)


def structure_cases(base: Path) -> list[SessionCase]:
    """One hostile copy of `base` per structure mutation (_structure_mutations)."""
    out = []
    for i, (kind, note, mutate, says) in enumerate(_structure_mutations()):
        out.append(SessionCase(kind, note, _hostile_copy(base, f"s{i:03d}", mutate), True, says,
                               _refused_by(kind, note)))
    return out


def random_cases(base: Path, n: int, seed: int) -> list[SessionCase]:
    """`n` seeded random mutations of `base`: delete or replace a random object, delete or retype a
    random attribute. Not all of them are damage labkit must refuse (an unused attribute, say):
    these only have to end cleanly, never in a traceback, a hang or a blow-up."""
    import random

    import h5py
    import numpy as np

    rng = random.Random(seed)
    with h5py.File(base, "r") as f:
        names = []
        f.visit(names.append)
        attrs = [("", k) for k in f.attrs] + [(nm, k) for nm in names for k in f[nm].attrs]
    values = [np.arange(4.0), b"\xff\xfe", np.nan, "json:{", "json:null", 10 ** 18, h5py.Empty("f8"), "",
              np.array(["x", "y"], dtype=h5py.string_dtype()), -1, np.zeros((2, 2, 2)), "x" * 5000]
    out = []
    for i in range(n):
        op = rng.choice(["delete", "replace", "attr_delete", "attr_set", "attr_set", "emptygroup"])
        if op in ("delete", "replace", "emptygroup"):
            target = rng.choice(names)
            if op == "delete":
                fn = (lambda f, t=target: f.__delitem__(t) if t in f else None)
            elif op == "replace":
                v = rng.choice([np.arange(3.0), np.array(["a"], dtype=h5py.string_dtype()), 5])
                fn = (lambda f, t=target, v=v: _replace(f, t, v) if t in f else None)
            else:
                fn = (lambda f, t=target: (f.__delitem__(t), f.create_group(t)) if t in f else None)
            note = f"{op} /{target}"
        else:
            where, key = rng.choice(attrs)
            vi = rng.randrange(len(values))
            if op == "attr_delete":
                fn = (lambda f, w=where, k=key: f[w or "/"].attrs.__delitem__(k)
                      if (w == "" or w in f) and k in f[w or "/"].attrs else None)
                note = f"delete attribute {key!r} of /{where}"
            else:
                fn = (lambda f, w=where, k=key, v=values[vi]: f[w or "/"].attrs.__setitem__(k, v)
                      if w == "" or w in f else None)
                note = f"attribute {key!r} of /{where} = {values[vi]!r:.30}"
        out.append(SessionCase("random", note, _hostile_copy(base, f"r{i:03d}", fn), False))
    return out


_SESSION_DRIVER = r"""
import io, json, resource, signal, sys, time, traceback
soft = int(open("/proc/self/statm").read().split()[0]) * resource.getpagesize() + 1536 * 2**20
resource.setrlimit(resource.RLIMIT_AS, (soft, resource.RLIM_INFINITY))
from labkit.cli import main
import labkit.analysis.measure, labkit.campaign.report, matplotlib.pyplot, torch  # imported before any alarm is set (an alarm inside an import leaves the module half made)

class Hang(BaseException):
    pass

def alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, alarm)
for key, argv in json.loads(sys.stdin.read()):
    so, se = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    signal.setitimer(signal.ITIMER_REAL, {timeout})
    try:
        main(argv)
        rc = 0
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    except Hang:
        rc = "hang"
    except MemoryError:
        rc = "memory"
    except BaseException:  # what the interpreter would print for the `labkit` entry point
        traceback.print_exc(file=sys.stderr)
        rc = 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        text_out, text_err = sys.stdout.getvalue(), sys.stderr.getvalue()
        sys.stdout, sys.stderr = so, se
    print(json.dumps([key, rc, text_out[-2000:], text_err if len(text_err) <= 3000 else
                      text_err[:1000] + text_err[-2000:], time.perf_counter() - t0]), flush=True)
"""


def drive_cli(jobs: list[tuple[str, list[str]]], cwd: Path, timeout_s: float = 30.0, parallel: int = 2) -> list:
    """Run each (key, argv) through labkit's console entry point (labkit.cli.main) in child processes
    (`parallel` of them, each with an address-space limit and a per-command alarm). Returns
    [key, rc ('hang', 'memory', 'crash' or the exit status), stdout, stderr, seconds] per job; a
    child that dies (a signal) marks its job in flight 'crash' and a new child takes the rest."""
    import threading

    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", COLUMNS="200")
    code = _SESSION_DRIVER.replace("{timeout}", str(timeout_s))
    results: list = []

    def worker(chunk):
        while chunk:
            p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
            out, err = p.communicate(json.dumps(chunk), timeout=600)
            done = [json.loads(line) for line in out.splitlines() if line.startswith("[")]
            results.extend(done)
            chunk = chunk[len(done):]
            if chunk:  # the child died in the next job
                assert p.returncode != 0, "a child ended without answering every job"
                results.append([chunk[0][0], "crash", "", f"child died: {p.returncode}: {err[-1000:]}", 0.0])
                chunk = chunk[1:]

    threads = [threading.Thread(target=worker, args=(jobs[i::parallel],)) for i in range(parallel)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def classify(case: SessionCase, command: str, rc, out: str, err: str) -> str:
    """'clean' (exit 0, or a refusal: one 'error:' line, naming the file when the file is corrupt),
    'traceback', 'hang', 'memory', 'crash' (the process died by a signal), 'silent' (exit 0 on a corrupt file: a result with no word that the
    file is damaged) or 'bad_message' (several error lines, or a refusal that does not name the file)."""
    if rc in ("hang", "memory", "crash"):
        return rc
    if "Traceback" in err:
        return "traceback"
    must_refuse = case.corrupt and command in case.refused_by
    if rc == 0:
        return "silent" if must_refuse else "clean"
    if command == "session check":  # its report goes to stdout, the verdict names the file
        return "clean" if rc == 1 and case.path.name in out + err else "bad_message"
    errors = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    if len(errors) != 1 or (must_refuse and case.path.name not in err):
        return "bad_message"
    return "clean"


def session_jobs(cases: list[SessionCase], commands=SESSION_COMMANDS) -> list:
    jobs = []
    for ci, c in enumerate(cases):
        for name in commands:
            argv = [a.format(s=c.path.name, out=f"out_{c.path.stem}", truth="truth.json") for a in SESSION_COMMANDS[name]]
            jobs.append((f"{ci}|{name}", argv))
    return jobs


def tally(cases: list[SessionCase], results: list) -> tuple[Counter, list[str]]:
    """Outcome counts and a line per failure (case, command, outcome, stderr tail)."""
    counts, failures = Counter(), []
    for key, rc, out, err, _ in results:
        ci, command = key.split("|")
        c = cases[int(ci)]
        outcome = classify(c, command, rc, out, err)
        counts[outcome] += 1
        if outcome != "clean":
            failures.append(f"{c.kind} [{c.note}] {command}: {outcome} (rc {rc}): {err.strip()[-300:]!r}")
    return counts, failures


HOSTILE_SEED, HOSTILE_RANDOM = 11, 40


@pytest.fixture(scope="module")
def outcome(tmp_path_factory):
    """(cases, results, checksums before, checksums after) of every hostile case through every command."""
    import hashlib

    folder = tmp_path_factory.mktemp("hostile")
    base = _base_session(folder)
    cases = structure_cases(base) + random_cases(base, HOSTILE_RANDOM, HOSTILE_SEED)
    sums = {c.path: hashlib.sha256(c.path.read_bytes()).hexdigest() for c in cases}
    results = drive_cli(session_jobs(cases), folder)
    after = {c.path: hashlib.sha256(c.path.read_bytes()).hexdigest() for c in cases}
    return cases, results, sums, after


class TestHostileSessionFiles:
    """Seeded hostile session files (structure classes and random mutations) through the commands
    that read sessions: a clean one-line refusal naming the file, never a traceback, a hang or a
    result that says nothing of the damage, and a refused file is left exactly as it was."""

    SEED = HOSTILE_SEED
    N_RANDOM = HOSTILE_RANDOM

    def test_structure_classes(self, outcome):
        cases, *_ = outcome
        kinds = Counter(c.kind for c in cases if c.corrupt)
        assert len(kinds) >= 9 and sum(kinds.values()) >= 40, kinds
        assert sum(not c.corrupt for c in cases) == self.N_RANDOM

    def test_every_command_ends_in_one_clean_line(self, outcome):
        cases, results, *_ = outcome
        assert len(results) == len(cases) * len(SESSION_COMMANDS)
        counts, failures = tally(cases, results)
        assert not failures, f"{counts}\n" + "\n".join(failures[:30])

    def test_check_names_what_is_wrong(self, outcome):
        cases, results, *_ = outcome
        wrong = []
        for key, rc, out, err, _ in results:
            ci, command = key.split("|")
            c = cases[int(ci)]
            if command == "session check" and c.corrupt:
                text = " ".join((out + err).split())
                if rc != 1 or c.check_says not in text or c.path.name not in text:
                    wrong.append(f"{c.kind} [{c.note}]: rc {rc}, does not say {c.check_says!r}: {text[-300:]!r}")
        assert not wrong, "\n".join(wrong)

    def test_refused_files_are_left_as_they_were(self, outcome):
        cases, _, sums, after = outcome
        touched = [f"{c.kind} [{c.note}]" for c in cases
                   if c.corrupt and set(c.refused_by) == set(SESSION_COMMANDS) and after[c.path] != sums[c.path]]
        assert not touched, touched

    def test_refusal_message_names_the_damage(self, outcome):
        """The top-level classes say what the object is and that a group was expected (the brief's example)."""
        cases, results, *_ = outcome
        by = {(cases[int(k.split("|")[0])].note, k.split("|")[1]): err for k, _, _, err, _ in results}
        err = by[("recordings is a dataset", "session list")]
        name = next(c.path.name for c in cases if c.note == "recordings is a dataset")
        assert err.strip() == (f"error: {name}: 'recordings' is a dataset, expected a group; not a labkit session "
                               f"(check it with 'labkit session check {name}')"), err
        assert "format_version is '2' (str), expected an integer" in " ".join(
            by[("format_version string", "report")].split())


def test_hostile_sessions_as_real_processes(tmp_path):
    """A case of each structure class through real `labkit` processes: exit 1, one line naming the file."""
    base = _base_session(tmp_path)
    cases, seen = [], set()
    for c in structure_cases(base):
        if c.kind not in seen and set(c.refused_by) == set(SESSION_COMMANDS):
            seen.add(c.kind)
            cases.append(c)
    commands = ["session list", "report", "measure", "calibrations list"]
    assert len(cases) >= 8
    jobs = [fuzzing.CliCase(c.kind, [a.format(s=c.path.name, out=f"out_{i}", truth="truth.json")
                                     for a in SESSION_COMMANDS[commands[i % len(commands)]]],
                            c.path.name, 1, c.note)
            for i, c in enumerate(cases)]
    bad = []
    for c, rc, out, err, seconds in _run_all(jobs, tmp_path):
        lines = err.strip().splitlines()
        if rc != 1 or "Traceback" in err or len(lines) != 1 or c.expect not in lines[0]:
            bad.append(f"{c.kind} [{c.note}] labkit {' '.join(c.args)}: rc {rc}: {err[-400:]!r}")
    assert not bad, "\n".join(bad)


def test_open_checks_structure_without_visiting_frames(tmp_path):
    """The structure check at open reads the headers of groups and columns, not each frame's
    sections: a damaged section deep in a 1000-frame run does not stop the open (session check
    finds it), which is what keeps opening a campaign's session cheap (its time is measured, not
    asserted: open costs 1.4 ms empty and 3.1 ms with 1,000 frames on the 2-core machine)."""
    import h5py
    import numpy as np

    from labkit.analysis.session_check import check_session
    from labkit.io.session import Session

    s = Session.create(tmp_path / "big.h5")
    with h5py.File(s.path, "r+") as f:  # the layout store_frame writes, made directly (fast)
        g = f.create_group("reconstruction/rec_00001/run_a")
        for col, data in (("frame", np.arange(1000)), ("ok", np.ones(1000, bool)), ("volume_mm3", np.ones(1000))):
            g.create_dataset(col, data=data, maxshape=(None,), chunks=True).attrs["units"] = "1"
        cg = f.create_group("reconstruction/rec_00001/run_a_contours")
        for i in range(1000):
            cg.create_group(f"frame_{i:05d}").create_dataset("in_plane_xz", data=np.zeros((2, 2)))
        del cg["frame_00500"]
        cg["frame_00500"] = np.zeros(3)  # a dataset where a frame's group belongs
    assert Session(s.path).info["format_version"]  # opens and reads
    problems = check_session(Session(s.path))
    assert any("frame_00500" in f"{p.where} {p.what}" for p in problems), problems


# ------------------------------------------------------------------ image folders
def test_damaged_image_folders_are_refused_never_read_wrong(tmp_path):
    """Seeded damaged folders (fuzzing.image_folder_cases, 14 kinds x 2): read whole through the
    API under an alarm, each must end in a one-line refusal where its damage must be refused (at
    open or on read) and never in a traceback, hang or silent acceptance."""
    cases = fuzzing.image_folder_cases(tmp_path / "images", 28, seed=5)
    bad, refused = [], Counter()
    for c in cases:
        outcome, msg, _ = fuzzing.run_guarded(fuzzing.api_images, c.path, timeout_s=CASE_TIMEOUT_S)
        if outcome not in ("ok", "error") or (outcome == "ok" and c.refuse):
            bad.append(f"{c.kind} [{c.note}]: {outcome}: {msg}")
        if outcome == "error":
            refused[c.kind] += 1
            if c.kind != "sidecar" and "frame" not in msg and c.kind not in ("unnumbered", "duplicate_number",
                                                                              "numbering_gap", "huge_header"):
                bad.append(f"{c.kind} [{c.note}]: refusal names no frame: {msg}")
    assert not bad, "\n".join(bad)
    assert {"truncated", "beyond_bits", "colour_among_grey_rgb", "numbering_gap", "sidecar"} <= set(refused)


def test_damaged_image_folders_through_labkit_inspect(tmp_path):
    """One folder of each kind that must be refused at open, as a real `labkit inspect` process:
    exit 1, one line on stderr, no traceback."""
    by_kind = {}
    for c in fuzzing.image_folder_cases(tmp_path / "images", 28, seed=6):
        if c.refuse == "open":
            by_kind.setdefault(c.kind, c)
    assert len(by_kind) >= 8
    procs = [(c, _labkit("inspect", c.path, cwd=tmp_path)) for c in by_kind.values()]
    for c, p in procs:
        out, err = p.communicate(timeout=120)
        shown = f"{c.kind} [{c.note}]: rc {p.returncode}, stderr {err!r}"
        assert p.returncode == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1, shown
