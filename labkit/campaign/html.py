"""The campaign report as one self-contained HTML page that works offline.

    write_html([Session("a.h5"), Session("b.h5")], Path("campaign.html"))

What is on the page:
- per substrate x alpha: delta_V, sigma_V and 3D-IoU (when a ground truth existed), with the
  number of recordings and whether every run is complete (an incomplete run says so);
- the campaign table (labkit.campaign.tables): beta_max, t_max, beta_x/beta_y, the advancing and
  receding contact angles, delta_V and sigma_V as mean +- std (n) over the repetitions of each
  substrate x alpha, and the comparison across orientations: beta_max and beta_x/beta_y against
  alpha, one line per substrate, with the std as error bars;
- per recording: the reconstructed volume over time (nL below 1 uL, else uL) with the V_GT +- std
  band, the contact instant and the flagged frames marked with their reasons (hover); beta(t) and
  the contact angles (a legend each); a strip of camera frames with the reconstructed in-plane
  contour drawn over them; an interactive 3D view of the reconstructed surface with a time slider.

Every string that reaches the page (ids, names, metadata, reasons, paths, error messages) goes
through `_esc`, and the page carries a Content-Security-Policy that lets only its own inline
scripts run (listed by SHA-256), so markup planted in a session file is shown as text and a
string that escaping missed still cannot run a script.

Every time is on labkit.plotting's one axis, the same as the PNGs': t = 0 at the measured
contact frame, "t after contact (ms)", negative before contact; without a measured contact
frame "t after trigger (ms)", and the page says so.

Plots are plotly figures. plotly.js (about 4.5 MB) is embedded once, inline
(`include_plotlyjs=True` on the first figure), and every image is a data: URI, so the page needs
no network when it is viewed; numpy arrays are written as plotly's base64 typed arrays, which
keeps the meshes of the 3D view compact.
"""

from __future__ import annotations

import base64
import datetime as _dt
import hashlib
import html
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import LabkitError, SessionError
from ..fileutil import atomic_write_text
from ..io.session import Session
from ..plotting import NO_CONTACT_NOTE, contour_in_frame, scale_bar_mm, time_axis, volume_data, volume_text
from .report import collect, group

MAX_3D_FRAMES = 12      # meshes in the 3D view's slider (evenly spaced over the reconstructed frames)
STRIP_FRAMES = 6        # camera frames in the contour strip
MAX_FACES = 20000       # per mesh in the 3D view (larger meshes are decimated by vertex clustering)
THUMB_HEIGHT_PX = 240   # camera frames in the strip are scaled up (whole pixels) to at least this


def _plotly():
    try:
        import plotly.graph_objects as go
    except ImportError:
        raise LabkitError("labkit report --html needs plotly: pip install 'labkit[report]'") from None
    return go


def _esc(value: Any) -> str:
    """The one escape for every string that reaches the page, in element text, in attribute values
    and in plotly's hover and label text: HTML-escaped with quotes (html.escape, quote=True), with
    the double quote written as the numeric entity &#34; (plotly's text renderer decodes numeric
    entities and &lt; &gt; &amp;, not &quot;), so the text shows as written and never as markup.

    Figure data reaches the page as JSON inside a <script>; plotly's serialiser writes <, > and /
    there as \u003c, \u003e and \u002f, so a string in a figure cannot close that script.
    """
    return html.escape(str(value), quote=True).replace("&quot;", "&#34;")


def _fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    try:
        x = float(v) * scale
    except (TypeError, ValueError):
        return "n/a"
    return f"{x:.{digits}f}" if math.isfinite(x) else "n/a"


class _Figures:
    """Turns figures into HTML divs; the first carries plotly.js inline, the rest reuse it."""

    def __init__(self):
        self.first = True

    def div(self, fig) -> str:
        text = fig.to_html(full_html=False, include_plotlyjs=self.first, config={"displaylogo": False}, auto_play=False,
                           default_width="100%")
        self.first = False
        return text


