"""Seeded mutations of real inputs for labkit's fuzz tests and the fuzz driver (benchmarks/fuzz_cli.py).

Each generator writes mutated copies of a real input into a folder and returns `Case`s:

- `photron_cases`: the real Photron headers in tests/data/photron (`.cihx`, and a `.cih` text form
  of one), with their `.mraw` linked beside each copy, mutated field by field and byte by byte,
  plus image-sequence exports whose images disagree with the header, and non-regular files.
- `protocol_cases`: the protocols/*.yaml files, mutated in their values, structure and bytes.
- `rig_cases`: protocols/rig_simulated.yaml, mutated likewise.
- `path_cases`: `labkit` command lines whose output paths or option values are hostile: names
  over the file system's limit (ASCII and multi-byte), special files as outputs (/dev/full, a
  FIFO, a symbolic link, a folder where a file goes and the reverse), and non-finite or
  out-of-range option values. Each is a `CliCase` naming what the one-line error must say.

Every case carries the class of bad input it stands for (`kind`), so that a failure names which
class still breaks. The same seed gives the same cases.

`api_photron`, `api_protocol` and `api_rig` are what a user of the Python API does with such a file
(open it and read the first and last frame; load and expand a protocol; load a rig and build its
drivers for a dry run). `run_guarded` runs one of them under a wall-clock alarm and classifies the
outcome as "ok", "error" (a one-line LabkitError), "bad_error" (a LabkitError of several lines),
"exception" (anything else), "timeout" or "memory".
"""

from __future__ import annotations

import dataclasses
import os
import random
import re
import signal
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PHOTRON = ROOT / "tests" / "data" / "photron"
PROTOCOLS = ROOT / "protocols"
PROTOCOL_FILES = ("drop_series.yaml", "crosstalk.yaml", "orientation_campaign.yaml")
RIG_FILE = "rig_simulated.yaml"


@dataclasses.dataclass
class Case:
    kind: str          # class of bad input, e.g. "int_overflow"
    path: Path         # the file to hand to labkit (header, protocol or rig YAML)
    note: str = ""     # what was changed
    rig: Path | None = None  # for protocol cases: the rig file of a dry run
    refuse: str = ""   # image folders: "open" or "read" where the right answer is a refusal, "" where either is




# ------------------------------------------------------------------ value pools
HUGE_INTS = ["1e400", "-1e400", "inf", "-inf", "nan", "9" * 400, "-" + "9" * 400, "1e30", "1.5", "-5", "0x10",
             "", "abc", "1" * 20]
BAD_FLOATS = ["-7500", "nan", "inf", "-inf", "1e400", "-1e400", "abc", "-1", "1e-400", "9" * 400]
CONTROL = ["\x1b[2J\x1b[H", "\x1b]0;pwned\x07", "a\x00b", "\x9b31m", "\x08\x08\x08ok", "x\ry"]
MARKUP = ["[/]", "[bold]x[/bold", "[link=file:///etc/passwd]x[/link]", "[red"]


def _tags(xml: str) -> list[str]:
    return sorted(set(re.findall(r"<(\w+)>[^<>]*</\1>", xml)))


def _set_tag(xml: str, tag: str, value: str) -> str:
    return re.sub(rf"<{tag}>[^<>]*</{tag}>", lambda m: f"<{tag}>{value}</{tag}>", xml, count=1)


def _xml_escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _byte_mutations(rng: random.Random, data: bytes, lo: int = 0) -> tuple[bytes, str]:
    b = bytearray(data)
    op = rng.choice(["flip", "truncate", "insert", "delete"])
    if op == "flip":
        for _ in range(rng.randint(1, 20)):
            i = rng.randrange(lo, len(b))
            b[i] = rng.randrange(256)
    elif op == "truncate":
        del b[rng.randrange(lo, len(b)):]
    elif op == "insert":
        i = rng.randrange(lo, len(b))
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    else:
        i = rng.randrange(lo, len(b))
        del b[i:i + rng.randint(1, 200)]
    return bytes(b), op


# ------------------------------------------------------------------ Photron headers
def _link_mraw(src_header: Path, dst_header: Path) -> None:
    mraw = src_header.with_suffix(".mraw")
    dst = dst_header.with_suffix(".mraw")
    if mraw.exists() and not dst.exists():
        os.symlink(mraw, dst)


