"""Validate a session file: name what is wrong, where, and how bad it is.

    problems = check_session(Session("run1.h5"))
    [p for p in problems if p.level == "error"]          # the file breaks a rule labkit relies on

Errors: a group or dataset that breaks the layout (README, "The session file"): a recording without
its header path, files or checksums; a run whose columns differ in length, whose frames appear
twice or have a row without their sections (partial), whose spec does not give its digest or its
name; a dataset without units; an attribute with the `json:` prefix that is not JSON.
Warnings: what labkit can work around: an export or a mesh file that is missing or changed size,
a run without a spec (written by an older labkit), an evaluation of a run that no longer exists.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import h5py

from ..errors import SessionError
from ..io.session import Session, _frame_status, structure_problems


@dataclass(frozen=True)
class Problem:
    level: str   # "error" or "warning"
    where: str   # the HDF5 path (or file) concerned
    what: str

    def __str__(self) -> str:
        return f"{self.level}: {self.where}: {self.what}"


def check_session(s: Session) -> list[Problem]:
    """Every problem found in the session file (see the module docstring), errors first.

    A file whose structure is damaged (labkit.io.session.structure_problems: a top-level group that
    is a dataset or a dangling link, a recording that is not a group, a run column of the wrong
    kind, ...) is read anyway, to name every such problem; the parts it breaks are not looked into."""
    out: list[Problem] = []
    with s.read(check=False) as f, s._h5py_errors("checking"):
        broken = structure_problems(f)
        out += [Problem("error", where, what) for where, what in broken]
        bad = {where for where, _ in broken}

        def ok(where: str) -> bool:  # neither it, nor anything above or in it, is damaged
            parts = where.split("/")
            return not any("/".join(parts[:i]) in bad for i in range(1, len(parts) + 1)) and \
                not any(b.startswith(where + "/") for b in bad)

        _check_attrs(f, out)
        _check_units(f, out)
        _check_rig(f, out)
        if ok("recordings"):
            for rid, g in f["recordings"].items():
                if ok(f"recordings/{rid}"):
                    _check_recording(s, rid, g, out)
        if ok("reconstruction"):
            for rid, g in f["reconstruction"].items():
                if not ok(f"reconstruction/{rid}"):
                    continue
                for name in g:
                    if not name.endswith("_contours") and ok(f"reconstruction/{rid}/{name}") \
                            and ok(f"reconstruction/{rid}/{name}_contours"):
                        _check_run(s, f, f"reconstruction/{rid}/{name}", out)
        if ok("evaluation") and "evaluation" in f:
            for rid, g in f["evaluation"].items():
                for name in (g if isinstance(g, h5py.Group) else []):
                    if f"reconstruction/{rid}/{name}" not in f:
                        out.append(Problem("warning", f"evaluation/{rid}/{name}", "evaluates a run that is not stored"))
    return sorted(out, key=lambda p: (p.level != "error", p.where))


def _check_attrs(f: h5py.File, out: list) -> None:
    def visit(name, obj):
        for k in obj.attrs:
            try:
                v = obj.attrs[k]
            except (OSError, TypeError, ValueError, KeyError) as exc:  # a datatype h5py cannot read
                out.append(Problem("error", f"/{name}", f"attribute {k!r} does not read ({exc})"))
                continue
            try:  # h5py hands bytes over as bytes, or as str with surrogates where they are not UTF-8
                if isinstance(v, bytes):
                    v = v.decode()
                elif isinstance(v, str):
                    v.encode()
            except UnicodeError:
                out.append(Problem("error", f"/{name}", f"attribute {k!r} is bytes that are not UTF-8 text"))
                continue
            if isinstance(v, str) and v.startswith("json:"):
                try:
                    json.loads(v[5:])
                except ValueError:
                    out.append(Problem("error", f"/{name}", f"attribute {k!r} has the json: prefix but is not JSON"))
    visit("", f)
    f.visititems(visit)


def _check_rig(f: h5py.File, out: list) -> None:
    """The stored rig file (attribute rig_yaml of /) is a YAML mapping (or empty)."""
    import yaml

    text = f.attrs.get("rig_yaml", "")
    if not isinstance(text, str):
        return  # structure_problems named it
    try:
        rig = yaml.safe_load(text)
    except yaml.YAMLError:
        out.append(Problem("error", "/", "attribute 'rig_yaml' (the stored rig file) is not YAML"))
        return
    if rig is not None and not isinstance(rig, dict):
        out.append(Problem("error", "/", f"attribute 'rig_yaml' (the stored rig file) is a YAML {type(rig).__name__}, "
                                         "expected a mapping"))


def _check_units(f: h5py.File, out: list) -> None:
    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and "units" not in obj.attrs:
            out.append(Problem("error", f"/{name}", "dataset without a 'units' attribute"))
    f.visititems(visit)


def _attrs(g: h5py.Group) -> dict:
    """The group's attributes decoded; one that does not decode is left out (_check_attrs names it)."""
    from ..io.session import attrs_dict

    out = {}
    for k in g.attrs:
        try:
            out.update(attrs_dict(_One(g, k)))
        except (ValueError, TypeError, OSError, SessionError):
            continue
    return out


class _One:
    """One attribute of a group, as an object with `.attrs` (for attrs_dict)."""

    def __init__(self, g, k):
        self.attrs = {k: g.attrs[k]}


