"""Benchmark: drops in free flight, 10 to 20 D0 above the substrate, drawn by independent numpy.

Frames are not labkit's renders: a spheroid's silhouette as exact pixel coverage (8 x 8
supersampling, computed only around the drop), uniformly dark on a bright backlight, with a small
bright centre (the backlight seen through the drop), over a dark substrate band, plus Gaussian
read noise; 12-bit mono Photron exports written with labkit's writer. Each sequence: three frames
of the falling drop with its lowest point 20, 15 and 10 D0 above the substrate line (aspect
height / width 0.85, 1.15 and 1.0 at constant volume), then one frame of a resting hemisphere of
the same volume. The bundled E model reconstructs them (resolution 128, carved).

Reported per frame: volume error against the drawn spheroid (target: within 3 %), the mesh's
lowest point against the drawn one, or the reason the frame was flagged. With `--before REV`
the same frames are also reconstructed by labkit as it was at git revision REV (`git archive`
into a temporary folder, run in a subprocess), so one run gives the table before and after.

    python benchmarks/bench_flight_frames.py [--before HEAD] [--only 0.3] [--out JSON]

writes benchmarks/results/flight_frames.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
ROOT = HERE.parent

#: (D0 mm, camera px across D0)
CASES = ((0.3, 30), (1.0, 50), (2.0, 100), (4.0, 200), (4.0, 40))
HEIGHTS_D0 = (20.0, 15.0, 10.0)  # the drop's lowest point above the substrate line, in D0
ASPECTS = (0.85, 1.15, 1.0)


# ---------------------------------------------------------------- independent drawing (numpy only)

def ellipse_cover(H, W, cx, cy, a, b, ss=8):
    """(H, W) fraction of each pixel inside ((x-cx)/a)^2 + ((y-cy)/b)^2 <= 1 (pixel centres at
    integers), computed only in the ellipse's bounding box."""
    out = np.zeros((H, W))
    r0, r1 = max(int(cy - b) - 2, 0), min(int(cy + b) + 3, H)
    c0, c1 = max(int(cx - a) - 2, 0), min(int(cx + a) + 3, W)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    y = (np.arange(r0, r1)[:, None] + o).ravel()[:, None]
    x = (np.arange(c0, c1)[:, None] + o).ravel()[None, :]
    inside = ((x - cx) / a) ** 2 + ((y - cy) / b) ** 2 <= 1.0
    out[r0:r1, c0:c1] = inside.reshape(r1 - r0, ss, c1 - c0, ss).mean((1, 3))
    return out


def hemisphere_cover(H, W, cx, line, R, ss=8):
    """Coverage of a hemisphere of radius R px standing on row `line` (flat side down)."""
    c = ellipse_cover(H, W, cx, line, R, R, ss)
    rows = (np.arange(H)[:, None] + (np.arange(ss) + 0.5)[None, :] / ss - 0.5).ravel()
    return np.minimum(c, (rows < line).reshape(H, ss).mean(1)[:, None])


def shadowgraph(cover, spot, line, rng, bg=0.75, dark=0.012, noise=0.004):
    """A frame in [0, 1] of full scale: backlight, drop coverage, bright centre, dark substrate."""
    H, W = cover.shape
    img = bg - (bg - dark) * cover
    img = np.maximum(img, spot)
    below = np.clip(np.arange(H)[:, None] + 0.5 - line, 0, 1) * np.ones((1, W))
    img = img * (1 - below) + dark * below
    return np.clip(img + rng.normal(0, noise * bg, img.shape), 0, 1)


def flight_sequence(d_px: float, seed: int = 0):
    """(frames (n, H, W) uint16 12-bit, per-frame info, line row) for a drop d_px across."""
    rng = np.random.default_rng(seed)
    R = d_px / 2
    above = max(HEIGHTS_D0) * d_px + 1.4 * d_px + 0.6 * d_px  # rows above the line
    band = max(30, int(0.1 * above))  # the substrate band: labkit's detector reads the bottom 4 % of rows
    H = int(math.ceil(above)) + band
    W = int(math.ceil(3 * d_px)) + 8
    line = H - band + 0.3
    cx = W / 2 + 0.37
    frames, info = [], []
    for h, asp in zip(HEIGHTS_D0, ASPECTS):
        a = R / asp ** (1 / 3)
        b = a * asp
        cy = line - h * d_px - b
        cov = ellipse_cover(H, W, cx, cy, a, b)
        sc = ellipse_cover(H, W, cx, cy, 0.18 * a, 0.18 * b)
        spot = np.where(sc > 0, 0.75 * (0.2 + 0.6 * sc), 0)
        frames.append(shadowgraph(cov, spot, line, rng))
        info.append({"kind": "falling", "height_D0": h, "aspect": asp, "bottom_above_line_px": h * d_px})
    Rh = R * 2 ** (1 / 3)
    frames.append(shadowgraph(hemisphere_cover(H, W, cx, line, Rh), np.zeros((H, W)), line, rng))
    info.append({"kind": "sessile", "height_D0": 0.0, "aspect": float("nan"), "bottom_above_line_px": 0.0})
    return np.round(np.stack(frames) * 4095).astype(np.uint16), info, line