def _cih_text_of(src: Path) -> str:
    """The `.cih` text form of a real `.cihx` header (written by labkit's writer from its fields)."""
    from labkit.io.cih import header_to_cih, read_header

    return header_to_cih(read_header(src))


def photron_cases(folder: Path, n: int, seed: int = 0) -> list[Case]:
    """`n` mutated Photron exports (plus a fixed set of special cases) written under `folder`."""
    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    sources = [PHOTRON / "ball_12bit.cihx", PHOTRON / "beam.cihx"]
    raws = {s: s.read_bytes() for s in sources}
    cih_texts = {s: _cih_text_of(s) for s in sources}
    cases: list[Case] = []
    int_tags = ["width", "height", "totalFrame", "bit", "depth", "startFrame", "correctTriggerFrame"]
    float_tags = ["recordRate", "shutterSpeed", "shutterSpeedNsec"]
    text_tags = ["date", "time", "cameraName", "comment", "type", "side", "fileFormat"]
    cih_int = ["Image Width", "Image Height", "Total Frame", "Color Bit", "EffectiveBit Depth", "Start Frame",
               "Correct Trigger Frame"]
    cih_float = ["Record Rate(fps)", "Shutter Speed(s)"]
    kinds = ["int_overflow", "bad_float", "effective_bits", "deep_xml", "control_bytes", "markup", "bytes",
             "cih_field", "cih_bytes"]
    for k in range(n):
        src = rng.choice(sources)
        raw = raws[src]
        start, end = raw.find(b"<cih>"), raw.rfind(b"</cih>") + len(b"</cih>")
        head, xml, tail = raw[:start], raw[start:end].decode("utf-8"), raw[end:]
        kind = kinds[k % len(kinds)]
        suffix = ".cihx"
        if kind == "int_overflow":
            tag, value = rng.choice(int_tags), rng.choice(HUGE_INTS)
            data, note = head + _set_tag(xml, tag, value).encode() + tail, f"{tag}={value[:20]}"
        elif kind == "bad_float":
            tag, value = rng.choice(float_tags), rng.choice(BAD_FLOATS)
            data, note = head + _set_tag(xml, tag, value).encode() + tail, f"{tag}={value[:20]}"
        elif kind == "effective_bits":
            value = rng.choice(["1e400", "-3", "99", "nan", "0.5", "17", "inf"])
            data, note = head + _set_tag(xml, "depth", value).encode() + tail, f"depth={value}"
        elif kind == "deep_xml":
            depth = rng.choice([100, 1000, 5000, 50000])
            nest = "<a>" * depth + "1" + "</a>" * depth
            pos = xml.index("</cih>") if rng.random() < 0.5 else xml.index("<imageDataInfo>")
            data, note = head + (xml[:pos] + nest + xml[pos:]).encode() + tail, f"{depth} levels"
        elif kind in ("control_bytes", "markup"):
            tag = rng.choice(text_tags[:4])
            value = rng.choice(CONTROL if kind == "control_bytes" else MARKUP)
            data, note = head + _set_tag(xml, tag, _xml_escape(value)).encode() + tail, f"{tag}={value!r}"
        elif kind == "bytes":
            data, note = _byte_mutations(rng, raw, lo=start)
        else:
            suffix = ".cih"
            text = cih_texts[src]
            if kind == "cih_field":
                key = rng.choice(cih_int + cih_float + ["Camera Type", "Date"])
                pool = (HUGE_INTS if key in cih_int else BAD_FLOATS if key in cih_float else CONTROL + MARKUP)
                value = rng.choice(pool + ["1/0", "1/-5", "1/abc", "1/1e400"] if key == "Shutter Speed(s)" else pool)
                text = re.sub(rf"^{re.escape(key)} : .*$", lambda m: f"{key} : {value}", text, count=1, flags=re.M)
                data, note = text.encode("utf-8"), f"{key}={value[:20]!r}"
            else:
                data, note = _byte_mutations(rng, text.encode("utf-8"))
                if rng.random() < 0.3:
                    data, note = data + b"\x82\xa0\xff\xfe", note + "+cp932 junk"
        path = folder / f"{src.stem}_{k:05d}{suffix}"
        path.write_bytes(data)
        _link_mraw(src, path)
        cases.append(Case(kind, path, note))
    cases += special_photron_cases(folder)
    return cases


