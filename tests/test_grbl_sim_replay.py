"""Every byte exchange recorded from the real GRBL 1.1h firmware, replayed against labkit's GRBL
simulator (simulators/grbl.py): the simulator must answer each one as the firmware did, timing aside.

The recordings (tests/data/grbl-1.1h-firmware/fw*.json, see its README) are lists of
`[label, bytes sent, bytes received, seconds waited]` (fw1 has no waits). Each script runs on a
fresh simulator with a virtual clock: the host's bytes go in, the clock advances by the recorded
wait (or the firmware time of PACE below), and whatever the simulator answered by then is that
exchange's reply. An entry sent as `?...` is a poll: `?` every POLL_S until the state named in its
label, compared as the sequence of states seen ("Hold:1 -> Hold:0").

The simulator runs as grbl-sim was recorded (SIM_OPTIONS): the v1.1h tag's `$I` build date, every
input pin reading active (`Pn:PXYZRHS`; the active Z limit also fails homing's pull-off), and each
write arriving whole over a pseudo-terminal (its real-time bytes are served before its lines).

Timing aside means (each rule is applied to the firmware's reply and the simulator's alike):
- clock: the recorded waits leave out the recorder's pauses between exchanges, and grbl-sim runs
  motion and its 500 ms alarm delay at its own, slower pace than a board (see the README); where
  that put a reply into another exchange, PACE gives the seconds the firmware itself spent (as its
  own replies show: how far a move had got, whether a message had come);
- positions: MPos/WPos numbers while the state is Run, Jog, Hold or Home (where the plunger is at
  that instant), and in every report after a motion was interrupted (feed hold, jog cancel or
  reset while moving: where it stopped depends on when the byte arrived) until an absolute move
  or homing sets the position again;
- FS and Bf numbers while moving (the current rate during acceleration; blocks already done);
- a `?` sent in the same write right after `!` may be served before or after the hold begins (the
  serial interrupt and the main loop race): a Hold:1 report there reads as the Run before it.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import pytest

import simulators
import simulators.base
import simulators.grbl

DATA = Path(__file__).parent / "data" / "grbl-1.1h-firmware"
SCRIPTS = ("fw", "fw1", "fw2")
# grbl-sim as recorded: the v1.1h tag's build date, every input pin reading active, and each write
# arriving whole over its pseudo-terminal (its real-time bytes are flagged before its lines are parsed)
SIM_OPTIONS = {"build": "20190825", "pins": "PXYZRHS", "batched_input": True}
DEFAULT_WAIT_S = 0.05  # fw1 was recorded without its waits: a host reading at once
POLL_S = 0.01  # virtual clock step (s) and the period of `?...` polls
POLL_LIMIT_S = 15.0

# (script, label) -> seconds of firmware time from this exchange's bytes to the next exchange's, where
# the recorded wait (which leaves out the recorder's pauses between exchanges, and runs on grbl-sim's
# slow pace) would put a reply into another exchange than the firmware's own replies show
PACE: dict[tuple[str, str], float] = {
    # the recorder paused 0.8 s before the next `?`: the hold is complete there (Hold:0)
    ("fw", "! + ? (same write)"): 0.8,
    ("fw", "0x85 + ?"): 0.8,  # likewise: the cancelled jog has stopped at the next report (Idle)
    # the resumed 1 mm move (0.9 mm left at 0.5 mm/s) still ran through these five exchanges (Z 0.100 ->
    # 0.648 in the firmware's reports) and ended in the sixth, which then answers the four queued lines
    ("fw", "G4 P0 (move in progress)"): 0.6,
    ("fw", "jog $J=G91 Z0.5 F30"): 0.3,
    ("fw", "G1 during jog"): 0.3,
    ("fw", "$J= during jog"): 1.0,  # the 0.6 mm of jogs still run at the next exchange (Jog)
    # `$J=G91 F30` (no axis words) jogs to machine zero, then this 0.2 mm jog: both are done at the
    # next report (Idle at 0.200)
    ("fw", "$J=G91 Z0.2 F60 (short)"): 3.0,
    # the firmware moved 0.02 mm before the reset: the reset came right after the move started
    ("fw", "G1 Z1 F30 (for reset in motion)"): 0.0,
    # `!` came in the move's last segments (the dwell's ok follows it and the report after it is
    # still Hold:1; the reset then finds motion: ALARM:3)
    ("fw", "G1 Z0.3 F300, G4 P0 (hold->reset)"): 0.17,
    ("fw", "!"): 0.01,
    # grbl-sim's 500 ms alarm delay lasted over 1.1 s: these exchanges were inside it
    ("fw", "? 0.3 s after ALARM:2"): 0.05,
    ("fw", "? 0.8 s after ALARM:2"): 0.05,
    ("fw", "0x18 0.15 s after ALARM:2"): 0.1,
    ("fw", "? after that reset"): 0.1,
    # fw1 was recorded without waits; the firmware's replies show how far it got
    ("fw1", "! hold + ?"): 0.01,  # the next report is still decelerating (Hold:1)
    ("fw1", "0x18 in motion"): 0.6,  # ALARM:3, then after the 500 ms delay the dwell's ok and the banner
    # a reset while the G90 move still ran: ALARM:3; the next two exchanges fall into its 500 ms
    # delay (their bytes are flushed), the second lasting until the dwell's ok and the banner
    ("fw1", "$X (soft)"): 0.5,
    ("fw1", "$H (homing on)"): 3.0,  # the 1 mm pull-off at $24 = 25 mm/min, ALARM:8, its delay
    # fw2's `!`, jog cancel and `~`: the polls that follow saw the deceleration (Hold:1, Jog, Run)
    ("fw2", "!"): 0.01,
    ("fw2", "~"): 0.05,
    ("fw2", "0x85 jog cancel"): 0.01,
    ("fw2", "! during jog"): 0.01,
    # inside the alarm delay: the reset sent next is discarded and the message comes after it
    ("fw2", "G1 Z1 in check mode (past limit)"): 0.35,
    # the first move had gone 0.2 mm (Z -1.204) when the next report came: still running
    ("fw2", "G91 G1 Z-0.5 F30 then G1 Z1 F300 (2nd past limit while 1st runs)"): 0.4,
}

_MOTION_STATES = ("Run", "Jog", "Hold", "Home")
_STATUS = re.compile(r"<([A-Za-z]+(?::\d)?)\|([^>]*)>")


@functools.lru_cache(maxsize=None)
def load(script: str) -> tuple[tuple[str, bytes, bytes, float | None], ...]:
    """The exchanges of fw*.json as (label, sent, received, wait_s or None); strings hold bytes."""
    rows = json.loads((DATA / f"{script}.json").read_text())
    return tuple((r[0], r[1].encode("latin-1"), r[2].encode("latin-1"), r[3] if len(r) > 3 else None) for r in rows)


class _Clock:
    """A virtual monotonic clock standing in for the `time` module of the simulator."""

    def __init__(self):
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    def time(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def _drain(sim, clock: _Clock, wait_s: float) -> bytes:
    """Advance the clock by `wait_s` in POLL_S steps; everything the simulator answered meanwhile."""
    out = bytearray(sim.read(1 << 20))
    steps = max(1, round(wait_s / POLL_S))
    for _ in range(steps):
        clock.sleep(wait_s / steps)
        out += sim.read(1 << 20)
    return bytes(out)


def _poll(sim, clock: _Clock, target: str) -> bytes:
    """`?` every POLL_S until the report's state is `target`; the distinct states seen, joined."""
    seen: list[str] = []
    t_end = clock.t + POLL_LIMIT_S
    while clock.t < t_end:
        sim.feed(b"?")
        for m in _STATUS.finditer(_drain(sim, clock, POLL_S).decode(errors="replace")):
            if not seen or seen[-1] != m.group(1):
                seen.append(m.group(1))
        if seen and seen[-1] == target:
            break
    return " -> ".join(seen).encode()


