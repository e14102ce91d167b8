"""Benchmark: falling drops that nobody rendered for labkit, reconstructed with the bundled models.

Frames are drawn by a few lines of independent numpy (not labkit's renderer): a spheroid's
silhouette as exact pixel coverage (8x8 supersampling), uniformly dark (a diffuse backlight),
optionally with a small bright centre spot, over a dark substrate band, plus Gaussian read noise.
Each sequence: one frame with the drop above the view, falling frames in which the drop
oscillates between aspect (height / width) 0.8 and 1.2 at constant volume, then two frames of a
resting hemisphere of the same volume. Cameras: mono 12-bit exports written with labkit's Photron
writer, mono 8-bit PNG folders (labkit.io.images), colour 12-bit exports (the backlight seen
through a crosstalk column). E reconstructs mono, C colour; with and without carving.

Also: a mirror-substrate and a grey-edge sequence (the substrate line found with no options,
error against the drawn line), and a drop too small for its pixels (must be flagged, not
reconstructed). For comparison, the pipeline as it was before: the model's fixed 4.8 mm view and
no carving (E on mono), at 0.3, 1 and 4 mm ("fixedview_nocarve").

Reported per sequence: volume error of every fully visible falling frame against the drawn
volume (target: within 3 %), V_GT error, the sessile frames' error, flagged and suspect frames.

    python benchmarks/bench_foreign_frames.py [--quick] [--resolution 128] [--only NAME_PART] [--out JSON]

writes benchmarks/results/foreign_frames.json.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).parent


# ---------------------------------------------------------------- independent drawing (numpy only)

def coverage(H, W, cx, cy, a, b, ss=8):
    """Fraction of each pixel inside the ellipse ((x-cx)/a)^2 + ((y-cy)/b)^2 <= 1 (pixel centres at integers)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    y = (np.arange(H)[:, None] + o[None, :]).ravel()
    x = (np.arange(W)[:, None] + o[None, :]).ravel()
    inside = ((x[None, :] - cx) / a) ** 2 + ((y[:, None] - cy) / b) ** 2 <= 1.0
    return inside.reshape(H, ss, W, ss).mean((1, 3))


def hemisphere_cover(H, W, cx, line, R, ss=8):
    """Coverage of a hemisphere of radius R px standing on row `line` (its flat side down)."""
    c = coverage(H, W, cx, line, R, R, ss)
    rows = (np.arange(H)[:, None] + (np.arange(ss) + 0.5)[None, :] / ss - 0.5).ravel()
    above = (rows < line).reshape(H, ss).mean(1)
    return np.minimum(c, above[:, None])  # rows crossing the line: only their part above it


def draw_frame(H, W, cover, line, bg, dark, substrate="dark", spot=None, rng=None, noise=0.004, mirror_cover=None):
    img = bg - (bg - dark) * cover
    if spot is not None:
        img = np.maximum(img, spot)
    rows = np.arange(H)[:, None] * np.ones((1, W))
    below = np.clip(rows + 0.5 - line, 0, 1)  # share of each pixel below the line
    if substrate == "dark":
        img = img * (1 - below) + dark * below
    elif substrate == "grey":
        img = img * (1 - below) + 0.55 * bg * below
    elif substrate == "mirror":
        refl = 0.9 * (bg - (bg - dark) * (mirror_cover if mirror_cover is not None else 0))
        img = img * (1 - below) + refl * below
    if rng is not None:
        img = img + rng.normal(0, noise * bg, img.shape)
    return img


def falling_sequence(D0_mm, mm_per_px, H, W, line, n_fall=6, spot=False, substrate="dark", seed=0):
    """(frames float (n, H, W) in [0, 1] of full scale, info per frame) of one falling drop."""
    rng = np.random.default_rng(seed)
    R = 0.5 * D0_mm / mm_per_px  # equivalent radius, px
    V_px = 4 / 3 * math.pi * R ** 3
    cx = W / 2 + 0.37
    bg, dark = 0.75, 0.012
    frames, info = [], []
    frames.append(draw_frame(H, W, np.zeros((H, W)), line, bg, dark, substrate, rng=rng))
    info.append({"kind": "empty"})
    # falling, inside the model's view (which reaches ~2.1 D0 above the substrate): centre from 2.9 R
    # to 1.4 R above the line, aspect 0.8..1.2 at constant volume
    for k, cy in enumerate(np.linspace(line - 2.9 * R, line - 1.4 * R, n_fall)):
        asp = 1.0 + 0.2 * math.sin(2 * math.pi * k / 4.0 + 0.4)
        a = R / asp ** (1 / 3)
        b = a * asp
        cov = coverage(H, W, cx, cy, a, b)
        mir = coverage(H, W, cx, 2 * line - cy, a, b) if substrate == "mirror" else None
        sp = None
        if spot:
            sc = coverage(H, W, cx, cy, 0.18 * a, 0.18 * b)
            sp = np.where(sc > 0, bg * 0.2 + 0.6 * bg * sc, 0)
        frames.append(draw_frame(H, W, cov, line, bg, dark, substrate, sp, rng, mirror_cover=mir))
        info.append({"kind": "falling", "aspect": asp, "volume_px3": V_px, "bottom_row": cy + b})
    Rh = (3 * V_px / (2 * math.pi)) ** (1 / 3)
    for _ in range(2):
        cov = hemisphere_cover(H, W, cx, line, Rh)
        frames.append(draw_frame(H, W, cov, line, bg, dark, substrate, None, rng))
        info.append({"kind": "sessile", "volume_px3": V_px})
    return np.clip(np.stack(frames), 0, 1), info