def special_photron_cases(folder: Path) -> list[Case]:
    """Non-regular header files and image sequences that disagree with their header."""
    from labkit.io import photron

    cases = []
    fifo = folder / "fifo.cihx"
    if not fifo.exists():
        os.mkfifo(fifo)
    cases.append(Case("not_regular", fifo, "FIFO"))
    urandom = folder / "urandom.cih"
    if not urandom.exists():
        os.symlink("/dev/urandom", urandom)
    cases.append(Case("not_regular", urandom, "/dev/urandom"))
    d = folder / "folder.cihx"
    d.mkdir(exist_ok=True)
    cases.append(Case("not_regular", d, "a folder named .cihx"))
    mraw_dir = folder / "mrawdir.cihx"
    mraw_dir.write_bytes((PHOTRON / "beam.cihx").read_bytes())
    (folder / "mrawdir.mraw").mkdir(exist_ok=True)
    cases.append(Case("not_regular", mraw_dir, "the .mraw is a folder"))
    # image sequences: RGB images under a Mono header and mono images under a Color header
    rgb = np.full((2, 8, 6, 3), 100, np.uint8)
    mono = np.full((2, 8, 6), 100, np.uint8)
    for name, frames, old, new in (("seq_rgb", rgb, "Color Type : Color", "Color Type : Mono"),
                                   ("seq_mono", mono, "Color Type : Mono", "Color Type : Color")):
        h = photron.write_sequence(folder / name, frames, fps=1000.0, fmt="png", bit_depth=8)
        text = h.read_text().replace(old, new)
        if new.endswith("Mono"):
            text = text.replace("Color Bit : 24", "Color Bit : 8")
        else:
            text = text.replace("Color Bit : 8", "Color Bit : 24")
        h.write_text(text)
        cases.append(Case("channels", h, f"{old} -> {new}"))
    # a sequence header claiming huge frames: must fail on the first image, not allocate first
    h = photron.write_sequence(folder / "seq_huge", mono, fps=1000.0, fmt="png", bit_depth=8)
    h.write_text(h.read_text().replace("Image Width : 6", "Image Width : 65536")
                 .replace("Image Height : 8", "Image Height : 65536").replace("Color Type : Mono", "Color Type : Color")
                 .replace("Color Bit : 8", "Color Bit : 48"))
    cases.append(Case("memory", h, "65536x65536 48-bit sequence header"))
    return cases


# ------------------------------------------------------------------ protocol and rig YAMLs
def _yaml_value_mutation(rng: random.Random, text: str, pool: list[str]) -> tuple[str, str]:
    """Replace one scalar value (after `key: `) by a value from `pool`."""
    spots = list(re.finditer(r"(\w+):\s+([^\s{}\[\],#][^,}\]\n#]*)", text))
    if not spots:
        return text, "no value"
    m = rng.choice(spots)
    value = rng.choice(pool)
    return text[:m.start(2)] + value + text[m.end(2):], f"{m.group(1)}={value[:30]}"


YAML_VALUES = ["10000000", "-1", "0", ".nan", ".inf", "-.inf", "1e400", "9" * 400, "'x'", "[1, 2]", "{a: 1}",
               "null", "true", '"a\\0b"', '"\\e[31mred"', '"[/]"', '"../../.."', "~", "1.0e7", "''"]


def _campaign(rng: random.Random) -> str:
    big = rng.choice([10**5, 10**7, 10**9])
    return rng.choice([
        f"name: big\nsteps:\n  - drop_series: {{drops: {big}}}\n",
        f"name: big\nsteps:\n  - campaign: {{substrates: [A, B, C], alphas_deg: [0, 45, 90], repetitions: {big}, "
        f"drops: {big}}}\n",
        "name: big\nsteps:\n  - campaign: {substrates: [" + ", ".join(f"S{i}" for i in range(300))
        + "], alphas_deg: [" + ", ".join(str(i % 180) for i in range(300)) + "], repetitions: 50, drops: 20}\n",
        "name: big\nsteps:\n  - crosstalk: {lights: [" + ", ".join(f"l{i}" for i in range(5000)) + "]}\n",
    ])