@functools.lru_cache(maxsize=None)
def replay(script: str) -> tuple[bytes, ...]:
    """The simulator's reply to each exchange of `script`, in order."""
    clock = _Clock()
    saved = simulators.base.time, simulators.grbl.time
    simulators.base.time = simulators.grbl.time = clock
    try:
        sim = simulators.make("grbl", **SIM_OPTIONS)
        _drain(sim, clock, 1.0)  # the power-up banner: the recordings start with a reset
        got = []
        for label, sent, _, wait in load(script):
            wait_s = PACE.get((script, label), DEFAULT_WAIT_S if wait is None else wait)
            if sent == b"?...":
                got.append(_poll(sim, clock, label.split(" ", 1)[1]))
            else:
                sim.feed(sent)
                got.append(_drain(sim, clock, wait_s))
        return tuple(got)
    finally:
        simulators.base.time, simulators.grbl.time = saved


@functools.lru_cache(maxsize=None)
def _contexts(script: str) -> tuple[dict, ...]:
    """Per exchange, what timing leaves open there, from the firmware's own replies (see module doc)."""
    ctx = []
    moving = unsettled = False
    for label, sent, received, _ in load(script):
        if moving and any(b in sent for b in (b"!", b"\x85", b"\x18")):
            unsettled = True
        ctx.append({"unsettled": unsettled, "hold_race": b"!?" in sent})
        text = received.decode(errors="replace")
        if sent == b"?...":
            moving = text.rsplit(" -> ", 1)[-1] in ("Run", "Jog", "Hold:1", "Home")
            continue
        if "Grbl 1.1h" in text:
            moving = False
        for m in _STATUS.finditer(text):
            moving = m.group(1).startswith(_MOTION_STATES) and m.group(1) != "Hold:0"
        line = sent.decode(errors="replace").upper()
        if re.search(r"(^|\n)(G\d|\$J=).*[XYZ]-?\d", line) and "ok" in text:
            moving = True
        if re.search(r"G90 G1 Z|\$H\n|G53", line):
            unsettled = False  # an absolute target or homing: the position is known again
    return tuple(ctx)


