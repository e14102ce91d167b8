"""labkit's command line: thin click commands, each a call into the library.

A LabkitError is printed as one clear line (no traceback) and the command exits with status 1.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from . import __version__
from .errors import LabkitError

console = Console()
err_console = Console(stderr=True)


def progress_bar() -> Progress:
    """The progress bar every long command uses."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=err_console, transient=False)


def _print_json(obj) -> None:
    click.echo(json.dumps(obj, indent=2, default=str))


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="labkit")
def cli():
    """labkit: droplet-impact rig control, Photron I/O, calibration and 3D reconstruction."""


# ------------------------------------------------------------------ inspect
@cli.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the header as JSON.")
def inspect(path: Path, as_json: bool):
    """Print the header of a Photron export (.cih, .cihx or .mraw)."""
    from .io import photron

    rec = photron.open(path)
    info = rec.header.summary()
    if as_json:
        _print_json(info)
        return
    t = Table(title=f"{rec.header_path.name}", show_header=False)
    units = {"fps": "frames/s", "shutter_s": "s"}
    for k, v in info.items():
        t.add_row(k, f"{v} {units.get(k, '')}".strip())
    t.add_row("duration", f"{len(rec) / info['fps']:.6g} s" if info["fps"] else "?")
    console.print(t)


# ------------------------------------------------------------------ session
@cli.group()
def session():
    """Create session files and register Photron exports in them."""


@session.command("new")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--name", help="Session name (default: the file name).")
@click.option("--rig", type=click.Path(exists=True, path_type=Path), help="Rig YAML to store in the session.")
def session_new(path: Path, name: str | None, rig: Path | None):
    """Create a new, empty session file."""
    from .io.session import Session

    s = Session.create(path, name=name, rig_yaml=rig.read_text() if rig else "")
    console.print(f"created session [bold]{s.path}[/] (format_version {s.info['format_version']})")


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
def session_ingest(session_path, folder, substrate, alpha, copy_frames):
    """Register every complete export in FOLDER (idempotent)."""
    from . import capture
    from .io.session import Session

    s = Session(session_path)
    with progress_bar() as bar:
        task = bar.add_task("ingest", total=None)
        rep = capture.ingest(s, folder, _defaults(substrate, alpha), copy_frames,
                             progress=lambda k, n: bar.update(task, completed=k, total=n))
    console.print(f"added {len(rep.added)}, already registered {len(rep.known)}, incomplete {len(rep.incomplete)}")
    for name, why in rep.incomplete.items():
        console.print(f"  [yellow]skipped[/] {name}: {why}")


@session.command("watch")
@click.argument("session_path", type=click.Path(path_type=Path))
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--poll", default=0.5, show_default=True, help="Seconds between folder scans.")
@click.option("--settle", default=1.0, show_default=True, help="Seconds an export must stay unchanged.")
@click.option("--timeout", type=float, help="Stop after this many seconds (default: run until Ctrl-C).")
@click.option("--count", type=int, help="Stop after this many new exports.")
@click.option("--substrate", help="Substrate name for exports without queued metadata.")
@click.option("--alpha", type=float, help="Orientation angle alpha in deg for such exports.")
def session_watch(session_path, folder, poll, settle, timeout, count, substrate, alpha):
    """Watch an export folder and register each export once it is complete."""
    from . import capture
    from .io.session import Session

    s = Session(session_path)
    console.print(f"watching {folder} (Ctrl-C to stop)")
    try:
        ids = capture.watch(s, folder, _defaults(substrate, alpha), poll_s=poll, settle_s=settle,
                            timeout_s=timeout, max_exports=count,
                            on_added=lambda rid, h: console.print(f"registered {rid} <- {h.name}"))
    except KeyboardInterrupt:
        ids = []
        console.print("stopped")
    console.print(f"{len(ids)} new export(s) registered")


@session.command("list")
@click.argument("session_path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the recordings as JSON.")
def session_list(session_path, as_json):
    """List the recordings of a session."""
    from .io.session import Session

    recs = Session(session_path).recordings()
    if as_json:
        _print_json(recs)
        return
    t = Table(title=str(session_path))
    for col in ("id", "export", "frames", "size", "fps", "substrate", "alpha", "drop", "step"):
        t.add_column(col)
    for r in recs:
        h = r["header"]
        t.add_row(r["id"], Path(r["header_path"]).name, str(h["frames"]), f"{h['width']}x{h['height']}",
                  f"{h['fps']:g}", r["substrate"], f"{r['alpha_deg']:g}", str(r["drop_index"]),
                  r["protocol_step"])
    console.print(t)


