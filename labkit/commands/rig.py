"""`labkit rig check|home|unlock` and `labkit run`: the rig file's devices, and protocols run on them."""

from __future__ import annotations

import json
from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain, print_json, progress_bar


@click.group()
def rig():
    """Rig files: check that every device answers; home or unlock the dispenser."""


@rig.command("check")
@click.argument("rig_file", type=click.Path(path_type=Path))
@click.option("--simulate", is_flag=True, help="Use the simulated devices whatever the file says.")
@click.option("--json", "as_json", is_flag=True)
def rig_check(rig_file, simulate, as_json):
    """Connect to every device of RIG_FILE and print, per device, what it is and what it reports.

    Every device is tried even when another fails; the command then exits with status 1 naming
    the devices that did not answer (after printing what the others said)."""
    from ..config import load_rig
    from ..errors import DeviceError
    from ..hardware.rig import open_rig

    r = open_rig(load_rig(rig_file, simulate))
    try:
        info = r.check()
    finally:
        r.safe_stop()
        r.close()
    if as_json:
        print_json(info)
    else:
        for dev, fields in info.items():
            t = Table(title=plain(f"{dev}: {'ok' if fields.get('ok') else 'FAILED'}"), show_header=False)
            for k, v in fields.items():
                t.add_row(plain(k), plain(json.dumps(v) if isinstance(v, dict) else v))
            console.print(t)
    failed = {dev: fields.get("error", "") for dev, fields in info.items() if not fields.get("ok")}
    if failed:
        raise DeviceError(f"{rig_file}: " + "; ".join(f"{dev} failed: {err}" for dev, err in failed.items()))


@rig.command("home")
@click.argument("rig_file", type=click.Path(path_type=Path))
@click.option("--simulate", is_flag=True, help="Use the simulated devices whatever the file says.")
@click.option("--yes", is_flag=True, help="Do not ask before the plunger moves.")
def rig_home(rig_file, simulate, yes):
    """Run the dispenser's homing cycle ($H on GRBL with $22=1), e.g. after an alarm or a reset.

    The plunger moves to its limit switch and backs off by the pull-off distance ($27); the
    LEDs stay off. On any fault motion is stopped and the LEDs are switched off.
    """
    from ..config import load_rig
    from ..errors import LabkitError
    from ..hardware.devices import Homing
    from ..hardware.rig import open_rig
    from ..protocol.runner import _ask_operator

    r = open_rig(load_rig(rig_file, simulate))
    try:
        d = r.dispenser
        if not isinstance(d, Homing):
            raise LabkitError(f"{rig_file}: the {r.config.dispenser.backend} dispenser has no homing cycle; "
                              "set its plunger position by hand")
        r.connect()
        if not yes:
            _ask_operator("The plunger will move to its limit switch: is the syringe free to move?")
        was = "needs homing" if d.needs_homing else d.state
        st = d.home()
        console.print(f"dispenser homed ({plain(was)} -> {plain(st.state)}), plunger at MPos "
                      f"{st.z_mm:.3f} mm", soft_wrap=True)
    finally:
        rep = r.safe_stop()
        r.close()
        for p in rep.problems:
            console.print(f"[yellow]{plain(p)}[/]", soft_wrap=True)


@rig.command("unlock")
@click.argument("rig_file", type=click.Path(path_type=Path))
@click.option("--simulate", is_flag=True, help="Use the simulated devices whatever the file says.")
@click.option("--yes", is_flag=True, help="Do not ask before unlocking.")
def rig_unlock(rig_file, simulate, yes):
    """Leave the dispenser's alarm lock without homing ($X on GRBL), e.g. when homing is impossible.

    Nothing moves, but GRBL's machine position is then taken on trust: the plunger may not be
    where the controller thinks (prefer `labkit rig home`). Asks first; without a terminal it
    needs --yes. The LEDs stay off.
    """
    import sys

    from ..config import load_rig
    from ..errors import LabkitError
    from ..hardware.devices import Homing
    from ..hardware.rig import open_rig

    question = ("Unlock the dispenser without homing ($X)? Its position is then taken on trust and may be "
                "wrong after an alarm.")
    interactive = sys.stdin is not None and not sys.stdin.closed and sys.stdin.isatty()
    if not yes and not interactive:  # refused before any device is touched
        raise LabkitError(f"labkit rig unlock asks before it sends $X ({question}) but stdin is not a terminal; "
                          "pass --yes to unlock without asking")
    cfg = load_rig(rig_file, simulate)
    r = open_rig(cfg)
    try:
        d = r.dispenser
        if not isinstance(d, Homing):
            raise LabkitError(f"{rig_file}: the {cfg.dispenser.backend} dispenser has no alarm lock to unlock")
        r.connect()
        if not d.needs_homing:
            console.print(f"dispenser not locked (state {plain(d.state)}); nothing sent", soft_wrap=True)
            return
        if not yes and not click.confirm(question, default=False):
            console.print("not unlocked", soft_wrap=True)
            return
        st = d.unlock()
        console.print(f"dispenser unlocked without homing (Alarm -> {plain(st.state)}), plunger at MPos "
                      f"{st.z_mm:.3f} mm, taken on trust", soft_wrap=True)
    finally:
        rep = r.safe_stop()
        r.close()
        for p in rep.problems:
            console.print(f"[yellow]{plain(p)}[/]", soft_wrap=True)