def normalise(reply: bytes, ctx: dict) -> str:
    """The reply with what timing decides replaced by placeholders (see the module docstring)."""
    text = reply.decode("latin-1")

    def status(m):
        state, fields = m.group(1), m.group(2).split("|")
        if ctx["hold_race"] and state == "Hold:1":
            state = "Run"
        moving = state.startswith(_MOTION_STATES)
        out = []
        for f in fields:
            name, _, value = f.partition(":")
            if name in ("MPos", "WPos") and (moving or ctx["unsettled"]):
                value = "<pos>"
            elif name in ("FS", "Bf") and moving:
                value = "<" + name + ">"
            out.append(f"{name}:{value}")
        return "<" + "|".join([state] + out) + ">"

    return _STATUS.sub(status, text)


CASES = [(s, i, e[0]) for s in SCRIPTS for i, e in enumerate(load(s))]


def test_pace_names_recorded_exchanges():
    labels = {(s, e[0]) for s in SCRIPTS for e in load(s)}
    assert set(PACE) <= labels, sorted(set(PACE) - labels)


def test_normalising_keeps_what_timing_does_not_decide():
    ctx = {"unsettled": False, "hold_race": False}
    idle = b"<Idle|MPos:0.000,0.000,-1.000|FS:0,0|Pn:PXYZRHS|WCO:0.000,0.000,0.000>\r\n"
    assert normalise(idle, ctx) == idle.decode()  # a settled position and every field stay exact
    run = b"<Run|MPos:0.000,0.000,0.024|FS:204,0|Pn:PXYZRHS|Ov:100,100,100>\r\n"
    assert normalise(run, ctx) == "<Run|MPos:<pos>|FS:<FS>|Pn:PXYZRHS|Ov:100,100,100>\r\n"
    assert normalise(b"error:2\r\n", ctx) != normalise(b"error:20\r\n", ctx)


def test_every_recording_is_replayed():
    counts = {s: len(load(s)) for s in SCRIPTS}
    assert counts == {"fw": 125, "fw1": 75, "fw2": 63}  # a format change must not skip exchanges silently
    assert all(len(replay(s)) == counts[s] for s in SCRIPTS)


@pytest.mark.parametrize("script,index,label", CASES, ids=[f"{s}-{i:03d}-{label}" for s, i, label in CASES])
def test_simulator_answers_like_the_firmware(script, index, label):
    _, sent, expected, _ = load(script)[index]
    ctx = _contexts(script)[index]
    got = replay(script)[index]
    assert normalise(got, ctx) == normalise(expected, ctx), f"{label!r}: sent {sent!r}"
