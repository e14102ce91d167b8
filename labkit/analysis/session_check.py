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

from ..io.session import Session


@dataclass(frozen=True)
class Problem:
    level: str   # "error" or "warning"
    where: str   # the HDF5 path (or file) concerned
    what: str

    def __str__(self) -> str:
        return f"{self.level}: {self.where}: {self.what}"


def check_session(s: Session) -> list[Problem]:
    """Every problem found in the session file (see the module docstring), errors first."""
    out: list[Problem] = []
    with s.read() as f:
        _check_attrs(f, out)
        _check_units(f, out)
        for rid, g in (f["recordings"].items() if "recordings" in f else []):
            _check_recording(s, rid, g, out)
        for rid, g in (f["reconstruction"].items() if "reconstruction" in f else []):
            for name in g:
                if not name.endswith("_contours"):
                    _check_run(s, f, f"reconstruction/{rid}/{name}", out)
        for rid, g in (f["evaluation"].items() if "evaluation" in f else []):
            for name in g:
                if f"reconstruction/{rid}/{name}" not in f:
                    out.append(Problem("warning", f"evaluation/{rid}/{name}", "evaluates a run that is not stored"))
    return sorted(out, key=lambda p: (p.level != "error", p.where))


def _check_attrs(f: h5py.File, out: list) -> None:
    def visit(name, obj):
        for k, v in obj.attrs.items():
            if isinstance(v, bytes):
                v = v.decode(errors="replace")
            if isinstance(v, str) and v.startswith("json:"):
                try:
                    json.loads(v[5:])
                except ValueError:
                    out.append(Problem("error", f"/{name}", f"attribute {k!r} has the json: prefix but is not JSON"))
    visit("", f)
    f.visititems(visit)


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
        except (ValueError, TypeError):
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
    st = s.frame_status(where)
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
    for fr_name, c in (cg.items() if cg is not None else []):
        mesh = c.attrs.get("mesh", "")
        if isinstance(mesh, bytes):
            mesh = mesh.decode()
        if mesh and not s.resolve(mesh).exists():
            missing += 1
    if missing:
        out.append(Problem("warning", where, f"{missing} mesh file(s) named by its frames are missing"))


def summary_line(problems: list[Problem]) -> str:
    e = sum(p.level == "error" for p in problems)
    w = len(problems) - e
    return "no problems found" if not problems else f"{e} error(s), {w} warning(s)"