def _yaml_cases(rng: random.Random, folder: Path, n: int, sources: list[Path], prefix: str,
                protocol: bool) -> list[Case]:
    texts = {s: s.read_text() for s in sources}
    kinds = ["value", "value", "deep_yaml", "non_utf8", "bytes", "lines", "control", "unknown_key"]
    kinds += ["big_count", "name"] if protocol else ["faults", "leds"]
    cases = []
    for k in range(n):
        src = rng.choice(sources)
        text = texts[src]
        kind = kinds[k % len(kinds)]
        if kind == "value":
            text, note = _yaml_value_mutation(rng, text, YAML_VALUES)
            data = text.encode()
        elif kind == "deep_yaml":
            depth = rng.choice([200, 1000, 10000, 100000])
            opener, closer = rng.choice([("[", "]"), ("{a: ", "}")])
            key = "steps" if protocol else "leds"
            data, note = f"{key}: {opener * depth}1{closer * depth}\n".encode(), f"{depth} levels"
        elif kind == "non_utf8":
            raw = text.encode()
            i = rng.randrange(len(raw))
            data, note = raw[:i] + rng.choice([b"\xff\xfe", b"\x82\xa0", b"\xc3", b"\xed\xa0\x80"]) + raw[i:], "bytes"
        elif kind == "bytes":
            data, note = _byte_mutations(rng, text.encode())
        elif kind == "lines":
            lines = text.splitlines()
            i = rng.randrange(len(lines))
            op = rng.choice(["delete", "duplicate", "indent", "dedent"])
            if op == "delete":
                del lines[i]
            elif op == "duplicate":
                lines.insert(i, lines[i])
            elif op == "indent":
                lines[i] = "  " + lines[i]
            else:
                lines[i] = lines[i].lstrip()
            data, note = "\n".join(lines).encode(), f"line {i} {op}"
        elif kind == "control":
            value = rng.choice(['"\\e[31mred"', '"a\\0b"', '"\\x9b1m"', '"\\r\\rx"', '"[/]"'])
            key = "name"
            data, note = re.sub(r"^name: .*$", lambda m: f"name: {value}", text, count=1, flags=re.M).encode(), f"name={value}"
        elif kind == "unknown_key":
            data, note = (text + rng.choice(["\nbogus: 1\n", "\nsteps: 5\n", "\n- x\n", "\n? [a]\n: b\n"])).encode(), "key"
        elif kind == "big_count":
            data, note = _campaign(rng).encode(), "product"
        elif kind == "name":
            value = rng.choice(['"../../.."', '"/etc/passwd"', '"a/b\\\\c"', '"' + "x" * 300 + '"', '""', '"a\\0b"'])
            data, note = re.sub(r"^name: .*$", lambda m: f"name: {value}", text, count=1, flags=re.M).encode(), f"name={value[:20]}"
        elif kind == "faults":
            value = rng.choice(["{dispenser: [explode]}", "{toaster: [slow]}", "{leds: [slow, nonesuch]}",
                                "{dispenser: slow}", "[1]"])
            data, note = (text + f"  faults: {value}\n").encode(), f"faults={value}"
        else:  # leds
            value = rng.choice(["{channel: 0}", "{channel: 99}", "{channel: 1, width_us: .nan}",
                                "{channel: 1, width_us: 1e400}", "{channel: 1, max_duty: -1}", "[]",
                                "{channel: 1, width_us: 60, max_width_us: 50}"])
            data = re.sub(r"^    red:.*$", lambda m: f"    red: {value}", text, count=1, flags=re.M).encode()
            note = f"red={value}"
        path = folder / f"{prefix}_{k:05d}.yaml"
        path.write_bytes(data)
        cases.append(Case(kind, path, note))
    return cases