# ------------------------------------------------------------------ synth
@cli.group()
def synth():
    """Synthetic droplets: render images with the rig's optics, build training datasets."""


def _shape_from_spec(spec: str):
    """sphere[:R] | spheroid[:a,b] | cap[:theta] | CASE@T_MS (flat|PLA|PDMS) | a mesh file."""
    from .synth import impact, shapes

    name, _, arg = spec.partition(":")
    if name == "sphere":
        r = float(arg or 1.05)
        return shapes.Sphere(r, (0.0, 0.0, r + 0.4))
    if name == "spheroid":
        a, b = (float(v) for v in (arg or "1.1,0.95").split(","))
        return shapes.Spheroid(a, b, (0.0, 0.0, b + 0.4))
    if name == "cap":
        return shapes.truncated_sphere(4.85, float(arg or 60.0))
    if "@" in spec:
        case, _, t = spec.partition("@")
        return impact.sequence_for(case).shape_at(float(t) * 1e-3)
    if Path(spec).suffix.lower() in (".stl", ".ply", ".obj", ".off", ".glb"):
        return shapes.load_mesh(spec)
    raise LabkitError(f"shape {spec!r}: expected sphere[:R], spheroid[:a,b], cap[:theta_deg], "
                      "CASE@T_MS (flat|PLA|PDMS, time in ms after contact) or a mesh file")


@synth.command("render")
@click.argument("shape")
@click.option("--size", default=512, show_default=True, help="Image size in pixels (square).")
@click.option("--fov", default=4.8, show_default=True, help="Field of view in mm.")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Output PNG.")
@click.option("--no-lateral", is_flag=True, help="Shadowgraph only (no red/green glare-point LEDs).")
@click.option("--spp", type=click.Choice(["1", "4"]), default="4", show_default=True, help="Samples per pixel.")
@click.option("--scattering", default=95.6, show_default=True, help="Scattering angle of the LEDs, deg.")
@click.option("--elevation", default=45.0, show_default=True, help="Elevation of the LEDs, deg.")
@click.option("--json", "as_json", is_flag=True, help="Write a sidecar OUT.json with the camera and lights.")
def synth_render(shape, size, fov, out, no_lateral, spp, scattering, elevation, as_json):
    """Render one image of SHAPE (sphere, spheroid, cap, CASE@T_MS or a mesh file)."""
    import cv2
    import numpy as np

    from .synth.optics import Camera, RigOptics
    from .synth.render import render

    sh = _shape_from_spec(shape)
    optics = RigOptics.paper(camera=Camera.square(size, fov), lateral=not no_lateral,
                             scattering_deg=scattering, elevation_deg=elevation)
    r = render(sh, optics, spp=int(spp))
    out.parent.mkdir(parents=True, exist_ok=True)
    img = (r.counts.astype(np.float32) / (2 ** optics.sensor.bits - 1) * 255).clip(0, 255).astype(np.uint8)
    if not cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise LabkitError(f"{out}: cannot write the image (extension?)")
    if as_json:
        side = out.with_suffix(".json")
        side.write_text(json.dumps({"shape": shape, "volume_mm3": sh.volume_mm3, **optics.describe()}, indent=1))
    console.print(f"wrote {out} ({size}x{size}, volume {sh.volume_mm3:.4f} uL)")


@synth.command("dataset")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--size", default=128, show_default=True, help="Image size (px).")
@click.option("--time-steps", default=40, show_default=True, help="Time steps per sequence.")
@click.option("--rotations", default=36, show_default=True, help="Views per time step on grooved substrates.")
@click.option("--points", default=4096, show_default=True, help="Occupancy samples per image.")
@click.option("--seed", default=0, show_default=True)
@click.option("--workers", type=int, help="Processes (default: all cores).")
@click.option("--quick", is_flag=True, help="A tiny dataset for trying things out (2 cases, 10 steps, 64 px).")
@click.option("--part", metavar="K/N", help="Build only shards K, K+N, K+2N, ... (machine K of N sharing OUT).")
@click.option("--cases", "cases_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML list of sequences: case (flat|PLA|PDMS), U0_m_s, alpha_deg, and for grooved substrates "
                   "optionally aspect_eq / aspect_spread (footprint length along/across the grooves).")
