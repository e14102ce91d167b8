"""`labkit session new|ingest|watch|list`: session files and the exports registered in them."""

from __future__ import annotations

from pathlib import Path

import click

from ._common import console, new_table, plain, print_json, print_table, progress_bar
from .params import FiniteRange


@click.group()
def session():
    """Create session files and register Photron exports in them."""


@session.command("new")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--name", help="Session name (default: the file name).")
@click.option("--rig", type=click.Path(exists=True, path_type=Path), help="Rig YAML to store in the session.")
def session_new(path: Path, name: str | None, rig: Path | None):
    """Create a new, empty session file (its folder must exist)."""
    from ..errors import SessionError
    from ..fileutil import check_output_path
    from ..io.session import Session

    check_output_path(path, "session file")
    if not path.parent.is_dir():
        raise SessionError(f"{path}: folder {path.parent} does not exist; create it first (mkdir -p {path.parent})")
    s = Session.create(path, name=name, rig_yaml=rig.read_text() if rig else "")
    console.print(f"created session [bold]{plain(s.path)}[/] (format_version {s.info['format_version']})")


def _defaults(substrate, alpha):
    d = {}
    if substrate:
        d["substrate"] = substrate
    if alpha is not None:
        d["alpha_deg"] = alpha
    return d


@session.command("ingest")
@click.argument("session_path", type=click.Path(path_type=Path))
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--substrate", help="Substrate name for exports without queued metadata.")
@click.option("--alpha", type=float, help="Orientation angle alpha in deg for such exports.")
@click.option("--copy-frames", is_flag=True, help="Also copy the frames into the session (external HDF5).")
@click.option("--fps", type=float, help="Frame rate of a folder of numbered image frames (stored beside them).")
@click.option("--mm-per-px", type=float, help="Pixel scale of such a folder, mm per pixel.")
def session_ingest(session_path, folder, substrate, alpha, copy_frames, fps, mm_per_px):
    """Register every complete recording in FOLDER (idempotent), or FOLDER itself when it is one
    recording: a folder of numbered image frames, a TIFF stack or a Photron header.

    Formats without a frame rate of their own (image folders: TIFF/PNG/JPEG/BMP frames numbered in
    their names; TIFF stacks without ImageJ's frame interval) need --fps the first time; it and
    --mm-per-px are kept beside the frames (labkit_images.json, NAME.tif.labkit.json). A folder
    holding no recording labkit reads is refused.
    """
    from .. import capture
    from ..analysis.session_ops import prepare_recording
    from ..errors import LabkitError
    from ..io import images
    from ..io.session import Session

    s = Session(session_path)
    if images.is_image_folder(folder) or (Path(folder).exists() and not Path(folder).is_dir()):
        rec = prepare_recording(folder, fps, mm_per_px)
        rid, new = s.add_recording(rec.header_path, _defaults(substrate, alpha), copy_frames=copy_frames,
                                   take_pending=True)
        console.print(f"{'added' if new else 'already registered'} {rid} <- {plain(folder)} ({rec.format})")
        return
    if not Path(folder).is_dir():
        raise LabkitError(f"{folder}: export folder not found")
    if not capture.find_headers(folder):
        raise LabkitError(f"{folder}: holds no recording labkit reads (Photron .cih/.cihx exports, TIFF stacks, "
                          "folders of numbered TIFF/PNG/JPEG/BMP frames)")
    from ..interrupts import deferred_interrupt

    # Ctrl-C is acted on between exports: one raised inside an h5py callback could be swallowed there
    with progress_bar() as bar, deferred_interrupt() as stop:
        task = bar.add_task("ingest", total=None)

        def progress(k, n):
            bar.update(task, completed=k, total=n)
            stop.check()

        rep = capture.ingest(s, folder, _defaults(substrate, alpha), copy_frames, progress=progress)
    console.print(f"added {len(rep.added)}, already registered {len(rep.known)}, incomplete {len(rep.incomplete)}")
    for name, why in rep.incomplete.items():
        console.print(f"  [yellow]skipped[/] {plain(name)}: {plain(why)}")
    if not rep.added and not rep.known:
        raise LabkitError(f"{folder}: none of its {len(rep.incomplete)} export(s) could be read")


@session.command("watch")
@click.argument("session_path", type=click.Path(path_type=Path))
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--poll", default=0.5, show_default=True, type=FiniteRange(0.01, 3600),
              help="Seconds between folder scans.")
@click.option("--settle", default=1.0, show_default=True, type=FiniteRange(0, 3600),
              help="Seconds an export must stay unchanged.")