def _special_yaml_cases(folder: Path, prefix: str) -> list[Case]:
    d = folder / f"{prefix}_folder.yaml"
    d.mkdir(exist_ok=True)
    fifo = folder / f"{prefix}_fifo.yaml"
    if not fifo.exists():
        os.mkfifo(fifo)
    urandom = folder / f"{prefix}_urandom.yaml"
    if not urandom.exists():
        os.symlink("/dev/urandom", urandom)
    # a billion-laughs style alias bomb: 10**9 strings if the aliases were expanded
    bomb = folder / f"{prefix}_aliases.yaml"
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
    lines += ["name: *a8", "steps: *a8"]
    bomb.write_text("\n".join(lines) + "\n")
    return [Case("not_regular", d, "a folder"), Case("not_regular", fifo, "FIFO"),
            Case("not_regular", urandom, "/dev/urandom"), Case("memory", bomb, "alias bomb")]


def protocol_cases(folder: Path, n: int, seed: int = 0) -> list[Case]:
    """`n` mutated protocol YAMLs (plus special files), each paired with the real simulated rig file."""
    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    cases = _yaml_cases(rng, folder, n, [PROTOCOLS / f for f in PROTOCOL_FILES], "protocol", True)
    cases += _special_yaml_cases(folder, "protocol")
    for c in cases:
        c.rig = PROTOCOLS / RIG_FILE
    return cases


def rig_cases(folder: Path, n: int, seed: int = 0) -> list[Case]:
    """`n` mutated rig YAMLs (plus special files), each paired with a real protocol as the protocol."""
    rng = random.Random(seed + 1)
    folder.mkdir(parents=True, exist_ok=True)
    cases = _yaml_cases(rng, folder, n, [PROTOCOLS / RIG_FILE], "rig", False)
    return cases + _special_yaml_cases(folder, "rig")


# ------------------------------------------------------------------ command-line paths and option values
@dataclasses.dataclass
class CliCase:
    kind: str                 # class of bad input: "long_name", "special_file", "option_value"
    args: list[str]           # the `labkit` arguments
    expect: str               # a regular expression the error output must match
    rc: int = 1               # 1: a LabkitError, 2: a click usage error
    note: str = ""
    untouched: list[Path] = dataclasses.field(default_factory=list)  # paths that must not appear


def _long_name(rng: random.Random) -> str:
    """A file-name component over NAME_MAX (255) bytes: ASCII, or multi-byte characters under 255 characters."""
    if rng.random() < 0.5:
        return "".join(rng.choice("abcxyz_-0129") for _ in range(rng.randint(256, 400)))
    return "".join(rng.choice("éüßøå") for _ in range(rng.randint(130, 250)))  # 2 bytes each