def synth_dataset(out, size, time_steps, rotations, points, seed, workers, quick, part, cases_file):
    """Render a labelled training dataset into folder OUT (resumable: run again to continue)."""
    from .synth.dataset import DatasetConfig, build_dataset, check_cases

    part_kn = None
    if part is not None:
        try:
            k, n = (int(v) for v in part.split("/"))
        except ValueError:
            raise LabkitError(f"--part must look like K/N (e.g. 0/4), got {part!r}") from None
        if not (n >= 1 and 0 <= k < n):
            raise LabkitError(f"--part {part}: need 0 <= K < N")
        part_kn = (k, n)
    cfg = DatasetConfig(size_px=size, time_steps=time_steps, rotations=rotations, points=points, seed=seed)
    if cases_file is not None:
        try:
            listed = yaml.safe_load(cases_file.read_text())
        except yaml.YAMLError as e:
            raise LabkitError(f"{cases_file}: not valid YAML: {e}") from None
        if isinstance(listed, dict) and "cases" in listed:
            listed = listed["cases"]
        if not isinstance(listed, list):
            raise LabkitError(f"{cases_file}: expected a list of cases (or a mapping with 'cases:')")
        try:
            cfg.cases = check_cases(listed)
        except LabkitError as e:
            raise LabkitError(f"{cases_file}: {e}") from None
    if quick:
        cfg = DatasetConfig(cases=cfg.cases[:2], time_steps=10, rotations=4, size_px=64, points=1024, grid=32,
                            seed=seed)
    with progress_bar() as bar:
        task = bar.add_task("render", total=None)
        build_dataset(out, cfg, workers, progress=lambda d, n: bar.update(task, completed=d, total=n), part=part_kn)
    console.print(f"dataset ready in {out}")


# ------------------------------------------------------------------ train
@cli.command()
@click.argument("dataset", type=click.Path(exists=True, path_type=Path))
@click.option("--variant", type=click.Choice(["C", "E"]), default="C", show_default=True,
              help="C: glare points (RGB); E: shadowgraph only.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder (checkpoints, logs, model).")
@click.option("--size", type=click.Choice(["small", "full"]), default="small", show_default=True)
@click.option("--epochs", default=8, show_default=True)
@click.option("--milestones", default="4,6", show_default=True, help="Epochs after which lr drops x0.1.")
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--batch", default=12, show_default=True)
@click.option("--points", default=2048, show_default=True, help="Query points per image and step.")
@click.option("--feature-stride", type=click.Choice(["2", "4"]), default="2", show_default=True,
              help="Small network: feature maps at 1/2 of the input (the bundled models) or 1/4 (PIFu's; ~2.5x "
                   "faster, less accurate on thin lamellae).")
@click.option("--rotation-stride", default=1, show_default=True, help="Train on every n-th view of a time step.")
@click.option("--turn-views", is_flag=True, help="Start that stride at view (time index mod n), so every angle is seen.")
@click.option("--hg-depth", default=2, show_default=True,
              help="Small network: levels of each hourglass (2 as in PIFu; 4 reaches across the whole drop).")
@click.option("--global-channels", default=0, show_default=True,
              help="Small network: an image-wide code of this many channels appended to every query (0: PIFu).")
@click.option("--turn-weight", default=0.0, show_default=True,
              help="With --global-channels: also fit the footprint's principal axis from the global code, with this loss weight.")
@click.option("--canonical-turn", is_flag=True,
              help="Train on one canonical turn of the drop (views turned the other way mirrored in depth) with a "
                   "turn classifier that mirrors the answer back at inference.")
@click.option("--glare-gain", default=1.0, show_default=True,
              help="Variant C: multiply the glare (red, green) channels by this.")
@click.option("--glare-dilate", default=0, show_default=True,
              help="Variant C: grow each glare point by a disk of this radius, px.")