# ------------------------------------------------------------------ data of one recording
def _run_data(s: Session, rid: str, run: str) -> dict[str, Any]:
    """A run's rows (sorted by frame), attributes, measurement and the recording's time axis
    (labkit.plotting.time_axis: t = 0 at the measured contact frame), with the volume plot's
    numbers (labkit.plotting.volume_data, the same the PNG draws)."""
    arrays, attrs = s.read_group(f"reconstruction/{rid}/{run}")
    order = np.argsort(arrays["frame"])
    arrays = {k: v[order] for k, v in arrays.items() if np.ndim(v) == 1 and len(v) == len(order)}
    if "reason" not in arrays:  # format 1 runs: reasons live in the contour groups or the summary
        arrays["reason"] = np.array(["" if ok else "flagged" for ok in arrays["ok"]], dtype=object)
    try:
        m_arrays, meas = s.read_group(f"measurements/{rid}")
    except SessionError:
        meas, m_arrays = {}, {}
    axis = time_axis(s, rid, meas)
    return {"rows": arrays, "attrs": attrs, "meas": meas, "meas_arrays": m_arrays, "axis": axis,
            "t_ms": axis.ms(arrays["frame"]), "volume": volume_data(s, rid, run)}


def _volume_figure(go, rec, d):
    v = d["volume"]
    ok, t_ms, vol, unit, V, Vs = v["ok"], v["t"], v["volume"], v["unit"], v["V_GT"], v["V_GT_std"]
    fig = go.Figure()
    if math.isfinite(V) and len(t_ms):
        lo, hi = float(np.nanmin(t_ms)), float(np.nanmax(t_ms))
        if math.isfinite(Vs):
            fig.add_trace(go.Scatter(x=[lo, hi, hi, lo], y=[V - Vs, V - Vs, V + Vs, V + Vs], fill="toself", mode="lines",
                                     fillcolor="rgba(120,120,120,0.25)", line={"width": 0}, hoverinfo="skip",
                                     name="V_GT +- std"))
        fig.add_trace(go.Scatter(x=[lo, hi], y=[V, V], mode="lines", line={"color": "grey", "dash": "dash"},
                                 name=f"V_GT = {_esc(volume_text(v['V_GT_mm3'], v['V_GT_std_mm3']))}"))
    fig.add_trace(go.Scatter(x=t_ms[ok], y=vol[ok], mode="lines+markers", marker={"size": 4},
                             name="reconstructed V_R", hovertemplate=f"t = %{{x:.3f}} ms<br>V = %{{y:.4g}} {unit}"))
    if v["true_volume"] is not None:
        fig.add_trace(go.Scatter(x=t_ms, y=v["true_volume"], mode="lines", line={"color": "black", "width": 1},
                                 name="true volume (simulation)"))
    if (~ok).any():
        finite = vol[ok][np.isfinite(vol[ok])]
        base = float(finite.min()) * 0.97 if len(finite) else (V if math.isfinite(V) else 0.0)
        fig.add_trace(go.Scatter(x=t_ms[~ok], y=np.full(int((~ok).sum()), base), mode="markers",
                                 marker={"symbol": "x", "color": "crimson", "size": 7}, name="flagged frame",
                                 text=[f"frame {int(f)}: {_esc(r)}"
                                       for f, r in zip(v["frame"][~ok], v["reason"][~ok])],
                                 hovertemplate="%{text}<extra></extra>"))
    if v["contact_t"] is not None:
        fig.add_vline(x=v["contact_t"], line={"color": "teal", "dash": "dot"}, annotation_text="contact")
    title = "volume over time" + ("" if v["contact_t"] is not None else f" ({NO_CONTACT_NOTE})")
    fig.update_layout(title=title, xaxis_title=v["label"], yaxis_title=f"volume ({unit})", height=360,
                      margin={"l": 60, "r": 20, "t": 40, "b": 40}, legend={"font": {"size": 10}})
    return fig


