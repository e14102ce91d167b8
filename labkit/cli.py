"""labkit's command line: the root click group and the console entry point `main`.

The commands live in `labkit.commands.<area>`, one line each below registers them. A LabkitError
is printed as one clear line (no traceback) and the command exits with status 1. Ctrl-C prints
"aborted" and exits with status 130; once it is being handled, further Ctrl-Cs are ignored (a
second one must not turn the shutdown into a traceback). An OSError that escaped a command (a file
system refusal no check foresaw) is printed as one line naming the file, not as a traceback.
"""

from __future__ import annotations

import signal
import sys

import click

from . import __version__
from .commands import (angles, calib_admin, calibrate, demo, evaluate, inspect, measure, reconstruct, report, reprocess,
                       rig, session, synth, train)
from .commands._common import console, err_console, plain, print_json, progress_bar
from .errors import LabkitError

__all__ = ["cli", "main", "console", "err_console", "progress_bar", "print_json"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="labkit")
def cli():
    """labkit: droplet-impact rig control, Photron I/O, calibration and 3D reconstruction."""


cli.add_command(inspect.inspect)
cli.add_command(session.session)
cli.add_command(synth.synth)
cli.add_command(train.train)
cli.add_command(train.train_turn)
cli.add_command(calibrate.calibrate)
cli.add_command(measure.measure_cmd)
cli.add_command(angles.angles_cmd)
cli.add_command(reconstruct.reconstruct_cmd)
cli.add_command(evaluate.evaluate_cmd)
cli.add_command(demo.demo_cmd)
cli.add_command(report.report_cmd)
cli.add_command(reprocess.reprocess_cmd)
cli.add_command(rig.rig)
cli.add_command(rig.run_cmd)
cli.add_command(calib_admin.calibrations)


def _aborted():
    """Ctrl-C: ignore any further SIGINT first (also during interpreter shutdown), then say so."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.stderr.write("aborted\n")
    sys.stderr.flush()
    sys.exit(130)


def _os_error(exc: OSError) -> str:
    where = exc.filename if exc.filename is not None else ""
    shown = str(where) if len(str(where)) <= 80 else f"{str(where)[:40]}...{str(where)[-20:]}"
    return f"{shown}: {exc.strerror or exc}" if shown else str(exc.strerror or exc)


def main(argv=None):
    """Console entry point: run the CLI, turning LabkitErrors into one-line messages."""
    try:
        try:
            cli.main(args=argv, standalone_mode=False)
        except (click.exceptions.Abort, KeyboardInterrupt):
            _aborted()
        except click.ClickException as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except LabkitError as exc:
            err_console.print(f"[red]error:[/] {plain(exc)}", highlight=False, soft_wrap=True)
            sys.exit(1)
        except OSError as exc:
            err_console.print(f"[red]error:[/] {plain(_os_error(exc))}", highlight=False, soft_wrap=True)
            sys.exit(1)
    except KeyboardInterrupt:  # a second Ctrl-C while the first (or an error) was being reported
        _aborted()
    # as the program (not called from Python with `argv`): the command is done, a Ctrl-C it handled
    # itself (`session watch`'s stop) included, so a further Ctrl-C during interpreter shutdown must
    # not kill the process by the signal (SIG_IGN is inherited by children: never set in-process)
    if argv is None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


if __name__ == "__main__":
    main()
