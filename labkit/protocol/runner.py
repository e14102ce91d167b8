"""Run a protocol on a rig: plan -> units -> journal, resume, safe stop.

A protocol expands into units (one prompt, one prime, one calibration recording, one drop),
each with a stable id such as `steps[4].campaign.PDMS.alpha45.rep1.drop2`. The session's
journal records every unit done; `resume=True` skips them, so an interrupted campaign continues
at the first incomplete unit without repeating a completed drop. A drop whose export arrived but
whose journal entry did not (a fault at the wrong moment) is recognised by the unit id in its
metadata and counts as done.

A resumed run asks again the set-up prompt of the block it resumes in (a campaign's "mount
substrate X at alpha Y" before the first remaining drop of that block): the operator may have
touched the rig since, and the stage is set from that answer.

The plunger position (travel used, mm, and the controller's machine position it corresponds to)
is journaled with every unit that moves it (before it, with the most that unit may push as
`pending_mm`, and in its `unit_done`) and with every fault, after the stop re-read it from the
controller; `resume=True` restores the last record before connecting, so the syringe check
counts what is left, not a full syringe (`refilled=True`: the syringe was refilled since, and
the travel counts from the plunger's position at connect).

Without a terminal to answer (stdin closed or not a TTY) and the default `confirm`, a run whose
units would ask the operator anything is refused before any device is touched.

Each drop is judged once its export is registered (labkit.protocol.judge): one line in the log
with D0, U0, We, V_GT, the contact frame and any failed check, and the verdict stored on the
recording (judge_* attributes, `judged_bad` = the reason on a bad drop). A block's `repeat_bad:
N` records a bad drop again, up to N times, under the same unit id: every recording is kept
(the repeat's metadata says `attempt` and `repeat_of`), the unit is done after the last one.
A resumed run counts the attempts the session already holds for a drop: a drop interrupted
between a bad recording and its repeat continues at the next attempt, so a unit never has more
than 1 + N recordings however often its block is resumed. `Runner(judge=False)` turns the
judging off.

Any fault or Ctrl-C: motion stopped, LEDs off, complete exports registered, the fault journaled,
then a clear one-line LabkitError for the CLI. Only expected faults (LabkitError, Ctrl-C, serial
errors) become that one line; anything else is a bug and is re-raised as it is, after the same
safe stop.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import serial

from .. import capture
from ..errors import LabkitError, SafetyLimitError
from ..hardware.grbl import SyringeConfig
from ..hardware.manual import ExportFolderCamera
from ..hardware.rig import Rig
from ..io.session import Session
from . import judge as drop_judge
from .schema import MAX_UNITS, Protocol


#: Rough volume of one drop for the syringe check before a run, uL (a water drop from the usual
#: cannula; `dispenser.drop.max_ul` bounds one drop while it runs).
DROP_UL_ESTIMATE = 5.0


@dataclass
class Unit:
    id: str
    kind: str  # prompt | prime | light | drop
    params: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    setup: str | None = None  # id of the prompt unit whose answer this unit needs (a campaign's mount)
    repeated: bool = False  # a set-up prompt asked again on resume (not a unit of the plan)


def _led_settings(leds: dict) -> dict:
    out = {}
    for name, s in leds.items():
        d = {"enabled": s.enabled}
        if s.width_us is not None:
            d["width_s"] = s.width_us * 1e-6
        if s.delay_us is not None:
            d["delay_s"] = s.delay_us * 1e-6
        out[name] = d
    return out


def expand(protocol: Protocol) -> list[Unit]:
    """The flat list of units a protocol runs, in order."""
    n = protocol.unit_count()  # counted first: building 10**7 units would hang or exhaust memory
    if n > MAX_UNITS:
        raise SafetyLimitError(f"protocol {protocol.name!r} expands into {n} units, more than {MAX_UNITS}")
    units: list[Unit] = []
    for i, step in enumerate(protocol.steps):
        base = f"steps[{i}].{step.kind}"
        if step.prompt:
            units.append(Unit(base, "prompt", {"message": step.prompt.message}))
        elif step.prime:
            units.append(Unit(base, "prime", step.prime.model_dump()))
        elif step.crosstalk:
            for light in step.crosstalk.lights:
                units.append(Unit(f"{base}.{light}", "light", {"lights": {light: True}},
                                  {"protocol_step": f"{base}.{light}", "calibration": "crosstalk", "light": light}))
            units.append(Unit(f"{base}.all", "light", {"lights": {k: True for k in step.crosstalk.lights}},
                              {"protocol_step": f"{base}.all", "calibration": "crosstalk", "light": "all"}))
        elif step.drop_series:
            s = step.drop_series
            for k in range(s.drops):
                uid = f"{base}.drop{k}"
                units.append(Unit(uid, "drop", {"leds": _led_settings(s.leds), "pause_s": s.pause_s,
                                                "wait_export": s.wait_export, "repeat_bad": s.repeat_bad},
                                  {"substrate": s.substrate, "alpha_deg": s.alpha_deg, "drop_index": k,
                                   "protocol_step": uid}))
        elif step.campaign:
            c = step.campaign
            for sub in c.substrates:
                n = 0  # drop index counts per substrate
                for alpha in c.alphas_deg:
                    tag = f"{base}.{sub}.alpha{alpha:g}"
                    if c.prompt_mount:
                        units.append(Unit(f"{tag}.mount", "prompt",
                                          {"message": f"Mount substrate {sub} with its grooves at alpha = {alpha:g} deg "
                                                      "to the camera axis", "stage": (sub, alpha)}))
                    for rep in range(c.repetitions):
                        for k in range(c.drops):
                            uid = f"{tag}.rep{rep}.drop{k}"
                            units.append(Unit(uid, "drop", {"leds": _led_settings(c.leds), "pause_s": 0.0,
                                                            "wait_export": True, "repeat_bad": c.repeat_bad},
                                              {"substrate": sub, "alpha_deg": alpha, "drop_index": n,
                                               "repetition": rep, "protocol_step": uid},
                                              setup=f"{tag}.mount" if c.prompt_mount else None))
                            n += 1
    return units


def stdin_is_terminal() -> bool:
    """Can an operator answer at this process's stdin (open, and a terminal)?"""
    try:
        return sys.stdin is not None and not sys.stdin.closed and sys.stdin.isatty()
    except (ValueError, OSError):  # closed underneath, or a stream without a file descriptor
        return False


