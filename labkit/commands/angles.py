"""`labkit angles`: contact angles of sessile drops in an image, an image folder, a TIFF stack or an export."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from ..calib.substrate import KINDS
from ._common import console, err_console, fmt, plain, print_json, progress_bar

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")
METHOD_CHOICES = ("tangent", "circle", "ellipse", "young-laplace", "all")


def _single_page(p: Path) -> bool:
    """True for an image file that is one picture (a TIFF with one page), not a stack."""
    if p.suffix.lower() not in (".tif", ".tiff"):
        return True
    import tifffile

    try:
        with tifffile.TiffFile(p) as tif:
            return len(tif.pages) <= 1
    except Exception:  # noqa: BLE001 - unreadable as TIFF: the decoder names the fault
        return True


def _frames(target: Path, fps, mm_per_px):
    """(frames: a sequence of arrays, frame rate or None, what the target is)."""
    from ..errors import RecordingError
    from ..io import imagefile, recording

    if target.is_file() and target.suffix.lower() in IMAGE_SUFFIXES and _single_page(target):
        return [imagefile.decode(target)], None, "image"
    try:
        rec = recording.open(target, fps=fps, mm_per_px=mm_per_px)
    except RecordingError as exc:
        if fps is not None:
            raise
        try:  # angles need no frame rate: open a recording that wants one anyway, and report no times
            rec = recording.open(target, fps=1.0, mm_per_px=mm_per_px)
            return rec, None, rec.format
        except RecordingError:
            raise exc from None
    return rec, rec.fps, rec.format


def _selection(spec: str | None, n: int) -> list[int]:
    from ..errors import LabkitError

    if not spec:
        return list(range(n))
    try:
        parts = [int(x) if x.strip() else None for x in spec.split(":")]
        if len(parts) == 1:
            i = parts[0] + n if parts[0] < 0 else parts[0]
            if not 0 <= i < n:
                raise LabkitError(f"--frames {spec}: frame out of range for {n} frame(s)")
            return [i]
        if len(parts) > 3 or (len(parts) == 3 and parts[2] == 0):
            raise ValueError
        return list(range(n))[slice(*parts)]
    except (ValueError, TypeError):
        raise LabkitError(f"--frames {spec!r}: expected FRAME or START:STOP[:STEP]") from None


def angles_table(d: dict) -> Table:
    """The measurement (as `labkit angles --json` prints it) as a table: one row per frame and method."""
    line = d["baseline"]
    t = Table(title=plain(d["source"]),
              caption=plain(f"baseline: {line['kind']}, row {line['intercept']:.2f} + {line['slope']:.5f} col, "
                            f"tilt {line['tilt_deg']:.2f} deg, confidence {line['confidence']:.2f}"))
    for c in ("frame", "method", "left (deg)", "right (deg)", "fit rms (px)", "notes"):
        t.add_column(c, justify="right" if "(" in c or c == "frame" else "left", no_wrap=c != "notes")
    for fr in d["frames"]:
        if fr.get("error"):
            t.add_row(str(fr["frame"]), "", "", "", "", plain(fr["error"]))
            continue
        for m, r in fr["methods"].items():
            if m == "tangent":
                px, radii = r["window_px"], r["window_radii"]
                note = (f"window {fmt(px[0], '.1f')} px ({fmt(radii[0], '.2f')} R)" if px[0] == px[1] else
                        f"window {fmt(px[0], '.1f')}/{fmt(px[1], '.1f')} px ({fmt(radii[0], '.2f')}/"
                        f"{fmt(radii[1], '.2f')} R)")
            elif m == "young-laplace":
                note = f"Bond {fmt(r.get('bond'), '.3f')}, apex radius {fmt(r.get('apex_radius_px'), '.1f')} px"
            elif m == "circle":
                note = f"radius {fmt(r.get('radius_px'), '.1f')} px"
            else:
                note = f"axes {fmt(r.get('a_px'), '.1f')} x {fmt(r.get('b_px'), '.1f')} px"
            if r.get("error"):
                note = r["error"]
            t.add_row(str(fr["frame"]), m, fmt(r["left_deg"], ".2f"), fmt(r["right_deg"], ".2f"),
                      fmt(r["rms_px"], ".3f"), plain(note))
    return t


@click.command("angles")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--method", "methods", type=click.Choice(METHOD_CHOICES), multiple=True,
              help="Method (repeatable): tangent, circle, ellipse, young-laplace or all (default: all).")
@click.option("--window", "window_radii", type=float, default=None,
              help="Tangent window: arc length from each contact point in drop radii (default 0.35).")
@click.option("--window-px", type=float, default=None, help="Tangent window in px (instead of --window).")
@click.option("--exclude-px", type=float, default=None,
              help="Leave out profile points lower than this above the baseline, px (default: 2.5 x the "
              "measured edge blur, at least 1.5).")
@click.option("--substrate-kind", type=click.Choice(KINDS), default="auto",
              help="dark band, grey edge or mirror (default: detected).")
@click.option("--line-row", type=float, default=None, help="Baseline row in px (horizontal), instead of detecting it.")
@click.option("--frames", "frame_spec", default=None, help="Which frames: FRAME or START:STOP[:STEP] (default: all).")
@click.option("--fps", type=float, default=None, help="Frame rate of an image folder or TIFF stack.")
@click.option("--mm-per-px", type=float, default=None, help="Pixel scale (reported; angles need none).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
def angles_cmd(target, methods, window_radii, window_px, exclude_px, substrate_kind, line_row, frame_spec, fps,
               mm_per_px, as_json):
    """Contact angles of the sessile drop in an IMAGE, or in each frame of a FOLDER or EXPORT.

    The baseline is the substrate line (dark band, grey edge or mirror, and its tilt); each method
    gives a left and a right angle in degrees, inside the liquid. Methods and their assumptions:
    tangent (local polynomial near each contact point: a smooth profile), circle (spherical cap:
    negligible gravity), ellipse (symmetric drop) and young-laplace (axisymmetric static drop, any
    Bond number). A frame that cannot be measured is named with the reason; if none can, the
    command fails."""
    from ..calib import angles as A
    from ..errors import CalibrationError, LabkitError

    if window_px is not None and window_radii is not None:
        raise LabkitError("give --window (drop radii) or --window-px, not both")
    for name, v in (("--window", window_radii), ("--window-px", window_px), ("--exclude-px", exclude_px)):
        if v is not None and not v > 0 and not (name == "--exclude-px" and v == 0):
            raise LabkitError(f"{name} must be positive, got {v}")
    names = A.method_names(list(methods) or "all")
    frames, rate, what = _frames(target, fps, mm_per_px)
    idx = _selection(frame_spec, len(frames))
    if not idx:
        raise LabkitError(f"--frames {frame_spec}: no frame selected of {len(frames)}")
    # the baseline from the recording's first frame (before the drop, as a rule) and up to 24 of those measured
    some = [i for i in idx[:: max(1, len(idx) // 24)][:24] if i != 0]
    line = A.find_baseline([frames[0]] + [frames[i] for i in some], kind=substrate_kind, line_row=line_row)
    win = A.DEFAULT_WINDOW_RADII if window_radii is None else window_radii
    out = []
    bar = progress_bar() if len(idx) > 1 and not as_json else None
    task = bar.add_task("contact angles", total=len(idx)) if bar else None
    if bar:
        bar.start()
    try:
        for i in idx:
            row = {"frame": i}
            if rate:
                row["time_s"] = i / rate
            try:
                row.update(A.measure_angles(frames[i], line, names, window_radii=win, window_px=window_px,
                                            exclude_px=exclude_px))
            except CalibrationError as e:
                row["error"] = str(e)
            out.append(row)
            if bar:
                bar.advance(task)
    finally:
        if bar:
            bar.stop()
    d = {"source": str(target), "format": what, "frames_measured": sum(1 for r in out if "error" not in r),
         "baseline": line.to_dict(), "methods": list(names),
         "assumptions": {m: A.ASSUMPTIONS[m] for m in names},
         "settings": {"window_radii": None if window_px is not None else win, "window_px": window_px,
                      "exclude_px": exclude_px, "mm_per_px": mm_per_px, "fps": rate},
         "units": {"angles": "deg, inside the liquid", "lengths": "px", "contact_px": "(col, row) image px"},
         "frames": out}
    if as_json:
        print_json(d)
    else:
        console.print(angles_table(d))
        if line.note:
            console.print(plain(f"baseline: {line.note}"), soft_wrap=True)
    bad = [r for r in out if "error" in r]
    if bad and len(bad) == len(out):
        raise CalibrationError(f"no frame measured: {bad[0]['error']}" if len(out) == 1 else
                               f"none of {len(out)} frame(s) measured (first: frame {bad[0]['frame']}: "
                               f"{bad[0]['error']})")
    if bad and not as_json:
        err_console.print(plain(f"{len(bad)} of {len(out)} frame(s) not measured"), highlight=False)