# ---------------------------------------------------------------- writing exports

CROSS_BLUE = np.array([0.025, 0.10, 1.0])  # an imagined colour camera's response to the blue backlight


def write_export(folder: Path, name: str, frames01, camera: str, fps: float) -> Path:
    from labkit.io import images, photron

    if camera == "mono12":
        arr = np.round(frames01 * 4095).astype(np.uint16)
        return photron.write(folder / name, arr, fps=fps, bit_depth=12)
    if camera == "colour12":
        rgb = frames01[..., None] * CROSS_BLUE[None, None, None, :] + 0.012 * (1 - CROSS_BLUE)[None, None, None, :]
        arr = np.round(np.clip(rgb, 0, 1) * 4095).astype(np.uint16)
        return photron.write(folder / name, arr, fps=fps, bit_depth=36)
    if camera == "mono8":
        d = folder / name
        d.mkdir()
        for i, f in enumerate(frames01):
            cv2.imwrite(str(d / f"img{i + 1}.png"), np.round(f * 255).astype(np.uint8))
        images.write_sidecar(d, fps)
        return d
    raise ValueError(camera)


# ---------------------------------------------------------------- one sequence

def run_case(tmp: Path, case: dict, resolution: int, models: dict) -> dict:
    from labkit.io import recording
    from labkit.recon.options import ReconOptions
    from labkit.recon.pipeline import reconstruct_recording

    D0, mpp = case["D0_mm"], case["mm_per_px"]
    H, W = case["size"]
    line = H - 0.22 * H + 0.3
    frames, info = falling_sequence(D0, mpp, H, W, line, spot=case.get("spot", False),
                                    substrate=case.get("substrate", "dark"), seed=case.get("seed", 0))
    name = case['name'].replace('.', 'p')  # a dot would read as a file suffix
    hp = write_export(tmp, name, frames, case["camera"], fps=case.get("fps", 4000.0))
    rec = recording.open(hp)
    variant = "C" if case["camera"].startswith("colour") else "E"
    T = None
    if variant == "C":
        T = np.array([[1.0, 0.10, CROSS_BLUE[0]], [0.12, 1.0, CROSS_BLUE[1]], [0.02, 0.09, CROSS_BLUE[2]]])
    t0 = time.perf_counter()
    opts = ReconOptions(resolution=resolution, carve=case.get("carve", True), scale_free=case.get("scale_free", True))
    res = reconstruct_recording(rec, models[variant], mpp, opts, crosstalk=T)
    secs = time.perf_counter() - t0
    true_V = info[1]["volume_px3"] * mpp ** 3
    rows = []
    for fr, inf in zip(res.frames, info):
        err = (fr.volume_mm3 / true_V - 1) if fr.ok else float("nan")
        rows.append({"frame": fr.index, "kind": inf["kind"], "ok": fr.ok, "reason": fr.reason,
                     "volume_error": err, "checks": fr.checks, **fr.checks_values})
    fall = [r["volume_error"] for r in rows if r["kind"] == "falling" and r["ok"]]
    sess = [r["volume_error"] for r in rows if r["kind"] == "sessile" and r["ok"]]
    m = res.measurement
    out = {**{k: v for k, v in case.items()}, "variant": variant, "D0_px": D0 / mpp,
           "line_true": line, "line_found": float(res.line.row_at(W / 2)), "line_kind": res.line.kind,
           "view_mm": res.setup["view"]["fov_mm"], "size_problem": res.setup["size_problem"],
           "V_GT_error": (m.V_GT_mm3 / true_V - 1) if m else float("nan"),
           "falling_ok": len(fall), "falling_n": sum(1 for r in rows if r["kind"] == "falling"),
           "falling_mean_abs_error": float(np.mean(np.abs(fall))) if fall else float("nan"),
           "falling_max_abs_error": float(np.max(np.abs(fall))) if fall else float("nan"),
           "falling_within_3pct": int(sum(abs(e) <= 0.03 for e in fall)),
           "sessile_mean_error": float(np.mean(sess)) if sess else float("nan"),
           "suspect": int(sum(1 for r in rows if r["ok"] and r["checks"])), "seconds": secs, "frames": rows}
    return out