@click.command("run")
@click.argument("protocol_file", type=click.Path(path_type=Path))
@click.option("--rig", "rig_file", type=click.Path(path_type=Path), required=True, help="Rig YAML.")
@click.option("--session", "session_path", type=click.Path(path_type=Path), help="Session file (default: "
              "<protocol name>.h5 in the rig's camera export folder).")
@click.option("--simulate", is_flag=True, help="Run on the simulated rig.")
@click.option("--dry-run", is_flag=True, help="Validate and print the plan; touch no device.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run at its first incomplete unit.")
@click.option("--refilled", is_flag=True, help="With --resume: the syringe was refilled since (the plunger is at "
              "its full mark); count its travel from now, not from the session's record.")
@click.option("--yes", is_flag=True, help="Confirm operator prompts automatically (simulation, CI); without "
              "a terminal a protocol with prompts is refused unless given.")
def run_cmd(protocol_file, rig_file, session_path, simulate, dry_run, resume, refilled, yes):
    """Run PROTOCOL_FILE on the rig: drops, LED triggers, exports registered in the session.

    Without a terminal (stdin closed or redirected) and without --yes, a protocol that would ask
    the operator anything is refused before any device is touched. --resume asks again the set-up
    prompt of the block it resumes in and counts the syringe from the plunger position the session
    recorded (--refilled: from the plunger's position now, a full syringe)."""
    from ..analysis.session_ops import scale_with_source
    from ..config import load_rig
    from ..errors import CalibrationError
    from ..hardware.rig import open_rig
    from ..io.session import Session
    from ..protocol.plan import NoSession, default_session_path, plan, session_rig_yaml
    from ..protocol.runner import Runner, stdin_is_terminal
    from ..protocol.schema import load_protocol

    proto = load_protocol(protocol_file)
    cfg = load_rig(rig_file, simulate)
    r = open_rig(cfg)
    from ..errors import ConfigError
    from ..fileutil import check_output_path

    folder = Path(r.export_folder)
    if folder.exists() and not folder.is_dir():
        r.close()
        raise ConfigError(f"{rig_file}: camera.export_folder {folder} is not a folder (a file or device); "
                          "give the folder the camera software writes its exports into")
    session_path = session_path or default_session_path(proto, r)

    if not Path(session_path).is_file():  # an existing session is appended to; a new one is made atomically
        check_output_path(session_path, "session file")
    if dry_run:
        units = plan(proto, r)
        t = Table(title=f"plan of {plain(repr(proto.name))} ({len(units)} units)")
        for col in ("unit", "kind", "substrate", "alpha"):
            t.add_column(col)
        for u in units:
            t.add_row(*map(plain, (u.id, u.kind, u.meta.get("substrate", ""), u.meta.get("alpha_deg", ""))))
        console.print(t)
        console.print("dry run: limits checked, no device touched")
        r.close()
        return
    if not yes and not stdin_is_terminal():
        # every operator question must be answerable before anything is sent to a device (or a
        # session made): a run that would stop at a prompt halfway is refused now
        try:
            known = Session(session_path) if resume and Path(session_path).is_file() else NoSession()
            Runner(proto, r, known, resume=resume).check_answerable()
        except BaseException:
            r.close()
            raise
    s = Session.create(session_path, name=proto.name, rig_yaml=session_rig_yaml(cfg), exist_ok=True)
    with progress_bar() as bar:
        task = bar.add_task("units", total=None)
        runner = Runner(proto, r, s, resume=resume, refilled=refilled,
                        confirm=(lambda m: bar.console.print(f"[bold]operator:[/] {plain(m)} (auto-confirmed)")) if yes
                        else None,
                        log=lambda m: bar.console.print(plain(m)),
                        progress=lambda k, n, uid: bar.update(task, completed=k, total=n, description=plain(uid[-40:])))
        try:
            rep = runner.run()
        finally:
            r.close()
    again = f" ({rep.repeats} of them drops recorded again after a bad one)" if rep.repeats else ""
    console.print(f"{rep.done} unit(s) run, {rep.skipped} already done; {len(rep.recordings)} export(s) registered"
                  f"{again} in {plain(s.path)} ({rep.seconds:.1f} s)", soft_wrap=True)
    try:
        scale, source = scale_with_source(s)
        console.print(f"pixel scale: {scale:g} mm/px ({plain(source)})", soft_wrap=True)
    except CalibrationError as exc:
        console.print(f"[yellow]pixel scale: none yet[/] ({plain(exc)})", soft_wrap=True)
