"""Benchmark: labkit's renderer against Mitsuba 3 (a physically based path tracer) on the same scenes.

Each scene (a drop shape, the rig's lights, the substrate) is rendered by labkit (noise-free
radiance, `--labkit-spp` samples per pixel, jittered in their cells) and by Mitsuba 3's `scalar_rgb` path tracer (needs no LLVM; `pip install
labkit[mitsuba]`), with one colour per light (red LED, green LED, blue backlight) so that each
channel holds one light's radiance. The Mitsuba scene is built independently of labkit's tracer:

- orthographic camera along +y over labkit's view, box pixel filter;
- the free surface a `dielectric` (water 1.333 in air) with Mitsuba's own smooth vertex normals;
  the wetted base a separate shape (the water-substrate interface): black diffuse where the
  substrate absorbs, a specular mirror of the substrate's reflectance otherwise;
- the substrate an opaque black box below z = 0 (its top a mirror of that reflectance);
- the lights one environment map (`_sky`): the parallel backlight along +y and the LEDs in their
  source directions, each with labkit's angular profile (Gaussian acceptance / divergence).

Glare points are detected per channel (labkit.synth.glare: regions above 10 % of the channel's
peak and above 1 % of the backlight, the backlight's only inside the silhouette less its edge
pixels, both images smoothed by 1 px, one threshold for both images) and each Mitsuba glare point
is paired with labkit's nearest, and each of labkit's with Mitsuba's nearest, the partner looked for
among the other image's points above half the threshold (hysteresis: a point at 11 % of the peak
in one renderer and 9 % in the other is one point, compared by position; the count with the same
threshold on both sides is printed too). Printed per scene and colour: the largest distance
(px) over the paired points above 10 % of the peak, unpaired points, and the blue energy ratio
labkit / Mitsuba inside the silhouette near the base (z < 0.25 mm) and over the whole silhouette.
Side-by-side PNGs go to benchmarks/results/mitsuba/, the table to benchmarks/results/mitsuba.json.

    python benchmarks/bench_mitsuba.py [--size 160] [--spp 1024] [--labkit-spp 256] [--scenes spheroid,...]
        [--reflectance 0.0,0.3] [--baseline 8150e3a]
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
import trimesh

from labkit.synth import impact, shapes
from labkit.synth.glare import glare_points, match
from labkit.synth.optics import Camera, RigOptics
from labkit.synth.render import crease_normals, render

HERE = Path(__file__).parent
BASE_BAND_MM = 0.25


def _tilted_ellipsoid() -> shapes.MeshShape:
    m = trimesh.creation.icosphere(subdivisions=5)
    m.apply_scale((1.15, 0.8, 0.95))
    R = trimesh.transformations.euler_matrix(math.radians(20), math.radians(-15), math.radians(35), "sxyz")
    m.apply_transform(R)
    m.apply_translation((0.1, 0.0, 1.6))
    return shapes.MeshShape(m, "tilted tri-axial ellipsoid 1.15 x 0.8 x 0.95 mm")


def scenes() -> dict:
    """name -> (shape, description). Times in s after first contact."""
    flat = impact.sequence_for("flat", U0_m_s=0.7)
    pdms = impact.sequence_for("PDMS", U0_m_s=0.7, alpha_deg=0.0)
    return {
        "spheroid": (shapes.Spheroid(1.1, 0.9, (0.0, 0.0, 1.5)), "spheroid a 1.1, b 0.9 mm above the substrate"),
        "ellipsoid": (_tilted_ellipsoid(), "tilted tri-axial ellipsoid above the substrate"),
        "spread_early": (flat.shape_at(0.6e-3), "flat SiOx, U0 0.7 m/s, t 0.6 ms (spreading)"),
        "spread_late": (flat.shape_at(1.8e-3), "flat SiOx, U0 0.7 m/s, t 1.8 ms (spreading)"),
        "receding": (pdms.shape_at(5.0e-3), "PDMS alpha 0, U0 0.7 m/s, t 5 ms (receding)"),
    }


def _sky(optics: RigOptics, width: int = 1440) -> np.ndarray:
    """The lights as one environment map: (H, W, 3) radiance over the directions light comes from.

    Mitsuba's envmap looks up a local direction d at u = atan2(d.x, -d.z) / 2 pi, v = acos(d.y) / pi;
    the map is turned by `_SKY_TURN` (local +z -> world +y) so that the backlight's direction lies
    on the equator, away from the poles. Each light is labkit's angular profile: the backlight a
    Gaussian of sigma `acceptance_deg` about +y, an LED one of sigma `divergence_deg / 2` about
    its source, 60 x its intensity (as labkit's glare points). 0.25 deg per pixel at width 1440.
    """
    H = width // 2
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(H) + 0.5) / H
    phi, th = np.meshgrid(2 * np.pi * u, np.pi * v)
    local = np.stack([np.sin(th) * np.sin(phi), np.cos(th), -np.sin(th) * np.cos(phi)], -1)
    world = np.stack([local[..., 0], local[..., 2], -local[..., 1]], -1)  # rotation about x by -90 deg
    sky = np.zeros((H, width, 3), np.float32)
    ang = np.degrees(np.arccos(np.clip(world[..., 1], -1, 1)))
    sky[..., 2] = optics.backlight * np.exp(-0.5 * (ang / optics.camera.acceptance_deg) ** 2)
    for k, light in enumerate(optics.lights[:2]):
        src = -np.asarray(light.direction, float)
        ang = np.degrees(np.arccos(np.clip(world @ src, -1, 1)))
        sky[..., k] = 60.0 * light.intensity * np.exp(-0.5 * (ang / (light.divergence_deg / 2)) ** 2)
    return sky


def _write_ply(path: Path, verts: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> None:
    """A PLY of the faces; with `normals` (one per vertex) Mitsuba shades with them, else with its own."""
    sub = trimesh.Trimesh(verts, faces, vertex_normals=normals, process=False)
    used = np.unique(faces)
    sub.update_vertices(np.isin(np.arange(len(verts)), used))  # Mitsuba warns on vertices without faces
    path.write_bytes(trimesh.exchange.ply.export_ply(sub, encoding="binary", vertex_normal=normals is not None))


def mitsuba_render(mesh: trimesh.Trimesh, optics: RigOptics, spp: int, tmp: Path, seed: int = 0,
                   our_normals: bool = False) -> np.ndarray:
    """(H, W, 3) radiance [red LED, green LED, backlight] from Mitsuba 3 scalar_rgb."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    T = mi.ScalarTransform4f
    cam = optics.camera
    fov = cam.width * cam.mm_per_px
    xc = cam.x0_mm + fov / 2
    zc = cam.z1_mm - cam.height * cam.mm_per_px / 2
    cn, wetted = crease_normals(mesh)
    if not optics.substrate:
        wetted[:] = False
    vn = None
    if our_normals:  # labkit's shading normals (one per vertex on the free surface)
        vn = np.zeros_like(mesh.vertices)
        vn[mesh.faces[~wetted].ravel()] = cn[~wetted].reshape(-1, 3)
    _write_ply(tmp / "free.ply", mesh.vertices, mesh.faces[~wetted], vn)
    Rs = optics.substrate_reflectance
    mirror = {"type": "twosided", "bsdf": {"type": "conductor", "material": "none", "specular_reflectance": Rs}}
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}}
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 24, "rr_depth": 24},
        "sensor": {"type": "orthographic",
                   "to_world": T().look_at(origin=[xc, -40.0, zc], target=[xc, 0, zc], up=[0, 0, 1]) @ T().scale(
                       [fov / 2, fov / 2, 1]),
                   "film": {"type": "hdrfilm", "width": cam.width, "height": cam.height, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": spp, "seed": seed}},
        "drop": {"type": "ply", "filename": str(tmp / "free.ply"),
                 "bsdf": {"type": "dielectric", "int_ior": optics.refractive_index, "ext_ior": 1.0}},
        "lights": {"type": "envmap", "bitmap": mi.Bitmap(_sky(optics)), "to_world": T().rotate([1, 0, 0], -90.0)},
    }
    if optics.substrate:
        L = optics.substrate_half_length_mm
        scene["substrate"] = {"type": "cube", "bsdf": black,
                              "to_world": T().translate([0, 0, -10.0 - 2e-3]) @ T().scale([50.0, L, 10.0])}
        if Rs > 0:
            scene["substrate_top"] = {"type": "rectangle", "bsdf": mirror,
                                      "to_world": T().translate([0, 0, -1e-3]) @ T().scale([50.0, L, 1.0])}
        if wetted.any():
            _write_ply(tmp / "base.ply", mesh.vertices, mesh.faces[wetted])
            scene["base"] = {"type": "ply", "filename": str(tmp / "base.ply"), "bsdf": mirror if Rs > 0 else black}
    return np.array(mi.render(mi.load_dict(scene)), np.float64)


def _png(img: np.ndarray, scale: float) -> np.ndarray:
    """Display: each channel / scale, gamma 1/2.2, as uint8 BGR for OpenCV."""
    v = np.clip(img / scale, 0, 1) ** (1 / 2.2)
    return (v[..., ::-1] * 255).astype(np.uint8)


def _peak(channel: np.ndarray, region) -> float:
    from scipy import ndimage

    c = ndimage.gaussian_filter(np.asarray(channel, np.float64), 1.0)
    return float((c if region is None else np.where(region, c, 0.0)).max())


def _side_by_side(ours: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> np.ndarray:
    rr, cc = np.nonzero(cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)))
    if len(rr) == 0:
        rr, cc = np.array([0, mask.shape[0] - 1]), np.array([0, mask.shape[1] - 1])
    box = (slice(rr.min(), rr.max() + 1), slice(cc.min(), cc.max() + 1))
    peak = np.maximum(np.where(mask[..., None], ours, 0).max((0, 1)), np.where(mask[..., None], ref, 0).max((0, 1)))
    a, b = _png(ours[box], np.maximum(peak, 1e-6)), _png(ref[box], np.maximum(peak, 1e-6))
    out = np.concatenate([a, np.full((a.shape[0], 2, 3), 255, np.uint8), b], 1)
    f = max(1, int(1000 // out.shape[1]))
    return cv2.resize(out, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)


def baseline_renderer(rev: str):
    """labkit's `render` as of git revision `rev` (e.g. the renderer before the contact-line fixes)."""
    import importlib.util
    import subprocess
    import sys

    src = subprocess.run(["git", "show", f"{rev}:labkit/synth/render.py"], capture_output=True, text=True,
                         check=True, cwd=HERE.parent).stdout
    path = Path(tempfile.mkdtemp(prefix="labkit_baseline_")) / "render.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("labkit.synth._render_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.render


def compare(name: str, shape, desc: str, size: int, spp: int, reflectance: float, outdir: Path,
            labkit_spp: int = 4, renderer=render, tag_suffix: str = "", ref_cache: dict | None = None) -> dict:
    cam = Camera.square(size, fov_mm=4.8, z_bottom_mm=-0.3)
    optics = RigOptics.paper(camera=cam, substrate_reflectance=reflectance)
    mesh = shape.mesh()
    t = time.perf_counter()
    ours = renderer(shape, optics, spp=labkit_spp, noise=False)
    t_ours = time.perf_counter() - t
    key = (name, reflectance, size, spp)
    if ref_cache is not None and key in ref_cache:
        ref, t_ref = ref_cache[key]
    else:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            ref = mitsuba_render(mesh, optics, spp, Path(tmp))
            t_ref = time.perf_counter() - t
        if ref_cache is not None:
            ref_cache[key] = (ref, t_ref)
    mask = ours.mask
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # no edge pixels
    rows = {}
    worst = 0.0
    for k, colour in enumerate(("red", "green", "blue")):
        region = inner if k == 2 else None
        # one absolute threshold for both images: 10 % of the reference's peak for the points that
        # must be found in labkit's image, 10 % of labkit's peak for the reverse check; points
        # dimmer than 1 % of the backlight are no glare points (nothing a camera would see)
        pk_ref = _peak(ref[..., k], region)
        pk_ours = _peak(ours.radiance[..., k], region)
        floor = 0.01 * optics.backlight
        thr = max(0.1 * pk_ref, floor)
        def points(img, t):
            return glare_points(img, region, 1.0, smooth_px=1.0, peak=t)
        # hysteresis: a point above the threshold in one image is looked for among the other
        # image's points above half of it, so that one glare point at 11 % of the peak in one
        # renderer and 9 % in the other is compared by position instead of counted as missing
        # (the strict count, same threshold on both sides, is kept beside it)
        b = points(ref[..., k], thr)
        a = points(ours.radiance[..., k], thr)
        pairs_strict = match(a, b)
        pairs = match(points(ours.radiance[..., k], thr / 2), b)
        thr2 = max(0.1 * pk_ours, floor)
        a2 = points(ours.radiance[..., k], thr2)
        back_strict = match(points(ref[..., k], thr2), a2)
        back = match(points(ref[..., k], thr2 / 2), a2)
        d = [p["distance_px"] for p in pairs if p["distance_px"] is not None]
        d += [p["distance_px"] for p in back if p["distance_px"] is not None]
        rows[colour] = {"mitsuba_points": len(b), "labkit_points": len(a), "threshold": thr,
                        "max_distance_px": max(d) if d else None,
                        "unpaired_mitsuba": sum(p["distance_px"] is None for p in pairs),
                        "unpaired_labkit": sum(p["distance_px"] is None for p in back),
                        "unpaired_strict": sum(p["distance_px"] is None for p in pairs_strict + back_strict),
                        "pairs": pairs, "pairs_labkit": back}
        if d:
            worst = max(worst, max(d))
    zpix = cam.world_of(np.zeros(size), np.arange(size))[1]
    near = mask & (zpix[:, None] < BASE_BAND_MM) & (zpix[:, None] > 0)
    e_ours_base, e_ref_base = float(ours.radiance[..., 2][near].sum()), float(ref[..., 2][near].sum())
    e_ours, e_ref = float(ours.radiance[..., 2][mask].sum()), float(ref[..., 2][mask].sum())
    # side by side, labkit | Mitsuba: the drop's box, each channel scaled to its peak on the drop
    both = _side_by_side(ours.radiance, ref, mask)
    outdir.mkdir(parents=True, exist_ok=True)
    tag = f"{name}_R{reflectance:g}{tag_suffix}"
    cv2.imwrite(str(outdir / f"{tag}.png"), both)
    return {"scene": name, "description": desc, "substrate_reflectance": reflectance, "size_px": size,
            "labkit_spp": labkit_spp,
            "mitsuba_spp": spp, "labkit_s": t_ours, "mitsuba_s": t_ref, "max_distance_px": worst,
            "colours": rows,
            "blue_energy_ratio_near_base": e_ours_base / e_ref_base if e_ref_base > 0 else None,
            "blue_energy_near_base": {"labkit": e_ours_base, "mitsuba": e_ref_base},
            "blue_energy_ratio_silhouette": e_ours / e_ref if e_ref > 0 else None, "png": f"mitsuba/{tag}.png"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--spp", type=int, default=1024, help="Mitsuba's samples per pixel")
    ap.add_argument("--scenes", default=",".join(scenes()))
    ap.add_argument("--labkit-spp", type=int, default=256,
                    help="labkit's samples per pixel (1, 4, 16, 64, 256); a 4 spp row is added for comparison")
    ap.add_argument("--baseline", default=None,
                    help="also compare labkit's renderer at this git revision (e.g. 8150e3a, before the fixes)")
    ap.add_argument("--reflectance", default="0.0,0.3", help="substrate reflectances to run, comma-separated")
    ap.add_argument("--out", default=str(HERE / "results" / "mitsuba.json"))
    args = ap.parse_args()
    all_scenes = scenes()
    results = []
    print(f"{'scene':14s} {'R_sub':>5s} {'red px':>7s} {'green px':>8s} {'blue px':>7s} {'unpaired':>8s} "
          f"{'E_base':>7s} {'E_sil':>6s} {'labkit s':>8s} {'mitsuba s':>9s}")
    # (label, renderer, its spp, file tag): this renderer at --labkit-spp and at the dataset's 4 or
    # fewer, and the baseline revision (which has 1 and 4 spp only)
    renderers = [("labkit", render, args.labkit_spp, "")]
    if args.labkit_spp != 4:
        renderers.append(("labkit 4spp", render, 4, "_4spp"))
    if args.baseline:
        renderers.append((f"labkit@{args.baseline}", baseline_renderer(args.baseline), 4, f"_{args.baseline}"))
    cache: dict = {}
    for refl in [float(v) for v in args.reflectance.split(",")]:
        for name in args.scenes.split(","):
            shape, desc = all_scenes[name]
            for who, fn, lspp, suffix in renderers:
                r = compare(name, shape, desc, args.size, args.spp, refl, Path(args.out).parent / "mitsuba",
                            lspp, fn, suffix, cache)
                r["renderer"] = who
                results.append(r)
                c = r["colours"]
                fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
                unp = sum(c[k]["unpaired_mitsuba"] + c[k]["unpaired_labkit"] for k in c)
                label = name if who == "labkit" else f"  {who}"
                print(f"{label:14s} {refl:5.2f} {fmt(c['red']['max_distance_px']):>7s} "
                      f"{fmt(c['green']['max_distance_px']):>8s} {fmt(c['blue']['max_distance_px']):>7s} {unp:8d} "
                      f"{fmt(r['blue_energy_ratio_near_base']):>7s} {fmt(r['blue_energy_ratio_silhouette']):>6s} "
                      f"{r['labkit_s']:8.2f} {r['mitsuba_s']:9.1f}")
    results_new = [r for r in results if r["renderer"] == "labkit"]
    worst = max(r["max_distance_px"] for r in results_new)
    unpaired = sum(r["colours"][k]["unpaired_mitsuba"] + r["colours"][k]["unpaired_labkit"]
                   for r in results_new for k in r["colours"])
    strict = sum(r["colours"][k]["unpaired_strict"] for r in results_new for k in r["colours"])
    summary = {"target_px": 1.0, "worst_distance_px": worst, "unpaired_points": unpaired,
               "unpaired_points_same_threshold": strict,
               "met": bool(worst <= 1.0 and unpaired == 0), "command": "python benchmarks/bench_mitsuba.py "
               + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None and k != "out")}
    print(f"worst distance {worst:.2f} px (target <= 1 px), {unpaired} glare points without a partner above "
          f"half the threshold ({strict} without one above the same threshold): "
          f"{'met' if summary['met'] else 'NOT met'}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"summary": summary, "scenes": results}, indent=1))


if __name__ == "__main__":
    main()