@click.option("--seed", default=0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.pt.")
@click.option("--max-minutes", type=float, help="Stop (resumably) after this long.")
@click.option("--threads", type=int, help="CPU threads for torch.")
def train(dataset, variant, out, size, epochs, milestones, lr, batch, points, feature_stride, rotation_stride, turn_views,
          hg_depth, global_channels, turn_weight, canonical_turn, glare_gain, glare_dilate, seed, resume, max_minutes,
          threads):
    """Train a PIFu model on a synthetic DATASET (the paper's schedule by default)."""
    from .recon.train import TrainConfig
    from .recon.train import train as run_training

    cfg = TrainConfig(variant=variant, size=size, epochs=epochs,
                      milestones=[int(m) for m in milestones.split(",") if m], lr=lr, batch=batch,
                      points_per_sample=points, feature_stride=int(feature_stride), hg_depth=hg_depth,
                      global_channels=global_channels, turn_weight=turn_weight, rotation_stride=rotation_stride, turn_views=turn_views,
                      canonical_turn=canonical_turn, glare_gain=glare_gain, glare_dilate_px=glare_dilate, seed=seed, max_minutes=max_minutes, threads=threads)
    run_training(dataset, out, cfg, resume=resume, log=lambda m: err_console.print(m, highlight=False))


# ------------------------------------------------------------------ calibrate / measure / reconstruct
@cli.group()
def calibrate():
    """Store calibrations (pixel scale, crosstalk) in a session file."""


@calibrate.command("scale")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--mm-per-px", type=float, help="Object-side pixel size in mm (e.g. from a calibration target).")
@click.option("--cannula-od-mm", type=float, help="Measure the scale from the cannula of this outer diameter.")
@click.option("--recording", help="Recording whose frame shows the cannula (with --cannula-od-mm).")
@click.option("--frame", default=0, show_default=True, help="Frame index to measure the cannula in.")
@click.option("--rows", default="0:20", show_default=True, help="Image rows A:B crossing the cannula.")
@click.option("--source", default="user", show_default=True, help="Where a given --mm-per-px comes from.")
def calibrate_scale(session_path, mm_per_px, cannula_od_mm, recording, frame, rows, source):
    """Store the pixel scale (mm per pixel) of a session: given, or measured from the cannula."""
    import numpy as np

    from .calib.scale import scale_from_cannula
    from .io import photron
    from .io.session import Session

    s = Session(session_path)
    if (mm_per_px is None) == (cannula_od_mm is None):
        raise LabkitError("give exactly one of --mm-per-px or --cannula-od-mm")
    if mm_per_px is not None:
        if mm_per_px <= 0:
            raise LabkitError(f"--mm-per-px must be positive, got {mm_per_px}")
        attrs = {"mm_per_px": mm_per_px, "source": source}
    else:
        if not recording:
            raise LabkitError("--cannula-od-mm needs --recording (the clip that shows the cannula)")
        img = photron.open(s.export_path(s.recording(recording)))[frame].astype(np.float64)
        gray = img.mean(-1) if img.ndim == 3 else img
        a, _, b = rows.partition(":")
        attrs = scale_from_cannula(gray, cannula_od_mm, slice(int(a or 0), int(b)))
        attrs["recording"], attrs["frame"] = recording, frame
    s.write_group("calibration/scale", {}, attrs)
    console.print(f"scale {attrs['mm_per_px']:.6g} mm/px ({attrs['source']}) stored in {session_path}")


@calibrate.command("crosstalk")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--red", "red", required=True, help="Recording id with the red LED alone.")
@click.option("--green", "green", required=True, help="Recording id with the green LED alone.")
@click.option("--blue", "blue", required=True, help="Recording id with the blue backlight alone.")
@click.option("--dark", help="Recording id of a dark frame (default: 0 counts).")
def calibrate_crosstalk(session_path, red, green, blue, dark):
    """Estimate the 3x3 crosstalk matrix from single-light recordings of a session."""
    import numpy as np

    from .calib.crosstalk import estimate_crosstalk
    from .io import photron
    from .io.session import Session

    s = Session(session_path)

    def frames(rid):
        return photron.open(s.export_path(s.recording(rid)))[:].astype(np.float64)

    dk = frames(dark).mean(0) if dark else 0.0
    ct = estimate_crosstalk({"red": frames(red), "green": frames(green), "blue": frames(blue)}, dark=dk)
    s.write_group("calibration/crosstalk", {"matrix": ct.matrix, "gains": ct.gains},
                  {"condition": ct.condition, "sources": {"red": red, "green": green, "blue": blue, "dark": dark}})
    t = Table(title="crosstalk T (column = light, row = camera channel)")
    t.add_column("")
    for name in ("red LED", "green LED", "blue backlight"):
        t.add_column(name)
    for i, ch in enumerate("RGB"):
        t.add_row(ch, *[f"{v:.4f}" for v in ct.matrix[i]])
    console.print(t)
    console.print(f"condition number {ct.condition:.3f}")


def _measure_table(rid, d):
    t = Table(title=f"{rid}")
    t.add_column("quantity")
    t.add_column("value")
    line = d["substrate_line"]
    rows = [("V_GT", f"{d['V_GT_mm3']:.4f} uL (std {d['V_GT_std_mm3']:.4f})"), ("D0", f"{d['D0_mm']:.4f} mm"),
            ("U0", f"{d['U0_m_s']:.4f} m/s"), ("contact frame", str(d["contact_frame"])),
            ("contact time", f"{d['contact_time_s'] * 1e3:.3f} ms (lift-off at frame {d['liftoff_frame']})"
             if d.get("liftoff_frame", -1) >= 0 else "no lift-off in the clip"),
            ("We / Re / Oh / Bo", f"{d['We']:.2f} / {d['Re']:.0f} / {d['Oh']:.5f} / {d['Bo']:.3f}"),
            ("substrate line", f"row {line['intercept']:.2f} + {line['slope']:.5f} col, residual "
                               f"{line['residual_px']:.3f} px, confidence {line['confidence']:.2f}")]
    for k, v in rows:
        t.add_row(k, v)
    return t


@cli.command("measure")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--mm-per-px", type=float, help="Pixel scale (default: from the session).")
@click.option("--out", type=click.Path(path_type=Path), help="For a bare export: folder of its session.")
@click.option("--json", "as_json", is_flag=True)
def measure_cmd(target, mm_per_px, out, as_json):
    """Measure drops (V_GT, D0, U0, contact, We/Re/Oh, substrate line) of a SESSION or EXPORT."""
    from . import workflows

    s, ids = workflows.session_for(target, out)
    res = workflows.measure(s, ids, mm_per_px)
    if as_json:
        _print_json(res)
        return
    for rid, d in res.items():
        console.print(_measure_table(rid, d))


@cli.command("reconstruct")
@click.argument("target", type=click.Path(exists=True, path_type=Path))
@click.option("--model", "model", help="Model file, or bundled-C / bundled-E (default: bundled of --variant).")
@click.option("--variant", type=click.Choice(["C", "E"]), default="C", show_default=True)
@click.option("--resolution", default=128, show_default=True, help="Grid resolution (32 x a power of two).")
@click.option("--frames", help="A:B, frames A to B-1 (default: all).")
@click.option("--out", type=click.Path(path_type=Path), help="Folder for the meshes.")
@click.option("--mm-per-px", type=float, help="Pixel scale (default: from the session).")
@click.option("--recording", "recording", help="Only this recording id of a session.")
@click.option("--format", "mesh_format", type=click.Choice(["ply", "stl", "obj", "glb"]), default="ply",
              show_default=True, help="Mesh file format.")
@click.option("--json", "as_json", is_flag=True)
def reconstruct_cmd(target, model, variant, resolution, frames, out, mm_per_px, recording, mesh_format, as_json):
    """Reconstruct every frame of a SESSION or EXPORT in 3D; metrics go to the session file."""
    from . import workflows

    from .io import photron

    s, ids = workflows.session_for(target, out)
    if recording:
        ids = [s.recording(recording)["id"]]
    span = workflows.parse_frames(frames)
    total = 0
    for rid in ids:
        n = len(photron.open(s.export_path(s.recording(rid))))
        total += len(range(span[0], min(span[1], n))) if span else n
    with progress_bar() as bar:
        task = bar.add_task("reconstruct", total=total)
        res = workflows.reconstruct(s, ids, model, variant, resolution, span, out,
                                    mm_per_px, on_frame=lambda rid, fr: bar.advance(task), mesh_format=mesh_format)
    plots = {}
    if out:
        for rid, d in res.items():
            if d["reconstructed"]:
                plots[rid] = [str(workflows.volume_plot(s, rid, d["run"], Path(out) / f"{rid}_volume.png")),
                              str(workflows.contour_plot(s, rid, d["run"], Path(out) / f"{rid}_contours.png"))]
                d["plots"] = plots[rid]
    if as_json:
        _print_json(res)
        return
    for rid, d in res.items():
        console.print(_recon_table(rid, d))
        for p in plots.get(rid, []):
            console.print(f"plot: {p}")


def _recon_table(rid, d):
    t = Table(title=f"{rid}: reconstruction ({d['run']})")
    t.add_column("metric")
    t.add_column("value")
    rows = [("frames reconstructed", f"{d['reconstructed']} of {d['frames']} ({d['flagged']} flagged)"),
            ("V_GT", f"{d['V_GT_mm3']:.4f} uL"), ("bias delta_V", f"{100 * d['delta_V']:.2f} %"),
            ("uncertainty sigma_V", f"{100 * d['sigma_V']:.2f} %"),
            ("3D-IoU vs ground truth", f"{d['mean_iou']:.4f}" if d['mean_iou'] == d['mean_iou'] else "n/a"),
            ("time per frame", f"{d['seconds_per_frame']:.2f} s"),
            ("network queries per frame", f"{d['queries_per_frame']:.0f}")]
    for k, v in rows:
        t.add_row(k, v)
    return t


@cli.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=Path("labkit_demo"), show_default=True)
@click.option("--case", type=click.Choice(["flat", "PLA", "PDMS"]), default="flat", show_default=True,
              help="Substrate: flat SiOx, grooved PLA or grooved PDMS.")