def line_case(tmp: Path, substrate: str, camera: str, seed: int) -> dict:
    """Substrate line with no options on a mirror / grey-edge sequence (detection only)."""
    from labkit.io import recording
    from labkit.recon.pipeline import calibrate

    H, W, mpp, D0 = 240, 300, 0.01, 1.2
    line = 180.37
    frames, _ = falling_sequence(D0, mpp, H, W, line, substrate=substrate, seed=seed)
    hp = write_export(tmp, f"line_{substrate}_{camera}", frames, camera, fps=4000.0)
    cal = calibrate(recording.open(hp), mpp, np.eye(3), require_measurement=False)
    got = float(cal.line.row_at(W / 2))
    return {"substrate": substrate, "camera": camera, "kind_found": cal.line.kind, "line_true": line,
            "line_found": got, "error_px": got - line, "confidence": cal.line.confidence,
            "note": cal.line.note}


def cases(quick: bool) -> list[dict]:
    geo = {0.3: (0.005, (200, 240)), 1.0: (0.012, (256, 320)), 2.0: (0.02, (256, 320)), 4.0: (0.03, (384, 448))}
    out = []
    for D0, (mpp, size) in geo.items():
        for cam in ("mono12", "mono8", "colour12"):
            if quick and cam != "mono12":
                continue
            out.append({"name": f"d{D0:g}_{cam}", "D0_mm": D0, "mm_per_px": mpp, "size": size, "camera": cam})
    extra_D0 = (1.0,) if quick else (1.0, 2.0)
    for D0 in extra_D0:
        mpp, size = geo[D0]
        out.append({"name": f"d{D0:g}_mono12_spot", "D0_mm": D0, "mm_per_px": mpp, "size": size, "camera": "mono12",
                    "spot": True})
        out.append({"name": f"d{D0:g}_mono12_nocarve", "D0_mm": D0, "mm_per_px": mpp, "size": size,
                    "camera": "mono12", "carve": False})
    if not quick:
        out.append({"name": "d2_colour12_nocarve", "D0_mm": 2.0, "mm_per_px": 0.02, "size": (256, 320),
                    "camera": "colour12", "carve": False})
        out.append({"name": "d1_mirror_mono8", "D0_mm": 1.0, "mm_per_px": 0.012, "size": (256, 320),
                    "camera": "mono8", "substrate": "mirror"})
    for D0 in (0.3, 1.0, 4.0):  # the pipeline as it was: the model's fixed 4.8 mm view, no carving
        mpp, size = geo[D0]
        out.append({"name": f"d{D0:g}_mono12_fixedview_nocarve", "D0_mm": D0, "mm_per_px": mpp, "size": size,
                    "camera": "mono12", "carve": False, "scale_free": False, "group": "before"})
    out.append({"name": "d0.2_too_small", "D0_mm": 0.2, "mm_per_px": 0.01, "size": (160, 200), "camera": "mono12"})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="mono 12-bit only, fewer extras")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--only", help="run only the sequences whose name contains this")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "foreign_frames.json")
    ap.add_argument("--model-C", default="bundled-C", help="model file (or bundled-C) for the colour frames")
    ap.add_argument("--model-E", default="bundled-E", help="model file (or bundled-E) for the mono frames")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from labkit.recon.infer import load_model

    models = {"C": load_model(args.model_C), "E": load_model(args.model_E)}
    results, lines = [], []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for k, (sub, cam) in enumerate((("mirror", "mono12"), ("mirror", "mono8"), ("grey", "mono12"),
                                        ("grey", "mono8"), ("dark", "mono8"))):
            lines.append(line_case(tmp, sub, cam, k))
        for c in [c for c in cases(args.quick) if not args.only or args.only in c["name"]]:
            r = run_case(tmp, c, args.resolution, models)
            results.append(r)
            print(f"{r['name']:<22} {r['variant']} D0 {r['D0_mm']:>4} mm {r['D0_px']:>5.0f} px  "
                  f"falling {r['falling_ok']}/{r['falling_n']} mean|dV| {100 * r['falling_mean_abs_error']:5.1f} % "
                  f"max {100 * r['falling_max_abs_error']:5.1f} %  V_GT {100 * r['V_GT_error']:+5.1f} %  "
                  f"sessile {100 * r['sessile_mean_error']:+6.1f} %  suspect {r['suspect']}  "
                  f"{r['size_problem'][:40]}", flush=True)
    print()
    print(f"{'substrate line (no options)':<30} {'kind':<8} {'error px':>9} {'confidence':>10}")
    for ln in lines:
        print(f"{ln['substrate'] + ' ' + ln['camera']:<30} {ln['kind_found']:<8} {ln['error_px']:>+9.3f} "
              f"{ln['confidence']:>10.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"resolution": args.resolution, "models": {"C": args.model_C, "E": args.model_E},
                                    "sequences": results, "lines": lines},
                                   indent=1, default=str))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