def _short(text: str, n: int = 70) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[:n - 3] + "..."


def unanswerable_message(what: str, questions: list[str]) -> str:
    """The one-line refusal of a run whose `questions` (operator prompts) no terminal can answer."""
    shown = "; ".join(repr(_short(q)) for q in questions[:3])
    more = f" and {len(questions) - 3} more" if len(questions) > 3 else ""
    return (f"{what} would ask the operator {len(questions)} question(s) ({shown}{more}) but stdin is closed or "
            "not a terminal, so none could be answered; pass --yes to confirm prompts automatically, or run it "
            "from a terminal (nothing was sent to any device)")


def _ask_operator(message: str) -> None:
    """Wait for the operator's Enter; a closed stdin (no terminal) is a clear error."""
    if sys.stdin is None or sys.stdin.closed:
        raise LabkitError(f"operator prompt {message!r} but stdin is closed; pass --yes to confirm prompts "
                          "automatically")
    try:
        input(f"{message}  [Enter to continue] ")
    except EOFError:
        raise LabkitError(f"operator prompt {message!r} but stdin is closed (no terminal); pass --yes to confirm "
                          "prompts automatically") from None


@dataclass
class RunReport:
    units: int  # units of the plan
    done: int  # of them run now
    skipped: int  # of them done before (resume)
    recordings: list
    seconds: float
    repeated: int = 0  # set-up prompts asked again on resume
    judged_bad: list = field(default_factory=list)  # ids of the recordings judged bad
    repeats: int = 0  # of `recordings`, those that record a drop again after a bad one (repeat_bad)