def path_cases(folder: Path, n: int, seed: int = 0) -> list[CliCase]:
    """`n` seeded long-name cases plus every special-file and option-value case, under `folder`.

    `folder` gets a real (empty) session `s.h5`, an export folder `exports/`, a FIFO, a symbolic
    link to the session and a plain file; outputs named after them must be refused before work.
    """
    from labkit.io.session import Session

    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    session = folder / "s.h5"
    if not session.exists():
        Session.create(session, name="fuzz")
    (folder / "exports").mkdir(exist_ok=True)
    fifo, link, plain = folder / "pipe.html", folder / "link.html", folder / "plain.txt"
    if not fifo.exists():
        os.mkfifo(fifo)
    if not link.is_symlink():
        os.symlink(session, link)
    plain.write_text("a file\n")
    s = str(session)
    too_long = r"name of \d+ bytes .*at most 255 bytes"
    cases: list[CliCase] = []
    for k in range(n):
        name = _long_name(rng)
        which = k % 4
        if which == 0:
            target = folder / f"{name}.h5"
            cases.append(CliCase("long_name", ["session", "new", str(target)], "session file has a " + too_long,
                                 note=f"session new, {len(os.fsencode(name))} bytes"))
        elif which == 1:
            out = folder / name
            cases.append(CliCase("long_name", ["report", s, "--out", str(out)], "report folder has a " + too_long,
                                 note=f"report --out, {len(os.fsencode(name))} bytes",
                                 untouched=[folder / "report"]))
        elif which == 2:
            # just under NAME_MAX: fits as a name, but not once the temporary prefix is added
            name = name[:rng.randint(248, 255)] if name.isascii() else name[:rng.randint(124, 127)]
            html = folder / name
            cases.append(CliCase("long_name", ["report", s, "--html", str(html)],
                                 "HTML page has a " + too_long, note=f"report --html, {len(os.fsencode(name))} bytes",
                                 untouched=[folder / "report"]))
        else:
            out = folder / name
            cases.append(CliCase("long_name", ["reconstruct", s, "--out", str(out)],
                                 "--out folder has a " + too_long, note=f"reconstruct --out, {len(os.fsencode(name))} bytes"))
    specials = {"/dev/full": ("/dev/full", "is a device"), "FIFO": (str(fifo), r"is a FIFO \(named pipe\)"),
                "symlink": (str(link), "is a symbolic link"), "folder": (str(folder / "exports"), "is a folder")}
    for note, (target, says) in specials.items():
        if note == "folder":  # click's own check of --html (dir_okay=False) comes first: a usage error
            cases.append(CliCase("special_file", ["report", s, "--html", target], "is a directory", rc=2,
                                 note="report --html folder", untouched=[folder / "report"]))
        else:
            cases.append(CliCase("special_file", ["report", s, "--html", target], rf"{re.escape(target)}: {says}; "
                                 "the HTML page is written only as a regular file", note=f"report --html {note}",
                                 untouched=[folder / "report"]))
        cases.append(CliCase("special_file", ["session", "new", target], rf"{re.escape(target)}: {says}; the "
                             "session file is written only", note=f"session new {note}"))
    for cmd in (["report", s, "--out"], ["reconstruct", s, "--out"]):
        for target in ("/dev/full", str(plain)):
            cases.append(CliCase("special_file", [*cmd, target], rf"{re.escape(target)}: the .*is a file \(or device\)",
                                 note=f"{cmd[0]} --out {Path(target).name}", untouched=[folder / "report"]))
    rig_text = (PROTOCOLS / RIG_FILE).read_text()
    for target in ("/dev/null", str(plain)):
        rig = folder / f"rig_{Path(target).name}.yaml"
        rig.write_text(re.sub(r"^(\s*export_folder:).*$", lambda m: f"{m.group(1)} {target}", rig_text, count=1,
                              flags=re.M))
        cases.append(CliCase("special_file", ["run", str(PROTOCOLS / "drop_series.yaml"), "--rig", str(rig), "--yes"],
                             rf"camera.export_folder {re.escape(target)} is not a folder",
                             note=f"export_folder {Path(target).name}"))
    for value in ("-1", "0", "nan", "inf", "-inf", "1e400"):
        cases.append(CliCase("option_value", ["session", "watch", s, str(folder / "exports"), "--poll", value],
                             "Invalid value for '--poll'", rc=2, note=f"--poll {value}"))
    for value in ("nan", "-1", "abc"):
        cases.append(CliCase("option_value", ["session", "watch", s, str(folder / "exports"), "--settle", "1",
                                              "--timeout", value], "Invalid value for '--timeout'", rc=2,
                             note=f"--timeout {value}"))
    for value in ("éé://::", "tcp://", "tcp://host:0", "tcp://host:99999", "ftp://host:1", "host", "a b:1",
                  "tcp://[::1:1", "tcp://-x:1"):
        cases.append(CliCase("option_value", ["reprocess", s, "--scheduler", value], "is not a scheduler address",
                             rc=2, note=f"--scheduler {value!r}"))
    for value in ("nan", "inf", "-inf", "-0.01", "0"):
        cases.append(CliCase("option_value", ["calibrate", "scale", s, "--mm-per-px", value],
                             "--mm-per-px must be a positive finite number", note=f"--mm-per-px {value}"))
    return cases


# ------------------------------------------------------------------ image folders
IMAGE_KINDS = ("truncated", "byte_flip", "other_depth", "colour_in_mono", "other_size", "colour_among_grey_rgb",
               "beyond_bits", "huge_header", "empty_file", "sidecar", "not_an_image", "numbering_gap",
               "unnumbered", "duplicate_number")