@click.option("--alpha", default=0.0, show_default=True, help="Orientation angle alpha of the grooves, deg.")
@click.option("--frames", default=110, show_default=True, help="Frames to record (50 before contact).")
@click.option("--resolution", default=128, show_default=True, help="Reconstruction grid (32 x a power of 2).")
@click.option("--variant", type=click.Choice(["C", "E"]), default="C", show_default=True)
@click.option("--model", help="Model file instead of the bundled one.")
def demo_cmd(out, case, alpha, frames, resolution, variant, model):
    """The main job on the embedded default: simulated rig, bundled model, no hardware."""
    from .demo import run_demo

    with progress_bar() as bar:
        tasks = {}

        def progress(name, k, n):
            if name not in tasks:
                tasks[name] = bar.add_task(name, total=n)
            bar.update(tasks[name], completed=k, total=n)

        summ = run_demo(out, case, alpha, frames, resolution, variant, model,
                        log=lambda m: bar.console.print(m, highlight=False), progress=progress)
    console.print(_measure_table("measurement", summ["measurement"]))
    console.print(_recon_table("rec_00001", summ))
    console.print(f"session: {summ['session']}\nplot:    {summ['plot']}\nmeshes:  {Path(out) / 'meshes'}")


@cli.command("report")
@click.argument("session_path", type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), help="Folder for report.csv and report.png "
              "(default: beside the session).")