# ---------------------------------------------------------------- one labkit (run in a subprocess)

def reconstruct_all(folder: Path, resolution: int, only: str | None) -> list[dict]:
    """Draw every case into `folder`, reconstruct it with the labkit on sys.path, one row per frame."""
    import torch
    import trimesh

    torch.set_num_threads(1)
    from labkit.io import photron
    from labkit.recon.infer import load_model
    from labkit.recon.options import ReconOptions
    from labkit.recon.pipeline import reconstruct_recording

    model = load_model("bundled-E")
    rows = []
    for D0, d_px in CASES:
        if only and only not in f"{D0:g}":
            continue
        mpp = D0 / d_px
        frames, info, line = flight_sequence(d_px, seed=int(d_px))
        name = f"d{D0:g}_{d_px}px".replace(".", "p")
        where = folder / f"{name}_{os.getpid()}"
        where.mkdir()
        hp = photron.write(where / name, frames, fps=4000.0, bit_depth=12)
        out = where / "meshes"
        res = reconstruct_recording(photron.open(hp), model, mpp, ReconOptions(resolution=resolution), out_dir=out)
        V = math.pi / 6 * D0 ** 3
        for fr, inf in zip(res.frames, info):
            low = float("nan")
            if fr.ok and fr.mesh_path:
                low = float(trimesh.load(fr.mesh_path).bounds[0, 2])
            rows.append({"D0_mm": D0, "px_across": d_px, "mm_per_px": mpp, **inf, "ok": fr.ok, "reason": fr.reason,
                         "volume_error": fr.volume_mm3 / V - 1 if fr.ok else float("nan"),
                         "lowest_mm": low, "lowest_true_mm": inf["bottom_above_line_px"] * mpp,
                         "checks": fr.checks, "seconds": fr.seconds})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def run_labkit(src: Path, folder: Path, resolution: int, only: str | None) -> list[dict]:
    """Run `reconstruct_all` in a subprocess that imports labkit from `src`."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    code = ("import json, sys; from pathlib import Path; sys.path.insert(0, %r); import bench_flight_frames as b; "
            "import labkit; assert Path(labkit.__file__).resolve().is_relative_to(Path(%r).resolve()), labkit.__file__; "
            "print(json.dumps(b.reconstruct_all(Path(%r), %d, %r)))") % (str(HERE), str(src), str(folder),
                                                                          resolution, only)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=str(folder), check=True, stdout=subprocess.PIPE,
                         text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(rows: list[dict], title: str) -> str:
    lines = [title, f"{'D0 mm':>6} {'height D0':>9} {'px across':>9} {'aspect':>6}  {'volume error':>12}  "
                    f"{'lowest mm (true)':>17}  flagged"]
    for r in rows:
        err = f"{100 * r['volume_error']:+.1f} %" if r["ok"] else "-"
        low = f"{r['lowest_mm']:.3f} ({r['lowest_true_mm']:.3f})" if r["ok"] else "-"
        lines.append(f"{r['D0_mm']:>6g} {r['height_D0']:>9g} {r['px_across']:>9d} {r['aspect']:>6.2f}  {err:>12}  "
                     f"{low:>17}  {r['reason']}")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", help="also reconstruct with labkit as at this git revision (e.g. HEAD)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--only", help="only the cases whose D0 (as written, e.g. 0.3) contains this")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "flight_frames.json")
    args = ap.parse_args()
    result = {"resolution": args.resolution}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        data = tmp / "data"
        data.mkdir()
        if args.before:
            src = tmp / "before"
            src.mkdir()
            arch = subprocess.run(["git", "-C", str(ROOT), "archive", args.before, "labkit"], check=True,
                                  stdout=subprocess.PIPE).stdout
            subprocess.run(["tar", "-x", "-C", str(src)], input=arch, check=True)
            result["before_rev"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", args.before], check=True,
                                                  stdout=subprocess.PIPE, text=True).stdout.strip()
            result["before"] = run_labkit(src, data, args.resolution, args.only)
        result["after"] = run_labkit(ROOT, data, args.resolution, args.only)
    if "before" in result:
        print(table(result["before"], f"before (labkit at {result['before_rev'][:9]})"))
        print()
    print(table(result["after"], "after (this working tree)"))
    fall = [r for r in result["after"] if r["kind"] == "falling"]
    ok = [r for r in fall if r["ok"] and abs(r["volume_error"]) <= 0.03]
    print(f"\nfalling frames within 3 %: {len(ok)}/{len(fall)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=str))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