def _drop_image(rng: random.Random, h: int = 48, w: int = 64, top: int = 4000) -> np.ndarray:
    """A dark drop on a bright background, 16-bit values up to `top` (12-bit data)."""
    yy, xx = np.mgrid[:h, :w]
    cy, cx, r = rng.uniform(15, h - 15), rng.uniform(15, w - 15), rng.uniform(6, 12)
    img = np.where((yy - cy) ** 2 + (xx - cx) ** 2 < r * r, top * 0.15, top * 0.9)
    noise = np.random.default_rng(rng.randrange(2**32)).normal(0, top * 0.01, img.shape)  # sensor noise
    return np.clip(img + noise, 0, top - 1).astype(np.uint16)


def image_folder_cases(folder: Path, n: int, seed: int = 0) -> list[Case]:
    """`n` image folders (6 frames each, 12-bit data in 16-bit PNG/TIFF, or 8-bit PNG/BMP/JPEG,
    with a labkit_images.json giving fps 1000), each damaged in one way of IMAGE_KINDS. Frame 2
    is the one damaged where it matters: the reader probes frames 0, 3 and 5 at open."""
    import json

    import cv2

    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    cases = []
    for k in range(n):
        kind = IMAGE_KINDS[k % len(IMAGE_KINDS)]
        ext = rng.choice(["png", "tif"] if kind == "beyond_bits" else ["png", "tif", "bmp", "jpg"])
        deep = ext in ("png", "tif")
        d = folder / f"case{k:04d}_{kind}"
        d.mkdir()
        frames = [_drop_image(rng) for _ in range(6)]
        if not deep:
            frames = [(f // 16).astype(np.uint8) for f in frames]
        if kind == "colour_among_grey_rgb":
            frames = [np.dstack([f, f, f]) for f in frames]
        names = [f"img{i:03d}.{ext}" for i in range(6)]
        if kind == "numbering_gap":
            names[4:] = [f"img{i:03d}.{ext}" for i in (5, 6)]
        for name, f in zip(names, frames):
            cv2.imwrite(str(d / name), f)
        (d / "labkit_images.json").write_text(json.dumps({"fps": 1000.0, "mm_per_px": 0.01}))
        victim = d / names[2]
        refuse, note = "", ""
        if kind == "truncated":
            data = victim.read_bytes()
            cut = rng.randint(max(1, len(data) // 10), len(data) - 1)
            victim.write_bytes(data[:cut])
            refuse, note = "read", f"{victim.name} cut to {cut} of {len(data)} bytes"
        elif kind == "byte_flip":
            data = bytearray(victim.read_bytes())
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(data) // 2, len(data))
                data[i] ^= 1 << rng.randrange(8)
            victim.write_bytes(bytes(data))
            note = f"bits flipped in the data of {victim.name}"
        elif kind == "other_depth":
            f = frames[2]
            cv2.imwrite(str(victim), (f // 16).astype(np.uint8) if deep else (f.astype(np.uint16) * 16))
            refuse, note = ("open" if ext in ("png", "tif") else ""), f"{victim.name} in another bit depth"
        elif kind == "colour_in_mono":
            f = frames[2]
            cv2.imwrite(str(victim), np.dstack([f, f // 2, f]))
            refuse, note = "open", f"{victim.name} colour in a mono folder"
        elif kind == "other_size":
            cv2.imwrite(str(victim), frames[2][:-4])
            refuse, note = "open", f"{victim.name} 4 rows shorter"
        elif kind == "colour_among_grey_rgb":
            f = frames[2][..., 0]
            cv2.imwrite(str(victim), np.dstack([f, f // 3, f]))
            refuse, note = ("read" if ext != "jpg" else ""), f"{victim.name} coloured among grey RGB frames"
        elif kind == "beyond_bits":
            cv2.imwrite(str(victim), (frames[2].astype(np.uint32) * 16).clip(0, 65535).astype(np.uint16))
            refuse, note = "read", f"{victim.name} with 16-bit values in a 12-bit folder"
        elif kind == "huge_header":
            if ext != "png":  # a PNG among frames of another format: two sets of numbered frames
                cv2.imwrite(str(d / names[2].replace(ext, "png")), frames[2])
            if ext == "png":
                data = bytearray(victim.read_bytes())
                side = rng.choice([9000, 20000, 65535])
                data[16:24] = side.to_bytes(4, "big") * 2
                victim.write_bytes(bytes(data))
                refuse, note = "open", f"{victim.name} header claims {side}x{side}"
            else:
                refuse, note = "open", "a PNG among other frames"
        elif kind == "empty_file":
            victim.write_bytes(b"")
            refuse, note = "open", f"{victim.name} empty"
        elif kind == "sidecar":
            choice = rng.choice(["not json", "array", "fps text", "fps -1", "fps nan", "fps huge", "devzero",
                                 "big"])
            side = d / "labkit_images.json"
            side.unlink()
            if choice == "devzero":
                os.symlink("/dev/zero", side)
            else:
                side.write_text({"not json": "{fps: 1", "array": "[1000]", "fps text": '{"fps": "fast"}',
                                 "fps -1": '{"fps": -1}', "fps nan": '{"fps": NaN}', "fps huge": '{"fps": 1e400}',
                                 "big": '{"fps": 1000, "x": "' + "y" * 200000 + '"}'}[choice])
            refuse, note = "open", f"sidecar: {choice}"
        elif kind == "not_an_image":
            victim.write_text("this is not an image\n" * rng.randint(1, 50))
            refuse, note = "open", f"{victim.name} is text"
        elif kind == "numbering_gap":
            refuse, note = "open", "frame numbers 0-3, 5, 6 (frame 4 missing)"
        elif kind == "unnumbered":
            for i, name in enumerate(names):
                (d / name).rename(d / f"shot_{'abcdef'[i]}.{ext}")
            refuse, note = "open", "no numbered frames"
        elif kind == "duplicate_number":
            (d / names[1]).rename(d / f"img01.{ext}")
            cv2.imwrite(str(d / f"img1.{ext}"), frames[1])
            refuse, note = "open", "img01 and img1"
        cases.append(Case(kind, d, note, refuse=refuse))
    return cases


def api_images(path: Path) -> None:
    """Open an image folder and read every frame, as a measurement does."""
    from labkit.io import images

    rec = images.open(path)
    for _, block in rec.iter_chunks(frames=2):
        pass


# ------------------------------------------------------------------ what a user does with them
def api_photron(path: Path) -> None:
    """Open the export and read its first and last frame, as a script would."""
    from labkit.io import photron

    rec = photron.open(path)
    rec.header.summary()
    if len(rec):
        rec[0]
        rec[-1]


def api_dry_run(protocol_path: Path, rig_path: Path) -> None:
    """Validate a protocol against a rig and check its limits, touching no device (as `run --dry-run`)."""
    from labkit.config import load_rig
    from labkit.hardware.rig import open_rig
    from labkit.protocol.plan import plan
    from labkit.protocol.schema import load_protocol

    proto = load_protocol(protocol_path)
    rig = open_rig(load_rig(rig_path, simulate=True))
    try:
        plan(proto, rig)
    finally:
        rig.close()


def api_case(case: Case, corpus: str) -> None:
    if corpus == "photron":
        api_photron(case.path)
    elif corpus == "protocol":
        api_dry_run(case.path, case.rig)
    else:
        api_dry_run(PROTOCOLS / "drop_series.yaml", case.path)


class _Timeout(BaseException):
    """Raised by the alarm inside a case that ran too long (a BaseException: no `except Exception` eats it)."""


def run_guarded(fn, *args, timeout_s: float = 5.0) -> tuple[str, str, float]:
    """(outcome, message, seconds) of `fn(*args)` under a wall-clock alarm (main thread only)."""
    from labkit.errors import LabkitError

    def _alarm(signum, frame):
        raise _Timeout()

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    t0 = time.perf_counter()
    try:
        fn(*args)
        outcome, msg = "ok", ""
    except _Timeout:
        outcome, msg = "timeout", f"no answer within {timeout_s} s"
    except LabkitError as exc:
        msg = str(exc)
        outcome = "error" if msg and "\n" not in msg else "bad_error"
    except MemoryError:
        outcome, msg = "memory", "MemoryError"
    except Exception as exc:  # noqa: BLE001 - classifying is the point
        outcome, msg = "exception", f"{type(exc).__name__}: {exc}"[:300]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return outcome, msg, time.perf_counter() - t0