class Runner:
    """Executes a protocol's units on a rig, journaling into a session."""

    def __init__(self, protocol: Protocol, rig: Rig, session: Session, resume: bool = False,
                 confirm: Callable[[str], None] | None = None, log: Callable[[str], None] = print,
                 progress: Callable[[int, int, str], None] | None = None,
                 resume_hint: str = "Resume with --resume.", refilled: bool = False, judge: bool = True):
        self.protocol, self.rig, self.session = protocol, rig, session
        self.resume = resume
        self.refilled = refilled  # the syringe is full now: the session's plunger record is not restored
        self.confirm = confirm or _ask_operator
        self.resume_hint = resume_hint
        self.log = log
        self.progress = progress
        self.units = expand(protocol)
        self._led_state: dict | None = None
        self._inflight: list[tuple[Unit, float]] = []  # triggered units whose export is not registered yet
        self._ignored: set = set()
        self._known: set | None = None  # resolved header paths registered in the session
        self.ignored_exports: list[str] = []
        self.judge = judge  # judge each drop as it is registered (labkit.protocol.judge)
        self.judged_bad: list[str] = []
        self.repeats = 0  # recordings of this run that record a drop again (repeat_bad)

    # ------------------------------------------------------------ planning
    def done_units(self) -> set[str]:
        done = {e["unit"] for e in self.session.journal() if e.get("event") == "unit_done"}
        allowed = {u.id: int(u.params.get("repeat_bad", 0)) for u in self.units if u.kind == "drop"}
        tries: dict[str, int] = {}
        for r in self.session.recordings():  # exports registered without their journal entry
            uid = r.get("protocol_step")
            if not uid:
                continue
            tries[uid] = tries.get(uid, 0) + 1
            # a drop judged bad with repeats left is not done: the resumed run records it again
            if not r.get("judged_bad") or tries[uid] > allowed.get(uid, 0):
                done.add(uid)
        return done

    def prior_attempts(self) -> dict[str, list[str]]:
        """Per drop unit id, the ids of its recordings the session already holds, in order (on a
        resumed run, the bad attempts of a drop that still has repeats left)."""
        out: dict[str, list[str]] = {}
        for r in self.session.recordings():
            uid = r.get("protocol_step")
            if uid:
                out.setdefault(uid, []).append(r["id"])
        return out

    def check_limits(self) -> None:
        """Refuse the protocol before anything runs if a setting exceeds a rig limit, or if it
        needs more liquid than a full syringe holds."""
        self.check_settings()
        self.check_syringe(self.units)

    def check_settings(self) -> None:
        """Refuse the protocol if an LED or flow setting exceeds a rig limit (touches no device)."""
        for u in self.units:
            if u.kind == "drop":
                try:
                    self.rig.leds.check(u.params["leds"])
                except SafetyLimitError as exc:
                    raise SafetyLimitError(f"{u.id}: {exc}") from None
            if u.kind == "prime":
                cap = self.rig.config.dispenser.syringe
                if u.params["rate_ul_s"] > cap.max_flow_ul_s:
                    raise SafetyLimitError(f"{u.id}: rate {u.params['rate_ul_s']} uL/s exceeds the rig's "
                                           f"max_flow_ul_s {cap.max_flow_ul_s}")
                self._check_rate(u.id, u.params["rate_ul_s"])
        if any(u.kind == "drop" for u in self.units):
            self._check_rate("drops (the rig file's dispenser.drop.rate_ul_s)",
                             self.rig.config.dispenser.drop.rate_ul_s)

    def check_syringe(self, units: list[Unit], used_ul: float = 0.0, source: str = "") -> None:
        """Refuse `units` if they need more liquid (~DROP_UL_ESTIMATE uL a drop, plus primes) than
        the syringe has left after `used_ul` (uL; `source` says where that figure comes from)."""
        drops = sum(u.kind == "drop" for u in units)
        primed = sum(u.params.get("volume_ul", 0.0) for u in units if u.kind == "prime")
        sy = self.rig.config.dispenser.syringe
        cap_ul = SyringeConfig(sy.inner_diameter_mm, sy.travel_mm).capacity_ul
        need = drops * DROP_UL_ESTIMATE + primed
        what = f"{drops} drops of ~{DROP_UL_ESTIMATE:g} uL" + (f" + {primed:g} uL priming" if primed else "")
        if used_ul <= 1e-9:
            if need > cap_ul:
                raise SafetyLimitError(f"the protocol needs about {need:.0f} uL ({what}) but the syringe "
                                       f"holds {cap_ul:.0f} uL; split it or add refill prompts")
            return
        left = max(0.0, cap_ul - used_ul)
        if need > left:
            raise SafetyLimitError(
                f"the {len(units)} remaining unit(s) need about {need:.0f} uL ({what}) but only {left:.1f} uL of the "
                f"syringe's {cap_ul:.0f} uL are left ({used_ul:.1f} uL used{source}); nothing was moved: refill the "
                "syringe and resume saying so (labkit run --resume --refilled)")

    def _check_rate(self, what: str, rate_ul_s: float) -> None:
        check = getattr(self.rig.dispenser, "check_rate", None)  # the dispenser's own range, no I/O
        if check is not None:
            try:
                check(rate_ul_s)
            except SafetyLimitError as exc:
                raise SafetyLimitError(f"{what}: {exc}") from None

    def plan(self) -> list[tuple[Unit, bool]]:
        done = self.done_units() if self.resume else set()
        return [(u, u.id in done) for u in self.units]

    def schedule(self, plan: list[tuple[Unit, bool]] | None = None) -> list[Unit]:
        """The units this run executes, in order: the plan's units not done yet, and before the
        first remaining unit of a block whose set-up prompt was answered in an earlier run, that
        prompt again (`repeated`)."""
        plan = self.plan() if plan is None else plan
        done = {u.id for u, d in plan if d}
        by_id = {u.id: u for u in self.units}
        out: list[Unit] = []
        asked: set = set()
        for u, d in plan:
            if d:
                continue
            if u.kind == "prompt":
                asked.add(u.id)
            if u.setup and u.setup in done and u.setup not in asked and u.setup in by_id:
                p = by_id[u.setup]
                out.append(Unit(p.id, p.kind, dict(p.params), dict(p.meta), repeated=True))
                asked.add(u.setup)
            out.append(u)
        return out

    def questions(self, units: list[Unit]) -> list[str]:
        """What running `units` asks the operator: every prompt, and a calibration clip per
        crosstalk recording when the camera is triggered by hand."""
        out = [u.params["message"] for u in units if u.kind == "prompt"]
        if isinstance(self.rig.camera, ExportFolderCamera):
            out += [f"Record a calibration clip ({u.meta.get('light', u.id)})" for u in units if u.kind == "light"]
        return out

    def check_answerable(self, units: list[Unit] | None = None) -> None:
        """LabkitError if `units` (default: this run's schedule) would ask the operator anything
        while `confirm` is the terminal's and stdin is no terminal. Touches no device."""
        if self.confirm is not _ask_operator or stdin_is_terminal():
            return
        qs = self.questions(self.schedule() if units is None else units)
        if qs:
            raise LabkitError(unanswerable_message(f"protocol {self.protocol.name!r}", qs))

    def plunger_record(self) -> dict | None:
        """The last plunger position the session journaled (see the module docstring), or None."""
        for e in reversed(self.session.journal()):
            p = e.get("plunger")
            if isinstance(p, dict) and "position_mm" in p:
                return p
        return None

    def _plunger(self) -> dict | None:
        get = getattr(self.rig.dispenser, "plunger_state", None)  # the NE-1000 keeps no plunger position
        return get() if get else None

    def _pending_mm(self, u: Unit) -> float:
        """The most plunger travel unit `u` may use, mm (what a process killed during it may have pushed)."""
        sy = getattr(self.rig.dispenser, "syringe", None)
        if sy is None or u.kind not in ("prime", "drop"):
            return 0.0
        ul = u.params["volume_ul"] if u.kind == "prime" else self.rig.config.dispenser.drop.max_ul
        return ul / sy.ul_per_mm + 1.0 / sy.steps_per_mm

    # ------------------------------------------------------------ running
    def run(self) -> RunReport:
        t0 = time.monotonic()
        self.check_settings()
        prior = [e for e in self.session.journal() if e.get("event") == "run_start"
                 and e.get("protocol") == self.protocol.name]
        if prior and not self.resume:
            raise LabkitError(f"{self.session.path}: protocol {self.protocol.name!r} already ran in this session; "
                              "use --resume to continue it, or a new session")
        plan = self.plan()
        todo = [u for u, done in plan if not done]
        steps = self.schedule(plan)
        record = self.plunger_record() if self.resume and todo and not self.refilled else None
        used_ul = 0.0
        if record and self._plunger() is not None:
            used_ul = float(record["position_mm"]) * self.rig.dispenser.syringe.ul_per_mm
        self.check_syringe(todo, used_ul, " so far, as this session recorded it")
        self.check_answerable(steps)
        self._known = {str(self.session.export_path(r).resolve()) for r in self.session.recordings()}
        self.session.journal_append({"event": "run_start", "protocol": self.protocol.name, "units": len(plan),
                                     "todo": len(todo), "resume": self.resume, "repeated_prompts":
                                     [u.id for u in steps if u.repeated]})
        prior = self.prior_attempts() if self.resume else {}
        recs: list[str] = []
        current = None
        stopped = False
        try:
            if todo:
                if record and self._plunger() is not None:
                    self.rig.dispenser.restore_plunger(record)
                self.rig.connect()
                if record and self._plunger() is not None:  # reconciled with the controller's MPos now
                    state = self._plunger()
                    self.session.journal_append({"event": "plunger", "unit": None, "restored": True,
                                                 "plunger": state})
                    if state["used_ul"] > used_ul + 1e-6:
                        self.check_syringe(todo, state["used_ul"], " so far, as the controller reports it")
                elif self.refilled and self._plunger() is not None:  # counted from here: a full syringe
                    self.session.journal_append({"event": "plunger", "unit": None, "refilled": True,
                                                 "plunger": self._plunger()})
            k = len(plan) - len(todo)
            for u in steps:
                current = u
                if self.progress and not u.repeated:
                    self.progress(k, len(plan), u.id)
                moves = u.kind in ("prime", "drop") and self._plunger() is not None
                if moves:  # should the process die during the move: what it may have pushed at most
                    self.session.journal_append({"event": "plunger", "unit": u.id, "plunger": {
                        **self._plunger(), "pending_mm": self._pending_mm(u)}})
                first = 0  # attempts of this drop recorded by an earlier run (all judged bad)
                if u.kind == "drop" and prior.get(u.id):
                    first = len(prior[u.id])
                    self.log(f"{u.id}: repeating the drop ({first} of at most {u.params.get('repeat_bad', 0)}), "
                             f"{prior[u.id][-1]} judged bad in an earlier run")
                    u = self._attempt(u, first, prior[u.id][-1], resumed=True)
                rid = self._unit(u)
                if rid:
                    recs.append(rid)
                    if first:
                        self.repeats += 1
                    if u.kind == "drop":
                        more = self._judge_and_repeat(u, rid, first)
                        recs += more
                        rid = more[-1] if more else rid
                if u.repeated:
                    self.session.journal_append({"event": "prompt_repeated", "unit": u.id})
                    continue
                entry = {"event": "unit_done", "unit": u.id, "recording": rid}
                if moves:
                    entry["plunger"] = self._plunger()
                self.session.journal_append(entry)
                k += 1
            self._flush_inflight()
            if self.progress:
                self.progress(len(plan), len(plan), "done")
        except BaseException as exc:
            expected = isinstance(exc, (LabkitError, KeyboardInterrupt, serial.SerialException, OSError))
            stop = self.rig.safe_stop()  # first, whatever the fault: motion stopped, LEDs off
            stopped = True
            rescued = self._register_leftovers()
            if isinstance(exc, KeyboardInterrupt):
                what = "interrupted (Ctrl-C)"
            elif expected:
                what = "fault: " + " ".join(str(exc).split())
            else:
                what = f"internal error {type(exc).__name__}: {exc}"
            entry = {"event": "fault", "unit": current.id if current else None,
                     "message": what, "stop_problems": stop.problems,
                     "motion_stopped": stop.motion_stopped, "leds_off": stop.leds_off,
                     "registered_after": rescued}
            try:  # the stop re-read the position from the controller (or kept the worst case)
                plunger = self._plunger()
            except Exception:
                plunger = None
            if plunger is not None:
                entry["plunger"] = plunger
            self.session.journal_append(entry)
            if not expected:
                raise  # a bug: its traceback is the report (the hardware is already safe)
            msg = (f"run stopped at {current.id if current else 'start'}: {what}. {stop.summary()}"
                   f"; {len(rescued)} complete export(s) registered. {self.resume_hint}")
            raise LabkitError(msg) from (None if isinstance(exc, KeyboardInterrupt) else exc)
        finally:
            try:
                if self.rig.connected and not stopped:
                    self.rig.leds.all_off()
            except Exception:
                pass
        self.session.journal_append({"event": "run_end", "protocol": self.protocol.name})
        return RunReport(len(plan), len(todo), len(plan) - len(todo), recs, time.monotonic() - t0,
                         sum(u.repeated for u in steps), list(self.judged_bad), self.repeats)

    def _register_leftovers(self) -> list[str]:
        """After a fault: the export of a drop already triggered, if it arrives and fits."""
        out = []
        try:
            self.rig.camera.settle(10.0)
            while self._inflight:
                u, t = self._inflight.pop(0)
                # a short grace: an export that arrives later is stale on resume (that drop is redone)
                rid = self._await(u, t, timeout_s=min(self.rig.config.camera.settle_s + 1.0,
                                                      self.rig.config.camera.export_timeout_s))
                if rid:
                    out.append(rid)
        except Exception:
            pass
        return out

    def _note_ignored(self, header, reason: str) -> None:
        msg = f"{header.name}: not registered ({reason}); left in place"
        self.ignored_exports.append(msg)
        self.log(msg)
        try:
            self.session.journal_append({"event": "export_ignored", "export": header.name, "reason": reason})
        except Exception:
            pass

    def _armed(self, u: Unit):
        cam = self.rig.config.camera
        frames = self.rig.camera_frames if u.kind == "drop" else None
        return capture.Armed(cam.width, cam.height, cam.fps, frames)

    def _await(self, u: Unit, t_trigger: float, timeout_s: float | None = None) -> str | None:
        cam = self.rig.config.camera
        return capture.await_export(self.session, self.rig.export_folder, self._armed(u), t_trigger, u.meta,
                                    settle_s=cam.settle_s, timeout_s=cam.export_timeout_s if timeout_s is None
                                    else timeout_s, on_ignored=self._note_ignored, ignored=self._ignored,
                                    known=self._known)

    def _leds(self, settings: dict) -> None:
        if settings != self._led_state:
            self.rig.leds.configure(settings)
            self._led_state = settings

    def _unit(self, u: Unit) -> str | None:
        if u.kind == "prompt":
            self.rig.leds.all_off()
            self._led_state = None
            self.confirm(u.params["message"])
            if "stage" in u.params:
                self.rig.stage.set(*u.params["stage"]).wait()
            return None
        if u.kind == "prime":
            self.rig.leds.disarm()
            self.rig.dispenser.prime(u.params["volume_ul"], u.params["rate_ul_s"])
            return None
        if u.kind == "light":
            settings = {name: {"enabled": bool(u.params["lights"].get(name))} for name in self.rig.leds.leds}
            self._leds(settings)
            t = time.time()
            self._inflight.append((u, t))
            self.rig.leds.arm()
            self.rig.camera.trigger(u.params["lights"], operator=self.confirm).wait()
            rid = self._wait_export(u, t)
            self.rig.leds.disarm()
            return rid
        # a drop
        self._leds(u.params["leds"])
        self._flush_inflight()
        t = time.time()
        self._inflight.append((u, t))
        self.rig.leds.arm()
        cfg = self.rig.config.dispenser.drop
        pushed = self.rig.dispenser.dispense_drop(cfg.step_ul, cfg.rate_ul_s, cfg.max_ul)
        # what every device said at this drop goes with its recording
        u.meta = {**u.meta, "pushed_ul": pushed, "devices": self.rig.read()}
        rid = self._wait_export(u, t) if u.params.get("wait_export", True) else None
        if u.params.get("pause_s"):
            time.sleep(u.params["pause_s"])
        return rid

    def _flush_inflight(self) -> None:
        """Register (and judge) the exports of earlier drops that did not wait for theirs (wait_export: false)."""
        while self._inflight:
            u, t = self._inflight[0]
            rid = self._wait_export(u, t)
            if u.kind == "drop":
                self._judge_drop(u, rid)

    def _judge_drop(self, u: Unit, rid: str) -> "drop_judge.Verdict | None":
        """Judge a registered drop, log its line, store the verdict with it; None when judging is
        off or the recording cannot be judged (said in the log, the run goes on)."""
        if not self.judge:
            return None
        try:
            v = drop_judge.judge_recording(self.session, rid)
        except LabkitError as exc:
            self.log(f"{rid} {u.id}: not judged ({' '.join(str(exc).split())})")
            return None
        drop_judge.store_verdict(self.session, rid, v)
        if not v.ok:
            self.judged_bad.append(rid)
        self.log(v.line(f"{rid} {u.id}"))
        return v

    def _attempt(self, u: Unit, attempt: int, bad_rid: str, reason: str | None = None,
                 resumed: bool = False) -> Unit:
        """Drop `u` recorded again as attempt `attempt` (1 = the first repeat) after recording
        `bad_rid` was judged bad (`reason`; None on resume, where it is on that recording); the
        repeat is journaled (`drop_repeat`, `resumed` when an earlier run recorded `bad_rid`)."""
        again = Unit(u.id, "drop", dict(u.params),
                     {**{k: x for k, x in u.meta.items() if k not in ("pushed_ul", "devices", "attempt", "repeat_of")},
                      "attempt": attempt, "repeat_of": bad_rid}, setup=u.setup)
        entry = {"event": "drop_repeat", "unit": u.id, "attempt": attempt, "judged_bad": bad_rid}
        if reason is not None:
            entry["reason"] = reason
        if resumed:
            entry["resumed"] = True
        if self._plunger() is not None:
            entry["plunger"] = {**self._plunger(), "pending_mm": self._pending_mm(again)}
        self.session.journal_append(entry)
        return again

    def _judge_and_repeat(self, u: Unit, rid: str, attempt: int = 0) -> list[str]:
        """Judge drop `u`'s recording `rid` (its attempt `attempt`, 0 = the first recording); while
        it is bad and the block's repeat_bad allows, record the drop again (same unit id, metadata
        attempt and repeat_of). Returns the repeats' recording ids."""
        out: list[str] = []
        most = int(u.params.get("repeat_bad", 0))
        while True:
            v = self._judge_drop(u, rid)
            if v is None or v.ok or attempt >= most:
                return out
            attempt += 1
            self.log(f"{u.id}: repeating the drop ({attempt} of at most {most}), {rid} judged bad: {v.reason}")
            rid = self._unit(self._attempt(u, attempt, rid, v.reason))
            out.append(rid)
            self.repeats += 1

    def _wait_export(self, u: Unit, t_trigger: float) -> str:
        cam = self.rig.config.camera
        rid = self._await(u, t_trigger)
        if self._inflight and self._inflight[0][0] is u:
            self._inflight.pop(0)
        if self.rig.camera.errors:
            raise LabkitError(f"camera failed: {self.rig.camera.errors[-1]}")
        if not rid:
            raise LabkitError(f"{u.id}: no export fitting the armed camera ({cam.width}x{cam.height} px, "
                              f"{cam.fps:g} fps) arrived in {self.rig.export_folder} within {cam.export_timeout_s} s "
                              "after the trigger (camera not triggered? export not downloaded?)")
        return rid