@click.option("--timeout", type=FiniteRange(0, 10**7), help="Stop after this many seconds (default: run until Ctrl-C).")
@click.option("--count", type=click.IntRange(1), help="Stop after this many new exports.")
@click.option("--substrate", help="Substrate name for exports without queued metadata.")
@click.option("--alpha", type=float, help="Orientation angle alpha in deg for such exports.")
def session_watch(session_path, folder, poll, settle, timeout, count, substrate, alpha):
    """Watch an export folder and register each export once it is complete."""
    from .. import capture
    from ..io.session import Session

    s = Session(session_path)
    console.print(f"watching {plain(folder)} (Ctrl-C to stop)")
    try:
        ids = capture.watch(s, folder, _defaults(substrate, alpha), poll_s=poll, settle_s=settle,
                            timeout_s=timeout, max_exports=count,
                            on_added=lambda rid, h: console.print(f"registered {plain(rid)} <- {plain(h.name)}"))
    except KeyboardInterrupt:
        ids = []
        console.print("stopped")
    console.print(f"{len(ids)} new export(s) registered")


@session.command("list")
@click.argument("session_path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the recordings as JSON.")
def session_list(session_path, as_json):
    """List the recordings of a session."""
    from ..io.session import Session

    from ..analysis.runs import RUNS, runs_of, summarize_run

    s = Session(session_path)
    recs = s.recordings()
    for r in recs:  # each run with its completeness: frames stored of those requested
        r["runs"] = [{k: d[k] for k in ("run", "frames", "frames_expected", "frames_missing", "complete")}
                     for d in (summarize_run(s, f"{RUNS}/{r['id']}/{name}") for name in runs_of(s, r["id"]))]
    if as_json:
        print_json(recs)
        return
    rows = []
    for r in recs:
        h = r.get("header") or {}  # absent only in a damaged file: blanks (`session check` names it)
        runs = "\n".join(f"{d['run']}: " + ("complete" if d["complete"] else
                                            f"{d['frames']}/{d['frames_expected']} (incomplete)")
                         for d in r["runs"]) or "-"
        rows.append({"id": r["id"], "export": Path(r["header_path"]).name, "frames": h.get("frames", ""),
                     "size": f"{h['width']}x{h['height']}" if "width" in h and "height" in h else "",
                     "fps": f"{h['fps']:g}" if isinstance(h.get("fps"), (int, float)) else "", "substrate": r["substrate"],
                     "alpha": "" if r["alpha_deg"] is None else f"{r['alpha_deg']:g}",
                     "drop": "" if r["drop_index"] is None else r["drop_index"], "step": r["protocol_step"] or "",
                     "runs": runs if r["runs"] else ""})
    # the protocol's drop and step and the runs only where some recording has them; ids,
    # substrates and numbers are kept whole, the runs wrap between words (run names stay whole),
    # the export's file name and the step fold
    cols = [c for c in ("id", "export", "frames", "size", "fps", "substrate", "alpha", "drop", "step", "runs")
            if c not in ("drop", "step", "runs") or any(str(row[c]) for row in rows)]
    t = new_table(plain(session_path), cols, fold=("export", "step"), words=("runs",))
    for row in rows:
        t.add_row(*(plain(row[c]) if c != "runs" else plain(row[c] or "-") for c in cols))
    print_table(t)


@session.command("check")
@click.argument("session_path", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the problems as JSON.")
def session_check(session_path, as_json):
    """Validate a session file and name what is wrong (exit 1 on errors; warnings only: exit 0).

    Opening it also replays (or drops) a commit that a killed writer left, which is said here.
    """
    from ..analysis.session_check import check_session, summary_line
    from ..errors import SessionError
    from ..io import store
    from ..io.session import Session

    recovered = store.ensure_recovered(session_path)
    problems = check_session(Session(session_path))
    if as_json:
        print_json({"recovered": recovered, "problems": [p.__dict__ for p in problems]})
    else:
        if recovered:
            console.print(f"recovered: a commit a killed writer left was {recovered}")
        for p in problems:
            console.print(plain(str(p)), soft_wrap=True)
        console.print(f"{plain(session_path)}: {summary_line(problems)}", soft_wrap=True)
    if any(p.level == "error" for p in problems):
        raise SessionError(f"{session_path}: {summary_line(problems)}")


@session.command("compact")
@click.argument("session_path", type=click.Path(exists=True, dir_okay=False, path_type=Path))
def session_compact(session_path):
    """Rewrite a session file without its free space (atomically; waits for a writer to finish)."""
    from ..io.session import Session

    before, after = Session(session_path).compact()
    console.print(f"{plain(session_path)}: {before / 1e6:.2f} MB -> {after / 1e6:.2f} MB")