def _check_recording(s: Session, rid: str, g: h5py.Group, out: list) -> None:
    a = _attrs(g)
    where = f"recordings/{rid}"
    for key in ("header_path", "files", "sha256", "header"):
        if key not in a:
            out.append(Problem("error", where, f"no {key!r} attribute"))
    try:
        s._rec_dict(rid, g)  # what every command reads of a recording: its attributes of the right types
    except SessionError as exc:
        what = str(exc).split(": ", 1)[-1].split("; the session file is damaged")[0]
        out.append(Problem("error", where, what))
        return
    if "header_path" not in a:
        return
    header = s.resolve(a["header_path"])
    if not header.exists():
        out.append(Problem("warning", where, f"export {header} is missing (moved? its checksums are stored)"))
        return
    for name, size in (a.get("sizes") or {}).items():
        p = header.parent / name
        if p.exists() and p.stat().st_size != int(size):
            out.append(Problem("warning", where, f"{p.name} is {p.stat().st_size} bytes, {size} when registered"))


def _check_run(s: Session, f: h5py.File, where: str, out: list) -> None:
    from .runs import RunSpec

    g = f[where]
    cols = {k: d.shape[0] for k, d in g.items() if isinstance(d, h5py.Dataset) and d.ndim == 1}
    if len(set(cols.values())) > 1:
        out.append(Problem("error", where, f"columns of different lengths: {cols}"))
    st = _frame_status(f, where)
    if st.duplicates:
        out.append(Problem("error", where, f"frames stored twice: {sorted(set(st.duplicates))[:10]}"))
    if st.partial:
        out.append(Problem("error", where, f"partial frames (a row without sections): {sorted(st.partial)[:10]}; "
                                           "labkit reconstruct/reprocess redo them"))
    a = _attrs(g)
    spec = a.get("spec")
    name = where.rsplit("/", 1)[-1]
    if not isinstance(spec, dict):
        out.append(Problem("warning", where, "no spec: written by an older labkit (its settings are not recorded)"))
    else:
        try:
            rs = RunSpec.from_dict(spec)
        except (KeyError, TypeError) as exc:
            out.append(Problem("error", where, f"spec is incomplete ({exc})"))
        else:
            digest = hashlib.sha256(json.dumps(rs.identity(), sort_keys=True).encode()).hexdigest()
            if a.get("spec_digest") != digest:
                out.append(Problem("error", where, "spec_digest does not match the stored spec"))
            elif rs.name != name:
                out.append(Problem("error", where, f"the run's name does not follow from its spec ({rs.name})"))
    cg = f.get(f"{where}_contours")
    missing = 0
    if cg is not None and "frame" in cg:  # the ragged layout (format 3)
        _check_ragged(s, cg, where, out)
        cg = None
    for fr_name, c in (cg.items() if cg is not None else []):
        if not isinstance(c, h5py.Group):
            out.append(Problem("error", f"{where}_contours/{fr_name}", "is a dataset, expected a group (the frame's "
                                                                        "sections)"))
            continue
        mesh = c.attrs.get("mesh", "")
        if isinstance(mesh, bytes):
            mesh = mesh.decode(errors="replace")
        if not isinstance(mesh, str):
            out.append(Problem("error", f"{where}_contours/{fr_name}", "attribute 'mesh' is not text"))
            continue
        if mesh and not s.resolve(mesh).exists():
            missing += 1
    if missing:
        out.append(Problem("warning", where, f"{missing} mesh file(s) named by its frames are missing"))


def _check_ragged(s: Session, cg: h5py.Group, where: str, out: list) -> None:
    """A run's sections in the ragged layout: one entry per frame in 'frame' and 'mesh', and for
    each section an index of [start, stop) rows that lie inside its points."""
    cw = f"{where}_contours"
    n = None
    for k in ("frame", "mesh"):
        ds = cg.get(k)
        if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
            out.append(Problem("error", f"{cw}/{k}", "missing or not a 1-D dataset (one entry per frame)"))
            return
        n = ds.shape[0] if n is None else n
        if ds.shape[0] != n:
            out.append(Problem("error", cw, "'frame' and 'mesh' differ in length"))
            return
    for k, obj in cg.items():
        if isinstance(obj, h5py.Group):
            out.append(Problem("warning", f"{cw}/{k}", "a group among a format 3 run's sections (not read)"))
    frames = cg["frame"][()].astype(int)
    if len(set(frames.tolist())) != len(frames):
        out.append(Problem("error", f"{cw}/frame", "a frame has more than one entry"))
    for name in [k[:-6] for k in cg if k.endswith("_index")]:
        ix, pts = cg.get(name + "_index"), cg.get(name)
        if not isinstance(pts, h5py.Dataset):
            out.append(Problem("error", f"{cw}/{name}", "the index names points that are not stored"))
            continue
        if pts.ndim < 1 or pts.dtype.kind != "f":
            out.append(Problem("error", f"{cw}/{name}", f"is a {pts.ndim}-D dataset of {pts.dtype}, expected rows "
                                                         "of numbers"))
            continue
        if not isinstance(ix, h5py.Dataset) or ix.shape != (n, 2):
            out.append(Problem("error", f"{cw}/{name}_index", f"expected ({n}, 2) [start, stop) rows"))
            continue
        spans = ix[()]
        if len(spans) and ((spans[:, 0] > spans[:, 1]).any() or spans.min() < 0 or spans.max() > pts.shape[0]):
            out.append(Problem("error", f"{cw}/{name}_index", f"rows outside the {pts.shape[0]} points of {name}"))
    meshes = [m.decode("utf-8", errors="replace") if isinstance(m, bytes) else str(m) for m in cg["mesh"][()]]
    missing = sum(1 for m in meshes if m and not s.resolve(m).exists())
    if missing:
        out.append(Problem("warning", where, f"{missing} mesh file(s) named by its frames are missing"))


def summary_line(problems: list[Problem]) -> str:
    e = sum(p.level == "error" for p in problems)
    w = len(problems) - e
    return "no problems found" if not problems else f"{e} error(s), {w} warning(s)"