def _beta_figure(go, rec, d):
    """beta(t) and the contact angles side by side, each panel with its own legend."""
    from plotly.subplots import make_subplots

    beta = np.asarray(d["meas_arrays"].get("beta", np.zeros((0, 2))), float).reshape(-1, 2)
    ang = np.asarray(d["meas_arrays"].get("contact_angles_deg", np.zeros((0, 3))), float).reshape(-1, 3)
    if not len(beta) and not len(ang):
        return None
    axis = d["axis"]
    fig = make_subplots(rows=1, cols=2, subplot_titles=("spreading ratio beta", "contact angles"),
                        horizontal_spacing=0.12)
    if len(beta):
        fig.add_trace(go.Scatter(x=axis.ms(beta[:, 0]), y=beta[:, 1], mode="lines+markers", marker={"size": 3},
                                 name="beta = D / D0", legend="legend"), 1, 1)
    if len(ang):
        t = axis.ms(ang[:, 0])
        fig.add_trace(go.Scatter(x=t, y=ang[:, 1], mode="lines+markers", marker={"size": 3}, name="left",
                                 legend="legend2"), 1, 2)
        fig.add_trace(go.Scatter(x=t, y=ang[:, 2], mode="lines+markers", marker={"size": 3}, name="right",
                                 legend="legend2"), 1, 2)
    fig.update_xaxes(title_text=axis.label)
    fig.update_yaxes(title_text="beta (1)", row=1, col=1)
    fig.update_yaxes(title_text="angle (deg)", row=1, col=2)
    # one horizontal legend under each panel, centred on it (paper coordinates of the panel domains)
    box = {"font": {"size": 10}, "orientation": "h", "xanchor": "center", "yanchor": "top", "y": -0.3}
    fig.update_layout(height=350, margin={"l": 60, "r": 20, "t": 40, "b": 80}, showlegend=True,
                      legend={**box, "x": sum(fig.layout.xaxis.domain) / 2},
                      legend2={**box, "x": sum(fig.layout.xaxis2.domain) / 2})
    return fig


def _t_name(d, k: int) -> str:
    """Row `k`'s time on the one axis as a short text ("0.200 ms"; "3 frames" without a frame rate)."""
    t = float(d["t_ms"][k])
    return f"{t:.3f} ms" if d["axis"].fps > 0 else f"{t:g} frames"


def _t_prefix(d) -> str:
    """The slider's and captions' word for the time axis: "t after contact: " (or "after trigger")."""
    return "t after contact: " if d["axis"].after_contact else "t after trigger: "


def _t_caption(d, k: int) -> str:
    return _t_prefix(d).replace(": ", " = ") + _t_name(d, k)


def _pick(indices: np.ndarray, count: int) -> np.ndarray:
    if len(indices) <= count:
        return indices
    return indices[np.unique(np.linspace(0, len(indices) - 1, count).round().astype(int))]


