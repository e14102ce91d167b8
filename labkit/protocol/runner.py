"""Run a protocol on a rig: plan -> units -> journal, resume, safe stop.

A protocol expands into units (one prompt, one prime, one calibration recording, one drop),
each with a stable id such as `steps[4].campaign.PDMS.alpha45.rep1.drop2`. The session's
journal records every unit done; `resume=True` skips them, so an interrupted campaign continues
at the first incomplete unit without repeating a completed drop. A drop whose export arrived but
whose journal entry did not (a fault at the wrong moment) is recognised by the unit id in its
metadata and counts as done.

Any fault or Ctrl-C: motion stopped, LEDs off, complete exports registered, the fault journaled,
then a clear DeviceError/LabkitError for the CLI.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

from .. import capture
from ..errors import LabkitError, SafetyLimitError
from ..hardware.rig import Rig
from ..io.session import Session
from .schema import MAX_UNITS, Protocol


@dataclass
class Unit:
    id: str
    kind: str  # prompt | prime | light | drop
    params: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)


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
                                                "wait_export": s.wait_export},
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
                                                            "wait_export": True},
                                              {"substrate": sub, "alpha_deg": alpha, "drop_index": n,
                                               "repetition": rep, "protocol_step": uid}))
                            n += 1
    return units


@dataclass
class RunReport:
    units: int
    done: int
    skipped: int
    recordings: list
    seconds: float


class Runner:
    """Executes a protocol's units on a rig, journaling into a session."""

    def __init__(self, protocol: Protocol, rig: Rig, session: Session, resume: bool = False,
                 confirm: Callable[[str], None] | None = None, log: Callable[[str], None] = print,
                 progress: Callable[[int, int, str], None] | None = None):
        self.protocol, self.rig, self.session = protocol, rig, session
        self.resume = resume
        self.confirm = confirm or (lambda msg: input(f"{msg}  [Enter to continue] "))
        self.log = log
        self.progress = progress
        self.units = expand(protocol)
        self._led_state: dict | None = None

    # ------------------------------------------------------------ planning
    def done_units(self) -> set[str]:
        done = {e["unit"] for e in self.session.journal() if e.get("event") == "unit_done"}
        for r in self.session.recordings():  # exports registered without their journal entry
            uid = r.get("protocol_step")
            if uid:
                done.add(uid)
        return done

    def check_limits(self) -> None:
        """Refuse the protocol before anything runs if a setting exceeds a rig limit."""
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
        drops = sum(u.kind == "drop" for u in self.units)
        sy = self.rig.config.dispenser.syringe
        cap_ul = sy.travel_mm * 3.14159265 * sy.inner_diameter_mm ** 2 / 4
        need = drops * 5.0 + sum(u.params.get("volume_ul", 0.0) for u in self.units if u.kind == "prime")
        if need > cap_ul:
            raise SafetyLimitError(f"the protocol needs about {need:.0f} uL ({drops} drops of ~5 uL) but the syringe "
                                   f"holds {cap_ul:.0f} uL; split it or add refill prompts")

    def plan(self) -> list[tuple[Unit, bool]]:
        done = self.done_units() if self.resume else set()
        return [(u, u.id in done) for u in self.units]

    # ------------------------------------------------------------ running
    def run(self) -> RunReport:
        t0 = time.monotonic()
        self.check_limits()
        prior = [e for e in self.session.journal() if e.get("event") == "run_start"
                 and e.get("protocol") == self.protocol.name]
        if prior and not self.resume:
            raise LabkitError(f"{self.session.path}: protocol {self.protocol.name!r} already ran in this session; "
                              "use --resume to continue it, or a new session")
        plan = self.plan()
        todo = [u for u, done in plan if not done]
        self.session.journal_append({"event": "run_start", "protocol": self.protocol.name, "units": len(plan),
                                     "todo": len(todo), "resume": self.resume})
        recs: list[str] = []
        current = None
        try:
            if todo:
                self.rig.connect()
            for k, u in enumerate(todo):
                current = u
                if self.progress:
                    self.progress(len(plan) - len(todo) + k, len(plan), u.id)
                rid = self._unit(u)
                if rid:
                    recs.append(rid)
                self.session.journal_append({"event": "unit_done", "unit": u.id, "recording": rid})
            if self.progress:
                self.progress(len(plan), len(plan), "done")
        except BaseException as exc:
            problems = self.rig.safe_stop()
            rescued = self._register_leftovers()
            what = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"fault: {exc}"
            self.session.journal_append({"event": "fault", "unit": current.id if current else None,
                                         "message": what, "stop_problems": problems, "registered_after": rescued})
            msg = (f"run stopped at {current.id if current else 'start'}: {what}. Motion stopped, LEDs off"
                   + (f" ({'; '.join(problems)})" if problems else "")
                   + f"; {len(rescued)} complete export(s) registered. Resume with --resume.")
            raise LabkitError(msg) from (None if isinstance(exc, KeyboardInterrupt) else exc)
        finally:
            try:
                if self.rig.connected:
                    self.rig.leds.all_off()
            except Exception:
                pass
        self.session.journal_append({"event": "run_end", "protocol": self.protocol.name})
        return RunReport(len(plan), len(todo), len(plan) - len(todo), recs, time.monotonic() - t0)

    def _register_leftovers(self) -> list[str]:
        try:
            self.rig.simulation and self.rig.simulation.camera.wait(10.0)
            rep = capture.ingest(self.session, self.rig.export_folder)
            return rep.added
        except Exception:
            return []

    def _leds(self, settings: dict) -> None:
        if settings != self._led_state:
            self.rig.leds.configure(settings)
            self._led_state = settings

    def _unit(self, u: Unit) -> str | None:
        if u.kind == "prompt":
            self.rig.leds.all_off()
            self._led_state = None
            self.confirm(u.params["message"])
            if "stage" in u.params and self.rig.simulation is not None:
                self.rig.simulation.stage(*u.params["stage"])
            return None
        if u.kind == "prime":
            self.rig.leds.disarm()
            self.rig.dispenser.prime(u.params["volume_ul"], u.params["rate_ul_s"])
            return None
        if u.kind == "light":
            settings = {name: {"enabled": bool(u.params["lights"].get(name))} for name in self.rig.leds.leds}
            self._leds(settings)
            self.session.expect(u.meta)
            self.rig.leds.arm()
            if self.rig.simulation is not None:
                self.rig.simulation.record_lights(self.rig.simulation.lights(self.rig.simulation.channels))
            else:
                self.confirm(f"Record a calibration clip with {u.meta['light']} light(s) on the card")
            rid = self._wait_export(u)
            self.rig.leds.disarm()
            return rid
        # a drop
        self._leds(u.params["leds"])
        self.session.expect(u.meta)
        self.rig.leds.arm()
        cfg = self.rig.config.dispenser.drop
        self.rig.dispenser.dispense_drop(cfg.step_ul, cfg.rate_ul_s, cfg.max_ul)
        rid = self._wait_export(u) if u.params.get("wait_export", True) else None
        if u.params.get("pause_s"):
            time.sleep(u.params["pause_s"])
        return rid

    def _wait_export(self, u: Unit) -> str:
        cam = self.rig.config.camera
        ids = capture.watch(self.session, self.rig.export_folder, poll_s=0.05, settle_s=cam.settle_s,
                            timeout_s=cam.export_timeout_s, max_exports=1)
        if self.rig.simulation is not None and self.rig.simulation.camera.errors:
            raise LabkitError(f"simulated camera failed: {self.rig.simulation.camera.errors[-1]}")
        if not ids:
            raise LabkitError(f"{u.id}: no export arrived in {self.rig.export_folder} within "
                              f"{cam.export_timeout_s} s (camera not triggered? export not downloaded?)")
        return ids[0]