@click.option("--run", help="Only this reconstruction run (default: all).")
def report_cmd(session_path, out, run):
    """Tabulate delta_V, sigma_V and 3D-IoU per substrate and orientation (campaign report)."""
    from .io.session import Session
    from .report import write_report

    groups, csv_path, png = write_report(Session(session_path), out or session_path.parent / "report", run)
    t = Table(title=f"reconstruction per substrate and orientation ({session_path.name})")
    for col in ("model", "substrate", "alpha", "recordings", "delta_V %", "sigma_V %", "3D-IoU"):
        t.add_column(col)
    for g in groups:
        t.add_row(g["variant"], g["substrate"], f"{g['alpha_deg']:g}", str(g["recordings"]),
                  f"{100 * g['delta_V']:.2f}", f"{100 * g['sigma_V']:.2f}",
                  f"{g['mean_iou']:.4f}" if g["mean_iou"] == g["mean_iou"] else "n/a")
    console.print(t)
    console.print(f"{csv_path}\n{png}")


# ------------------------------------------------------------------ rig / run
@cli.group()
def rig():
    """Rig files: check that every device answers."""


@rig.command("check")
@click.argument("rig_file", type=click.Path(path_type=Path))
@click.option("--simulate", is_flag=True, help="Use the simulated devices whatever the file says.")
@click.option("--json", "as_json", is_flag=True)
def rig_check(rig_file, simulate, as_json):
    """Connect to every device of RIG_FILE and print what was found."""
    from .config import load_rig
    from .hardware.rig import open_rig

    r = open_rig(load_rig(rig_file, simulate))
    try:
        r.connect()
        info = r.check()
    finally:
        r.safe_stop()
        r.close()
    if as_json:
        _print_json(info)
        return
    for dev, fields in info.items():
        t = Table(title=dev, show_header=False)
        for k, v in fields.items():
            t.add_row(k, json.dumps(v) if isinstance(v, dict) else str(v))
        console.print(t)