def _png_data_uri(img: np.ndarray) -> str:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise LabkitError("cannot encode a frame as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()


def _strip(s: Session, rec: dict, rid: str, run: str, d) -> str:
    """Camera frames with the in-plane contour drawn over them, as <figure> elements."""
    import cv2

    from ..analysis.session_ops import open_export

    geom = d["attrs"].get("geometry")
    rows = d["rows"]
    ok_idx = np.flatnonzero(rows["ok"].astype(bool))
    if not len(ok_idx):
        return "<p>No reconstructed frame to show.</p>"
    if not geom:
        return "<p>This run stored no crop geometry (written before format 2); run 'labkit reprocess' for overlays.</p>"
    try:
        export = open_export(s, rec["id"])
    except LabkitError as exc:
        return f"<p>Camera frames unavailable: {_esc(exc)}</p>"
    out, bar_mm = [], None
    for k in _pick(ok_idx, STRIP_FRAMES):
        fr = int(rows["frame"][k])
        frame = np.asarray(export[fr], np.float32)
        if frame.ndim == 2:
            frame = np.repeat(frame[..., None], 3, -1)
        top = float(np.percentile(frame, 99.5)) or 1.0
        img = (frame / top * 255).clip(0, 255).astype(np.uint8)
        zoom = max(1, math.ceil(THUMB_HEIGHT_PX / img.shape[0]))
        img = np.ascontiguousarray(np.repeat(np.repeat(img, zoom, 0), zoom, 1))
        px = contour_in_frame(s, rid, run, fr, geom)
        if px is None:
            continue
        if len(px):
            sub = 8  # sub-pixel drawing (cv2 shift bits 3); pixel centres at (i + 0.5) * zoom
            lines = [np.round(((p + 0.5) * zoom - 0.5) * sub).astype(np.int32) for p in px]
            cv2.polylines(img, lines, False, CONTOUR_RGB, max(1, zoom // 2), cv2.LINE_AA, shift=3)
        bar_mm = scale_bar(img, float(geom["mm_per_px"]) / zoom)
        out.append(f'<figure><img alt="frame {fr}" src="{_png_data_uri(img)}"><figcaption>frame {fr}, '
                   f'{_esc(_t_caption(d, k))}</figcaption></figure>')
    if not out:
        return "<p>No stored contour for the reconstructed frames.</p>"
    legend = ('<p class="meta"><span style="color:#ffd200;background:#333;padding:0 4px">&#9472;&#9472;</span> '
              "the reconstruction's in-plane contour (its section through the drop's axis, in the camera "
              f"frame's pixels); white bar: {bar_mm:g} mm</p>")
    return '<div class="strip">' + "".join(out) + "</div>" + legend


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A coarser copy of a triangle mesh with at most `max_faces` faces, by vertex clustering: the
    vertices (V, 3) in each cube of a grid are merged into their mean and faces (F, 3) that collapse
    are dropped, so the surface keeps no holes (dropping every k-th face instead leaves holes, and a
    mesh with holes shades as scales); area and volume stay within a fraction of a percent, though
    a merged cube can join two sheets at a point (not a manifold there). The cube's edge starts at
    the mean edge length x sqrt(F / max_faces) and grows by 1.15x until the face count fits.
    Returns (vertices (V', 3), faces (F', 3))."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) <= max_faces:
        return v, f
    edge = float(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()) or 1e-6
    edge *= math.sqrt(len(f) / max_faces)
    while True:
        cell = np.floor((v - v.min(0)) / edge).astype(np.int64)
        n = cell.max(0) + 1
        _, inv = np.unique((cell[:, 0] * n[1] + cell[:, 1]) * n[2] + cell[:, 2], return_inverse=True)
        inv = inv.ravel()
        g = inv[f]
        keep = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
        g = g[keep]
        if len(g):  # one copy of each triangle, whatever its winding start
            o = np.sort(g, axis=1)
            m = int(inv.max()) + 1
            _, first = np.unique((o[:, 0] * m + o[:, 1]) * m + o[:, 2], return_index=True)
            g = g[np.sort(first)]
        if len(g) <= max_faces:
            counts = np.bincount(inv)
            nv = np.stack([np.bincount(inv, weights=v[:, i]) for i in range(3)], 1) / counts[:, None]
            used = np.unique(g)
            remap = np.full(len(nv), -1, np.int64)
            remap[used] = np.arange(len(used))
            return nv[used], remap[g]
        edge *= 1.15


CONTOUR_RGB = (255, 210, 0)  # the contour over the camera frames


def scale_bar(img: np.ndarray, mm_per_px: float) -> float:
    """Draw a scale bar into the lower right of an RGB image (H, W, 3) uint8, in place: white with
    a black outline, its length a round number of mm (1, 2 or 5 x 10^k) near a quarter of the
    width, labelled. Returns that length in mm."""
    import cv2

    h, w = img.shape[:2]
    length = scale_bar_mm(0.25 * w * mm_per_px)
    n = max(1, int(round(length / mm_per_px)))
    x1, y = w - max(4, w // 30), h - max(6, h // 20)
    x0, t = x1 - n, max(2, h // 80)
    cv2.rectangle(img, (x0 - 1, y - t - 1), (x1 + 1, y + t + 1), (0, 0, 0), -1)
    cv2.rectangle(img, (x0, y - t), (x1, y + t), (255, 255, 255), -1)
    label = f"{length:g} mm"
    scale = max(0.35, h / 600)
    (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    org = (x1 - tw, y - t - 4)
    cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return length


def _mesh_arrays(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    import trimesh

    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception:  # an unreadable or missing mesh file: that frame is left out of the 3D view
        return None
    faces = np.asarray(m.faces)
    if not len(faces):
        return None
    vertices, faces = decimate(np.asarray(m.vertices), faces, MAX_FACES)
    return vertices.astype(np.float32), faces.astype(np.int32)


def _surface_figure(go, s: Session, rid: str, run: str, d):
    """Mesh3d of the reconstructed surface; a slider steps through time (plotly animation frames)."""
    rows = d["rows"]
    ok_idx = np.flatnonzero(rows["ok"].astype(bool))
    stored = s.section_meshes(f"reconstruction/{rid}/{run}")
    meshes = [(k, s.resolve(stored[int(rows["frame"][k])])) for k in ok_idx if int(rows["frame"][k]) in stored]
    meshes = [meshes[i] for i in _pick(np.arange(len(meshes)), MAX_3D_FRAMES)] if meshes else []
    data = [(k, arr) for k, p in meshes if (arr := _mesh_arrays(p)) is not None]
    if not data:
        return None
    allv = np.concatenate([v for _, (v, _) in data])
    lo, hi = allv.min(0), allv.max(0)

    def trace(v, fa):
        return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=fa[:, 0], j=fa[:, 1], k=fa[:, 2], color="#4a90d9",
                         opacity=1.0, flatshading=False, lighting={"ambient": 0.45, "diffuse": 0.8, "specular": 0.3},
                         name="surface")

    # the substrate: a grey square at z = 0 over the surface's extent plus a quarter on each side
    # (the second trace; the slider's frames replace only the first)
    pad = 0.25 * float(max(hi[0] - lo[0], hi[1] - lo[1]))
    (x0, y0), (x1, y1) = lo[:2] - pad, hi[:2] + pad
    lo[:2], hi[:2] = (x0, y0), (x1, y1)
    plane = go.Mesh3d(x=[x0, x1, x1, x0], y=[y0, y0, y1, y1], z=[0.0] * 4, i=[0, 0], j=[1, 2], k=[2, 3],
                      color="#b8b8b8", opacity=0.6, flatshading=True, hoverinfo="skip", name="substrate (z = 0)")
    names = [_t_name(d, k) for k, _ in data]
    frames = [go.Frame(data=[trace(v, fa)], name=n, traces=[0]) for (k, (v, fa)), n in zip(data, names)]
    steps = [{"method": "animate", "label": n,
              "args": [[n], {"mode": "immediate", "frame": {"duration": 0, "redraw": True}, "transition": {"duration": 0}}]}
             for n in names]
    fig = go.Figure(data=[trace(*data[0][1]), plane], frames=frames)
    fig.update_layout(
        title="reconstructed surface (mm; x right, y away from the camera, z up)", height=520,
        margin={"l": 0, "r": 0, "t": 40, "b": 10},
        scene={"xaxis": {"range": [float(lo[0]), float(hi[0])], "title": "x (mm)"},
               "yaxis": {"range": [float(lo[1]), float(hi[1])], "title": "y (mm)"},
               "zaxis": {"range": [0.0, float(hi[2])], "title": "z (mm)"}, "aspectmode": "data"},
        # the padding keeps the first and last tick labels inside the figure
        sliders=[{"active": 0, "currentvalue": {"prefix": _t_prefix(d)}, "steps": steps,
                  "pad": {"t": 10, "b": 10, "l": 40, "r": 40}, "x": 0.04, "len": 0.92}])
    return fig


# ------------------------------------------------------------------ the page
_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.5em auto;max-width:1200px;color:#222}
h1{font-size:1.5em} h2{font-size:1.2em;margin-top:2em;border-bottom:1px solid #ccc} h3{font-size:1.05em}
table{border-collapse:collapse;margin:0.5em 0} td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3} td.l,th.l{text-align:left} .bad{color:#b00;font-weight:bold} .good{color:#070}
.strip{display:flex;flex-wrap:wrap;gap:8px} .strip figure{margin:0} .strip img{height:240px}
figcaption{font-size:0.8em;color:#555} .meta{color:#555;font-size:0.9em}
"""


_SCRIPT = re.compile(r"<script\b[^>]*>(.*?)</script\s*>", re.S | re.I)


def _csp(page: str) -> str:
    """The page's Content-Security-Policy: scripts only the inline ones in `page` (each by the
    SHA-256 of its exact text, so no other inline script, event-handler attribute, javascript: URL
    or script file runs), inline styles (plotly sets its own), images only as data: URIs, and
    nothing fetched. plotly.js renders under it without 'unsafe-eval'."""
    hashes = dict.fromkeys("'sha256-" + base64.b64encode(hashlib.sha256(body.encode("utf-8")).digest()).decode() + "'"
                           for body in _SCRIPT.findall(page))
    scripts = " ".join(hashes) or "'none'"
    return (f"default-src 'none'; script-src {scripts}; "
            "style-src 'unsafe-inline'; img-src data:; base-uri 'none'; form-action 'none'")


def _status(r: dict) -> str:
    if r.get("complete"):
        return '<span class="good">complete</span>'
    bits = [f"{_esc(r['frames_stored'])} of {_esc(r['frames_expected'])} frames stored"]
    if r.get("partial_frames"):
        bits.append(f"{len(r['partial_frames'])} partial")
    return f'<span class="bad">incomplete: {", ".join(bits)}</span>'


def _group_table(groups: list[dict]) -> str:
    head = ("<tr><th class=l>model</th><th class=l>substrate</th><th>alpha (deg)</th><th>recordings</th>"
            "<th>delta_V (%)</th><th>sigma_V (%)</th><th>3D-IoU</th><th class=l>status</th></tr>")
    body = []
    for g in groups:
        st = ('<span class="good">complete</span>' if g["complete"]
              else f'<span class="bad">{_esc(g["incomplete_recordings"])} incomplete</span>')
        body.append(f"<tr><td class=l>{_esc(g['variant'])}</td><td class=l>{_esc(g['substrate'])}"
                    f"</td><td>{_fmt(g['alpha_deg'], 1, 0)}</td><td>{_esc(g['recordings'])}</td>"
                    f"<td>{_fmt(g['delta_V'], 100)}</td><td>{_fmt(g['sigma_V'], 100)}</td>"
                    f"<td>{_fmt(g['mean_iou'], 1, 4)}</td><td class=l>{st}</td></tr>")
    return "<table>" + head + "".join(body) + "</table>"


def _pm(g: dict, q: str, scale: float = 1.0, digits: int = 3) -> str:
    """A group's quantity `q` as "mean ± std (n)" for the page ("n/a" where no recording knows it)."""
    if not g[f"{q}_n"]:
        return "n/a"
    return f"{_fmt(g[f'{q}_mean'], scale, digits)} ± {_fmt(g[f'{q}_std'], scale, digits)} ({_esc(g[f'{q}_n'])})"


#: the campaign table's columns on the page: (header, quantity, scale, digits)
_CAMPAIGN_COLUMNS = (("beta_max", "beta_max", 1, 3), ("t_max (ms)", "t_max_ms", 1, 3),
                     ("beta_x / beta_y", "anisotropy", 1, 3), ("theta_adv (deg)", "theta_adv_deg", 1, 1),
                     ("theta_rec (deg)", "theta_rec_deg", 1, 1), ("delta_V (%)", "delta_V", 100, 2),
                     ("sigma_V (%)", "sigma_V", 100, 2))


def _campaign_table(groups: list[dict]) -> str:
    head = ("<tr><th class=l>model</th><th class=l>substrate</th><th>alpha (deg)</th><th>recordings</th>"
            + "".join(f"<th>{_esc(h)}</th>" for h, *_ in _CAMPAIGN_COLUMNS) + "<th class=l>outcomes</th></tr>")
    body = []
    for g in groups:
        body.append(f"<tr><td class=l>{_esc(g['variant'])}</td><td class=l>{_esc(g['substrate'])}</td>"
                    f"<td>{_fmt(g['alpha_deg'], 1, 0)}</td><td>{_esc(g['recordings'])}</td>"
                    + "".join(f"<td>{_pm(g, q, k, n)}</td>" for _, q, k, n in _CAMPAIGN_COLUMNS)
                    + f"<td class=l>{_esc(g['outcomes'])}</td></tr>")
    return '<table class="campaign">' + head + "".join(body) + "</table>"


def _orientation_figure(go, groups: list[dict]):
    """beta_max and beta_x/beta_y against alpha, one line per (model, substrate), the std as error
    bars; None when no group has a known orientation and a value."""
    from plotly.subplots import make_subplots

    known = [g for g in groups if g["alpha_deg"] is not None]
    if not any(g["beta_max_n"] or g["anisotropy_n"] for g in known):
        return None
    fig = make_subplots(rows=1, cols=2, subplot_titles=("maximum spreading beta_max", "anisotropy beta_x / beta_y"),
                        horizontal_spacing=0.12)
    lines = sorted({(g["variant"], g["substrate"]) for g in known})
    for i, (variant, sub) in enumerate(lines):
        gs = sorted((g for g in known if (g["variant"], g["substrate"]) == (variant, sub)), key=lambda g: g["alpha_deg"])
        name = _esc(sub or "substrate ?") + (f" ({_esc(variant)})" if len({v for v, _ in lines}) > 1 else "")
        colour = _COLOURS[i % len(_COLOURS)]
        for col, q in ((1, "beta_max"), (2, "anisotropy")):
            x = [g["alpha_deg"] for g in gs]
            y = [g[f"{q}_mean"] for g in gs]
            err = [g[f"{q}_std"] if math.isfinite(g[f"{q}_std"]) else 0.0 for g in gs]
            text = [f"± {_fmt(g[f'{q}_std'], 1, 3)} (std), n = {g[f'{q}_n']}" for g in gs]
            fig.add_trace(go.Scatter(x=x, y=y, error_y={"type": "data", "array": err, "visible": True},
                                     mode="lines+markers", name=name, legendgroup=name, showlegend=col == 1,
                                     line={"color": colour}, text=text,
                                     hovertemplate="alpha = %{x:g} deg<br>%{y:.3f} %{text}<extra>" + name
                                     + "</extra>"), 1, col)
    fig.add_hline(y=1.0, line={"color": "grey", "dash": "dot", "width": 1}, row=1, col=2)
    fig.update_xaxes(title_text="orientation alpha (deg)", tickvals=sorted({g["alpha_deg"] for g in known}))
    fig.update_yaxes(title_text="beta_max (1)", row=1, col=1)
    fig.update_yaxes(title_text="beta_x / beta_y (1)", row=1, col=2)
    fig.update_layout(height=360, margin={"l": 60, "r": 20, "t": 40, "b": 40}, legend={"font": {"size": 10}})
    return fig


_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def _campaign_section(go, figs: "_Figures", sessions: list[Session], run: str | None) -> list[str]:
    """The campaign table and the comparison across orientations, as HTML parts."""
    from .tables import recording_rows, table

    parts = ["<h2>Spreading and contact angles per substrate and orientation</h2>"]
    try:
        groups = table(recording_rows(sessions, run))
    except SessionError as exc:
        return parts + [f"<p>{_esc(exc)}</p>"]
    parts.append("<p class=meta>mean ± sample std (n recordings where known) over the repetitions of each "
                 "substrate and orientation; beta_x / beta_y = beta_x_max / beta_y_max (x across the camera "
                 "axis, y along it); theta_adv, theta_rec: contact angles while the contact line advances, "
                 "recedes.</p>")
    parts.append(_campaign_table(groups))
    fig = _orientation_figure(go, groups)
    if fig is not None:
        parts.append("<h3>comparison across orientations</h3>" + figs.div(fig))
        if any(g["alpha_deg"] is None for g in groups):
            parts.append("<p class=meta>groups of unknown orientation are in the table, not in the plot.</p>")
    return parts


def write_html(sessions: list[Session] | Session, out: str | Path, run: str | None = None) -> Path:
    """Write the campaign page for `sessions` to `out` (one file); returns its path."""
    go = _plotly()
    sessions = [sessions] if isinstance(sessions, Session) else list(sessions)
    rows = [r for s in sessions for r in collect(s, run)]
    if not rows:
        names = ", ".join(str(s.path) for s in sessions)
        raise SessionError(f"{names}: no reconstruction runs with sequence metrics; run 'labkit reprocess' "
                           "or 'labkit reconstruct'")
    groups = group(rows)
    figs = _Figures()
    parts = [f"<h1>Campaign report</h1><p class=meta>{len(sessions)} session(s), {len(rows)} reconstruction run(s); "
             f"written {_dt.datetime.now().astimezone().isoformat(timespec='seconds')} by labkit {__version__}. "
             "delta_V = |V_GT - mean V| / V_GT, sigma_V = std(V) / V_GT over the reconstructed frames.</p>",
             "<h2>Per substrate and orientation</h2>", _group_table(groups),
             *_campaign_section(go, figs, sessions, run)]
    by_path = {str(s.path): s for s in sessions}
    for r in rows:
        s = by_path[r["session"]]
        rec = s.recording(r["recording"])
        d = _run_data(s, r["recording"], r["run"])
        parts.append(f"<h2>{_esc(s.path.name)} / {_esc(r['recording'])} ({_esc(str(r['substrate']) or 'substrate ?')}, "
                     f"alpha {_fmt(r['alpha_deg'], 1, 0)} deg)</h2>"
                     f"<p class=meta>run {_esc(r['run'])}; {_status(r)}; {_esc(r['frames_ok'])} frames reconstructed; "
                     f"V_GT {_esc(volume_text(d['volume']['V_GT_mm3'], d['volume']['V_GT_std_mm3']))}; "
                     f"delta_V {_fmt(r['delta_V'], 100)} %, sigma_V {_fmt(r['sigma_V'], 100)} %, "
                     f"3D-IoU {_fmt(r['mean_iou'], 1, 4)}; export {_esc(rec.get('header_path', ''))}</p>")
        parts.append(figs.div(_volume_figure(go, rec, d)))
        flagged = [(int(f), str(x)) for f, x, ok in zip(d["rows"]["frame"], d["rows"]["reason"], d["rows"]["ok"]) if not ok]
        if flagged:
            reasons: dict[str, list[int]] = {}
            for f, x in flagged:
                reasons.setdefault(x, []).append(f)
            parts.append("<p class=meta>flagged: " + "; ".join(
                f"{_esc(x)} ({len(v)} frames: {v[0]}-{v[-1]})" for x, v in reasons.items()) + "</p>")
        bf = _beta_figure(go, rec, d)
        parts.append(figs.div(bf) if bf is not None else "<p>No beta(t) or contact angles measured.</p>")
        parts.append("<h3>in-plane contour over the camera frames</h3>" + _strip(s, rec, r["recording"], r["run"], d))
        sf = _surface_figure(go, s, r["recording"], r["run"], d)
        parts.append('<div class="surface3d">' + figs.div(sf) + "</div>" if sf is not None else
                     "<p>No meshes stored for this run (reprocess with meshes for the 3D view).</p>")
    head = f"<title>labkit campaign report</title><style>{_CSS}</style></head><body>"
    body = head + "\n".join(parts) + "</body></html>"
    # a browser reads CR LF and CR as LF before it hashes a script; the file holds what it hashes
    body = body.replace("\r\n", "\n").replace("\r", "\n")
    # the charset comes first (it must lie in the first 1024 bytes; it runs nothing), then the
    # policy, before any element it governs
    page = ('<!DOCTYPE html><html lang=en><head><meta charset=utf-8>'
            f'<meta http-equiv="Content-Security-Policy" content="{_esc(_csp(body))}">' + body)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, page)
    return out
