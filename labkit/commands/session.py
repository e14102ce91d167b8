"""`labkit session new|ingest|watch|list`: session files and the exports registered in them."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ._common import console, plain, print_json, progress_bar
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
    """Register every complete export in FOLDER, or FOLDER itself if it holds numbered image frames (idempotent).

    An image folder (TIFF/PNG/JPEG/BMP frames numbered in their names, no Photron header) needs its
    frame rate (--fps) the first time; it and --mm-per-px are kept in the folder's labkit_images.json.
    A folder with neither exports nor frames is refused.
    """
    from .. import capture
    from ..analysis.session_ops import prepare_image_folder
    from ..errors import LabkitError
    from ..io import images
    from ..io.session import Session

    s = Session(session_path)
    if images.is_image_folder(folder):
        prepare_image_folder(folder, fps, mm_per_px)
        rid, new = s.add_recording(folder, _defaults(substrate, alpha), copy_frames=copy_frames, take_pending=True)
        console.print(f"{'added' if new else 'already registered'} {rid} <- {plain(folder)} (image folder)")
        return
    if not Path(folder).is_dir():
        raise LabkitError(f"{folder}: export folder not found")
    if not capture.find_headers(folder):
        raise LabkitError(f"{folder}: holds no Photron export (.cih/.cihx) and no numbered TIFF/PNG/JPEG/BMP frames")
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

    recs = Session(session_path).recordings()
    if as_json:
        print_json(recs)
        return
    t = Table(title=plain(session_path))
    for col in ("id", "export", "frames", "size", "fps", "substrate", "alpha", "drop", "step"):
        t.add_column(col)
    for r in recs:
        h = r["header"]
        t.add_row(*map(plain, (r["id"], Path(r["header_path"]).name, h["frames"], f"{h['width']}x{h['height']}",
                               f"{h['fps']:g}", r["substrate"], f"{r['alpha_deg']:g}", r["drop_index"],
                               r["protocol_step"])))
    console.print(t)