@cli.command("run")
@click.argument("protocol_file", type=click.Path(path_type=Path))
@click.option("--rig", "rig_file", type=click.Path(path_type=Path), required=True, help="Rig YAML.")
@click.option("--session", "session_path", type=click.Path(path_type=Path), help="Session file (default: "
              "SESSION.h5 beside the export folder, named after the protocol).")
@click.option("--simulate", is_flag=True, help="Run on the simulated rig.")
@click.option("--dry-run", is_flag=True, help="Validate and print the plan; touch no device.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run at its first incomplete unit.")
@click.option("--yes", is_flag=True, help="Confirm operator prompts automatically (simulation, CI).")
def run_cmd(protocol_file, rig_file, session_path, simulate, dry_run, resume, yes):
    """Run PROTOCOL_FILE on the rig: drops, LED triggers, exports registered in the session."""
    from .config import load_rig
    from .hardware.rig import open_rig
    from .io.session import Session
    from .protocol.runner import Runner
    from .protocol.schema import load_protocol

    proto = load_protocol(protocol_file)
    cfg = load_rig(rig_file, simulate)
    r = open_rig(cfg)
    folder = r.export_folder
    session_path = session_path or folder.parent / f"{proto.name.replace(' ', '_')}.h5"
    if dry_run:
        runner = Runner(proto, r, _DrySession(), resume=False)
        runner.check_limits()
        t = Table(title=f"plan of {proto.name!r} ({len(runner.units)} units)")
        for col in ("unit", "kind", "substrate", "alpha"):
            t.add_column(col)
        for u in runner.units:
            t.add_row(u.id, u.kind, str(u.meta.get("substrate", "")), str(u.meta.get("alpha_deg", "")))
        console.print(t)
        console.print("dry run: limits checked, no device touched")
        r.close()
        return
    import yaml

    s = Session.create(session_path, name=proto.name, rig_yaml=yaml.safe_dump(cfg.model_dump()), exist_ok=True)
    with progress_bar() as bar:
        task = bar.add_task("units", total=None)
        runner = Runner(proto, r, s, resume=resume,
                        confirm=(lambda m: bar.console.print(f"[bold]operator:[/] {m} (auto-confirmed)")) if yes
                        else None,
                        log=lambda m: bar.console.print(m),
                        progress=lambda k, n, uid: bar.update(task, completed=k, total=n, description=uid[-40:]))
        try:
            rep = runner.run()
        finally:
            r.close()
    console.print(f"{rep.done} unit(s) run, {rep.skipped} already done; {len(rep.recordings)} export(s) registered "
                  f"in {s.path} ({rep.seconds:.1f} s)")


class _DrySession:
    """Stands in for a session during --dry-run (nothing recorded)."""

    def journal(self):
        return []

    def recordings(self):
        return []


def main(argv=None):
    """Console entry point: run the CLI, turning LabkitErrors into one-line messages."""
    try:
        cli.main(args=argv, standalone_mode=False)
    except click.exceptions.Abort:
        err_console.print("aborted")
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except LabkitError as exc:
        err_console.print(f"[red]error:[/] {exc}", highlight=False)
        sys.exit(1)


if __name__ == "__main__":
    main()
