"""Benchmark: accuracy of `labkit angles` (labkit.calib.angles) on drops of known contact angle.

Drops are drawn here with plain numpy, independently of labkit's renderer and of the module's
own Young-Laplace code: spherical caps (Bond number 0) and axisymmetric sessile Young-Laplace
profiles (Bond number beta = rho g b^2 / sigma, b the apex radius, 0.3 and 1) integrated with
scipy's solve_ivp, on a 5 x 5 supersampled 240 x 360 px grid, blurred (Gaussian), with noise,
quantised to 8 bits, standing on a tilted baseline over a dark band, a grey edge or a mirror.

For every method, true angle (20..160 deg), Bond number and condition the table shows the
largest |error| (deg) over both sides and the seeds; the JSON also has the mean (bias) and
each measurement. The baseline is found by the module (substrate detector) in every image.

    python benchmarks/bench_angles.py [--seeds 3] [--out benchmarks/results/angles.json]
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp
from scipy.ndimage import gaussian_filter

from labkit import jsonutil
from labkit.calib import angles

HERE = Path(__file__).parent
BG, DROP = 220.0, 30.0
ANGLES = (20, 40, 60, 90, 120, 140, 160)
BONDS = (0.0, 0.3, 1.0)
#: name -> substrate, tilt (deg), blur sigma (px), noise (grey levels of 255)
CONDITIONS = {
    "dark band, tilt 2, blur 1.2, noise 2": ("dark", 2.0, 1.2, 2.0),
    "dark band, tilt 1, blur 0.6, noise 1": ("dark", 1.0, 0.6, 1.0),
    "grey edge, tilt 3, blur 1.2, noise 2": ("grey", 3.0, 1.2, 2.0),
    "mirror, tilt 2, blur 1.2, noise 2": ("mirror", 2.0, 1.2, 2.0),
    "dark band, tilt 2, blur 1.5, noise 5": ("dark", 2.0, 1.5, 5.0),
}


def yl_profile(theta_deg: float, bond: float):
    """(depth below the apex, half-width) of a sessile Young-Laplace profile from the apex down to
    angle theta, in apex radii (arc-length ODE), and the total depth."""
    def f(s, y):
        x, z, phi = y
        return [np.cos(phi), np.sin(phi), 2.0 + bond * z - (np.sin(phi) / x if x > 0 else 1.0)]

    def reach(s, y):
        return y[2] - math.radians(theta_deg)
    reach.terminal = True
    sol = solve_ivp(f, (1e-6, 20.0), [1e-6, 0.0, 1e-6], events=reach, max_step=0.01, rtol=1e-10, atol=1e-12)
    return sol.y[1], sol.y[0], float(sol.y[1][-1])


def draw(theta, bond, radius_px, tilt_deg, substrate, blur, noise, seed, size=(240, 360), base_row=None):
    """8-bit image of a drop of angle theta (deg) with widest half-extent radius_px (px)."""
    H, W = size
    base_row = (H / 2 if substrate == "mirror" else 0.78 * H) if base_row is None else base_row
    ss = 5
    off = (np.arange(ss) + 0.5) / ss - 0.5
    R, C = np.meshgrid((np.arange(H)[:, None] + off).ravel(), (np.arange(W)[:, None] + off).ravel(), indexing="ij")
    t = math.radians(tilt_deg)
    dc, dr = C - W / 2, R - base_row
    u = dc * math.cos(t) + dr * math.sin(t)
    h = dc * math.sin(t) - dr * math.cos(t)
    if bond == 0.0:
        th = math.radians(theta)
        Rc = radius_px / (math.sin(th) if theta <= 90 else 1.0)
        hc = -Rc * math.cos(th)

        def inside(uu, hh):
            return (uu ** 2 + (hh - hc) ** 2 < Rc ** 2) & (hh > 0)
    else:
        z, x, depth = yl_profile(theta, bond)
        b = radius_px / x.max()

        def inside(uu, hh):
            return (hh > 0) & (np.abs(uu) < np.interp(depth * b - hh, z * b, x * b, right=-1.0))
    img = np.where(inside(u, h), DROP, BG)
    if substrate == "dark":
        img = np.where(h <= 0, DROP, img)
    elif substrate == "grey":
        img = np.where(h <= 0, 140.0, img)
    elif substrate == "mirror":
        img = np.where((h <= 0) & inside(u, -h), 50.0, img)
    img = gaussian_filter(img.reshape(H, ss, W, ss).mean(axis=(1, 3)), blur)
    img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def radius_for(theta, substrate):
    """Widest half-extent (px) that keeps the drop (and its reflection) inside the frame."""
    if theta < 120:
        return 80.0
    return 52.0 if substrate == "mirror" else 70.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "angles.json")
    a = ap.parse_args()
    rows, t0 = [], time.time()
    for cname, (sub, tilt, blur, noise) in CONDITIONS.items():
        for bond in BONDS:
            for theta in ANGLES:
                for seed in range(a.seeds):
                    img = draw(theta, bond, radius_for(theta, sub), tilt, sub, blur, noise, seed)
                    rec = {"condition": cname, "bond": bond, "theta_deg": theta, "seed": seed}
                    try:
                        line = angles.find_baseline([img])
                        res = angles.measure_angles(img, line)
                    except Exception as exc:  # noqa: BLE001 - a failure is a result here
                        rec["error"] = f"{type(exc).__name__}: {exc}"
                        rows.append(rec)
                        continue
                    rec["tilt_found_deg"] = line.tilt_deg
                    rec["baseline_kind"] = line.kind
                    rec["exclude_px"] = res["exclude_px"]
                    rec["methods"] = {m: {"left_err": r["left_deg"] - theta, "right_err": r["right_deg"] - theta,
                                          **({"bond_fit": r.get("bond")} if m == "young-laplace" else {})}
                                      for m, r in res["methods"].items()}
                    rows.append(rec)
    elapsed = time.time() - t0
    summary = {}
    for rec in rows:
        key = (rec["condition"], rec["bond"])
        for m in angles.METHODS:
            cell = summary.setdefault(key, {}).setdefault(m, {}).setdefault(rec["theta_deg"], [])
            if "error" in rec:
                cell.append(float("nan"))
            else:
                cell += [rec["methods"][m]["left_err"], rec["methods"][m]["right_err"]]
    head = f"{'condition':38s} {'Bo':>4s} {'method':14s}" + "".join(f"{t:>7d}" for t in ANGLES)
    print("max |error| (deg) over both sides and", a.seeds, "seeds; true angle in the header")
    print(head)
    print("-" * len(head))
    table = []
    for (cname, bond), per in summary.items():
        for m in angles.METHODS:
            vals = []
            for t in ANGLES:
                e = np.asarray(per[m][t], float)
                vals.append(float(np.max(np.abs(e))) if np.all(np.isfinite(e)) else float("nan"))
            table.append({"condition": cname, "bond": bond, "method": m,
                          "max_abs_err_deg": dict(zip(map(str, ANGLES), vals)),
                          "mean_err_deg": {str(t): float(np.nanmean(per[m][t])) if np.isfinite(per[m][t]).any()
                                           else float("nan") for t in ANGLES}})
            print(f"{cname:38s} {bond:4.1f} {m:14s}" + "".join(f"{v:7.2f}" if np.isfinite(v) else f"{'fail':>7s}"
                                                          for v in vals))
    failures = [r for r in rows if "error" in r]
    print(f"\n{len(rows)} images, {len(failures)} not measured, {elapsed:.0f} s "
          f"({elapsed / len(rows):.2f} s per image)")
    for r in failures[:10]:
        print(f"  not measured: {r['condition']}, Bo {r['bond']}, {r['theta_deg']} deg: {r['error']}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(jsonutil.dumps({
        "what": "contact-angle error (deg) of labkit.calib.angles on drawn drops of known angle",
        "image": "240 x 360 px, drop half-width 80 px (52-70 px above 120 deg), 8 bit, background 220, drop 30",
        "defaults": {"window_radii": angles.DEFAULT_WINDOW_RADII, "exclude": f"{angles.EXCLUDE_BLURS} x blur, "
                     f">= {angles.MIN_EXCLUDE_PX} px"},
        "seeds": a.seeds, "seconds": elapsed, "machine": platform.platform(),
        "table": table, "measurements": rows}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
