"""Benchmark: labkit's renderer against an independent Mitsuba 3 reference of the rig, by glare points.

What it does
------------
For each scene (a drop shape from `labkit.synth.impact.sequence_for` at one time, on one
substrate) it renders the drop twice with Mitsuba 3's `scalar_rgb` path tracer (two independent
seeds of `--spp` samples per pixel each: their difference is the Monte-Carlo noise) and with
labkit's `render` at the training images' setting (`labkit.synth.dataset.TRAIN_SPP` samples per
pixel with `TRAIN_APERTURE`'s camera model; `labkit synth render` defaults to the same). Each
channel holds one light: red LED, green LED, blue backlight. Glare
points are detected per channel with this file's own code (`glare_points`), each Mitsuba point is
paired with labkit's nearest and each of labkit's with Mitsuba's nearest (`pair_points`), and a
table (scene, channel, point, positions, distance, paired within 1 px) is printed; the JSON goes to
benchmarks/results/mitsuba.json, side-by-side PNGs (labkit | Mitsuba) to benchmarks/results/mitsuba/.

What it shares with labkit: ONLY THE MESH (`shape.mesh()`, world mm). The Mitsuba scene, its
emitters, materials, shading normals, the silhouette, the glare-point detection and thresholds are
written here from the rig's description (the numbers below, with their sources); nothing of
labkit's optics, renderer or glare code is imported for the reference. labkit's own `Camera` and
`RigOptics` are used only to drive labkit's side.

The rig (world frame in mm: x right in the image, z up, y along the camera axis away from the
camera; the substrate top is z = 0):

- Camera: a square view 4.8 mm wide centred on x = 0 with its bottom at z = -0.3 mm, `--size`
  px (256). Pixel (row r, col c) centre: x = -2.4 + (c + 0.5) 4.8/N, z = 4.5 - (r + 0.5) 4.8/N.
  Lens (Dreisbach et al. 2023): 60 mm plano-convex lens, regular-pentagon aperture of
  circumdiameter 10.6 mm, 1:1 imaging at a 120 mm working distance: rays within atan(5.3/120) =
  2.53 deg of the axis reach the corners; the disc of equal area has a half-angle of 2.2 deg.
  Modelled as a Mitsuba `thinlens` camera `CAM_DISTANCE_MM` (20 m) away on the axis, focused on
  y = 0, with aperture radius distance * tan(2.2 deg): each object point sends the same 2.2 deg
  cone into the lens as on the rig, so the defocus is the real lens's: a blur circle of radius
  |dy| tan(2.2 deg) mm at depth dy, i.e. `blur_px_per_mm()` = 2.05 px per mm of depth at 256 px.
  Perspective at 20 m: a depth of 1.5 mm changes the magnification by 1.5/20000, 0.2 um (0.01 px)
  at the view's edge; the chief rays are within 0.007 deg of +y.
- Lateral LEDs (paper): red (~632 nm) on +x, green (~521 nm) on -x, scattering angle theta =
  95.6 deg between the light's travel direction and the direction to the camera (-y), elevation
  Phi = 45 deg. Source direction (drop -> LED): (side sqrt(1 - cos^2 theta - sin^2 Phi), cos theta,
  sin Phi). Each a Lambertian disc (Mitsuba `area` emitter on a `disc`) of diameter 35 mm at
  1000 mm, facing the drop (its 4 deg beam divergence does not matter on its axis).
- Backlight: parallel blue, on the camera axis behind the drop: a disc emitter 1000 mm behind,
  of angular radius 3.0 deg seen from the drop (diameter 2 * 1000 * tan 3 deg), facing -y.
- Drop: water n = 1.333 (Hale & Querry 1973, Appl. Opt. 12, 555: 1.332 at 630 nm, 1.333 at
  589 nm) in air, a smooth `dielectric`, with this file's shading normals (`split_base`): smooth
  vertex normals over the free surface; the wetted base (faces with all three vertices at |z| <=
  1e-6 mm and their normal down) is a separate shape, its vertices not averaged into the free
  surface's, so the contact line is a crease.
- Substrates (`SUBSTRATES`): the wetted base is the water-substrate interface, the dry top (a
  20 x 20 mm rectangle 1 um below z = 0) the air-substrate one, everything below opaque (a black
  box). PLA and PDMS: Fresnel reflection at a dielectric interface with the transmitted rest
  absorbed (Mitsuba `plastic` with a black diffuse layer, int_ior = n, ext_ior = 1.333 at the
  base, 1.0 at the dry top). SiOx: a silicon wafer with a native / thermal oxide a few nm thick
  (optically thin at 600 nm), i.e. silicon: a `conductor` of eta + ik relative to the medium
  outside (divided by 1.333 under the drop).

Glare points (this file's `glare_points`): per channel, both images smoothed by the same Gaussian
(sigma `SMOOTH_PX` = 0.7 px) against Monte-Carlo noise; a point is a connected component
(8-connected) of the pixels above `FRACTION` (10 %) of the channel's peak, its position the
intensity-weighted centroid (smoothed values less the threshold), its energy the sum of the unsmoothed radiance over
the component. The blue channel only inside the drop's silhouette less `EDGE_PX` (2 px) (the
background is bright), its peak taken there; the silhouette is the pixels whose centre ray along +y
meets the mesh (trimesh), the same mask for both images. Hysteresis, the same for both sides: a
point above 10 % in one image may be paired with a weaker one in the other, down to `LOW_FRACTION`
(5 %) of that image's peak, so that a point at 11 % in one and 9 % in the other is compared by
position instead of counted as missing (`via_weak` marks such pairs). A point is paired when its
partner lies within `PAIR_PX` (1 px); the points without a partner within 1 px are the unpaired
ones. The Monte-Carlo noise is reported as the same pairing between the two Mitsuba halves, as
the relative differences of their channel peaks and paired points' energies, and as their RMS
pixel difference over the channel's peak.

Monte-Carlo noise of the LED glare points: a camera sample lights one only if its reflected ray
meets the LED (1 deg angular radius) through the 2.2 deg aperture, and Mitsuba's dielectric takes
the reflection with probability R ~ 0.03: at 512 spp a glare pixel gets a handful of such samples
and the peaks of two halves differed by 2x. So the red and green channels are rendered again
inside boxes around every LED candidate (`led_roi`: above 2 % of the peak, 4 px margin) at
`--roi-factor` (16) x `--spp` per half with other seeds, and combined sample-weighted with the
full image there (`mitsuba_halves`); the backlight channel is well sampled without it.

The substrate is 20 mm deep along the camera axis, as described, so its front edge (y = -10 mm)
is 10 mm out of focus (a blur radius of 20 px) and cuts off the upper part of the aperture for
object points near z = 0: rows within ~0.4 mm above the substrate are seen through part of the
lens only. That is the rig's physics for that substrate, not a Mitsuba artefact.

Run (needs `pip install mitsuba==3.6.4`, the `mitsuba` extra; `scalar_rgb` needs no LLVM):

    nice -n 19 python benchmarks/bench_mitsuba.py [--scenes sioX_thick,...] [--spp 512] [--size 256]
        [--labkit-spp 16,4] [--roi-factor 16] [--labkit-aperture overlap,traced]

`--labkit-aperture` picks labkit's camera model(s) (`render(aperture=...)`: "overlap", or "traced",
the thin-lens rays through the 2.2 deg cone; default: the training images'); each labkit spp is
rendered with each.
Results of the traced mode are keyed "<spp>t" (e.g. "16t"), of the overlap mode "<spp>".

`--spp` is per half (two halves). Mitsuba renders are cached under `--cache` (keyed by scene,
mesh, size, spp, seed and this file's Mitsuba scene code) so that a rerun against a changed
labkit renders labkit only. All 8 scenes take about 15 minutes on 2 busy cores.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# ---------------------------------------------------------------- the rig, from its description
FOV_MM = 4.8  # square view, centred on x = 0
Z_BOTTOM_MM = -0.3  # bottom of the view
WATER_N = 1.333  # Hale & Querry 1973 (589 nm)
LENS_HALF_ANGLE_DEG = 2.2  # disc of the pentagon's area: circumradius atan(5.3 / 120) = 2.53 deg
CAM_DISTANCE_MM = 20000.0  # thin-lens camera far away: negligible perspective
SCATTERING_DEG = 95.6  # theta, paper
ELEVATION_DEG = 45.0  # Phi, paper
LED_DIAMETER_MM = 35.0
LED_DISTANCE_MM = 1000.0
BACKLIGHT_DISTANCE_MM = 1000.0
BACKLIGHT_RADIUS_DEG = 3.0
SUBSTRATE_HALF_MM = 10.0  # the dry top's half side (x and y)
DRY_TOP_Z_MM = -1e-3  # a hair below the wetted base at z = 0 (no coplanar faces)
BASE_TOL_MM = 1e-6  # a wetted-base face has all three vertices within this of z = 0

#: Substrate optics at ~590-630 nm: (kind, n, k, source).
SUBSTRATES = {
    "SiOx": ("conductor", 3.88, 0.02,
             "silicon (the oxide is a few nm: optically thin); Aspnes & Studna 1983, Phys. Rev. B 27, 985: "
             "n = 3.882, k = 0.019 at 632.8 nm; Green 2008, Sol. Energy Mater. Sol. Cells 92, 1305: 3.94 + 0.020i "
             "at 600 nm"),
    "PLA": ("dielectric", 1.46, 0.0,
            "Cauchy fit n = 1.445 + 4892 nm^2 / lambda^2 (ellipsometry), J. Polym. Environ. 14, 119 (2006), "
            "doi:10.1007/s10924-006-0001-z: 1.459 at 600 nm, 1.457 at 632 nm"),
    "PDMS": ("dielectric", 1.41, 0.0,
             "Sylgard 184: n = 1.4118 at 589 nm (Dow Sylgard 184 technical data sheet); about 1.41 at 632 nm "
             "(Schneider et al. 2009, J. Micromech. Microeng. 19, 065015)"),
}

# ---------------------------------------------------------------- glare-point detection
SMOOTH_PX = 0.7
FRACTION = 0.10
LOW_FRACTION = 0.05
EDGE_PX = 2
PAIR_PX = 1.0
ROI_FRACTION = 0.02  # LED-channel pixels above this share of the peak are rendered again ...
ROI_PAD_PX = 4  # ... with this margin
ROI_FACTOR = 16  # ... at this many times --spp
CHANNELS = ("red", "green", "blue")


def scenes() -> dict:
    """name -> (case, substrate material, t in s, description). Water, D0 2.1 mm, U0 0.7 m/s, alpha 0."""
    return {
        "sioX_thick": ("flat", "SiOx", 0.6e-3, "SiOx, 0.6 ms: early spreading, thick lamella"),
        "sioX_thin": ("flat", "SiOx", 2.2e-3, "SiOx, 2.2 ms: near maximum spreading, thin lamella"),
        "pla_thick": ("PLA", "PLA", 0.6e-3, "PLA, 0.6 ms: thick lamella"),
        "pla_thin": ("PLA", "PLA", 2.2e-3, "PLA, 2.2 ms: thin lamella"),
        "pdms_thick": ("PDMS", "PDMS", 0.6e-3, "PDMS, 0.6 ms: thick lamella"),
        "pdms_thin": ("PDMS", "PDMS", 2.2e-3, "PDMS, 2.2 ms: thin lamella"),
        "pdms_receding": ("PDMS", "PDMS", 5.0e-3, "PDMS, 5 ms: receding"),
        "pdms_jet": ("PDMS", "PDMS", 12.0e-3, "PDMS, 12 ms: receded body and the jet droplet above it"),
    }


def scene_mesh(name: str):
    """The one input shared with labkit: the scene's trimesh in world mm."""
    from labkit.synth.impact import sequence_for

    case, _, t, _ = scenes()[name]
    return sequence_for(case, U0_m_s=0.7, alpha_deg=0.0).shape_at(t).mesh()


def pixel_centres(size: int) -> tuple[np.ndarray, np.ndarray]:
    """World x (size,) of the columns' and z (size,) of the rows' pixel centres, mm."""
    p = FOV_MM / size
    c = np.arange(size) + 0.5
    return -FOV_MM / 2 + c * p, Z_BOTTOM_MM + FOV_MM - c * p


def blur_px_per_mm(size: int) -> float:
    """Defocus blur radius (px) per mm of depth off y = 0 of the thin-lens camera: tan(2.2 deg) / pixel."""
    return math.tan(math.radians(LENS_HALF_ANGLE_DEG)) / (FOV_MM / size)


def source_direction(side: float) -> np.ndarray:
    """Unit direction from the drop to a lateral LED (side +1: red on +x, -1: green on -x)."""
    cy = math.cos(math.radians(SCATTERING_DEG))
    sz = math.sin(math.radians(ELEVATION_DEG))
    return np.array([side * math.sqrt(1.0 - cy * cy - sz * sz), cy, sz])


# ---------------------------------------------------------------- mesh: crease at the contact line
def split_base(verts: np.ndarray, faces: np.ndarray):
    """Split a closed drop mesh into its free surface (smooth normals) and its wetted base.

    verts (V, 3) mm, faces (F, 3) int, wound outwards. The wetted base is the faces with all three
    vertices at |z| <= BASE_TOL_MM whose normal points down. Returns (free_v (Vf, 3), free_f (Ff, 3),
    free_n (Vf, 3) unit vertex normals, base_v (Vb, 3), base_f (Fb, 3)): each part with its own
    vertices (re-indexed), so the free surface's normals average only free faces (angle-weighted):
    the contact line is a crease. The base is returned wound upwards (normal +z, into the water).
    """
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    base = (np.abs(tri[..., 2]) <= BASE_TOL_MM).all(1) & (fn[:, 2] < 0)

    def sub(fs):
        used, inv = np.unique(fs.ravel(), return_inverse=True)
        return verts[used], inv.reshape(fs.shape)

    fv, ff = sub(faces[~base])
    t = fv[ff]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    acc = np.zeros_like(fv)
    for i in range(3):  # angle at corner i weights the face's normal at that vertex
        a = t[:, (i + 1) % 3] - t[:, i]
        b = t[:, (i + 2) % 3] - t[:, i]
        cosang = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        np.add.at(acc, ff[:, i], n * np.arccos(np.clip(cosang, -1, 1))[:, None])
    fnorm = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)
    bv, bf = sub(faces[base])
    return fv, ff, fnorm, bv, bf[:, ::-1].copy()


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of a triangle mesh, with per-vertex normals when given."""
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(verts)}"]
    head += [f"property float {p}" for p in props]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header", ""]
    vdata = np.asarray(verts, "<f4") if normals is None else np.hstack([verts, normals]).astype("<f4")
    fdata = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fdata["n"] = 3
    fdata["i"] = faces
    path.write_bytes("\n".join(head).encode() + vdata.tobytes() + fdata.tobytes())


def silhouette(mesh, size: int) -> np.ndarray:
    """(size, size) bool: pixels whose centre ray along +y meets the mesh."""
    x, z = pixel_centres(size)
    X, Z = np.meshgrid(x, z)
    o = np.stack([X.ravel(), np.full(X.size, float(mesh.bounds[0, 1]) - 1.0), Z.ravel()], 1)
    d = np.tile([0.0, 1.0, 0.0], (len(o), 1))
    return mesh.ray.intersects_any(o, d).reshape(size, size)


# ---------------------------------------------------------------- Mitsuba
def mitsuba_scene(mesh, material: str, size: int, spp: int, seed: int, tmp: Path) -> dict:
    """The Mitsuba scene dict of one drop on `material`; radiance RGB = [red LED, green LED, backlight]."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    fv, ff, fn, bv, bf = split_base(mesh.vertices, mesh.faces)
    write_ply(tmp / "free.ply", fv, ff, fn)
    zc = Z_BOTTOM_MM + FOV_MM / 2
    D = CAM_DISTANCE_MM
    kind, n, k, _ = SUBSTRATES[material]

    def interface(ext: float) -> dict:
        if kind == "conductor":
            return {"type": "conductor", "eta": n / ext, "k": k / ext}
        return {"type": "plastic", "int_ior": n, "ext_ior": ext, "nonlinear": False,
                "diffuse_reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}

    def disc(centre, radius, rgb):
        centre = np.asarray(centre, float)
        up = [0, 0, 1] if abs(centre[2]) < 0.9 * np.linalg.norm(centre) else [1, 0, 0]
        return {"type": "disk", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": rgb}},
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}},
                "to_world": T().look_at(origin=centre.tolist(), target=[0.0, 0.0, 0.0], up=up)
                @ T().scale([radius, radius, 1.0])}

    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    L = SUBSTRATE_HALF_MM
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 32, "rr_depth": 32},
        "sensor": {
            "type": "thinlens",
            "to_world": T().look_at(origin=[0.0, -D, zc], target=[0.0, 0.0, zc], up=[0, 0, 1]),
            "fov": 2 * math.degrees(math.atan(FOV_MM / 2 / D)), "fov_axis": "x",
            "aperture_radius": D * math.tan(math.radians(LENS_HALF_ANGLE_DEG)), "focus_distance": D,
            "near_clip": 1.0, "far_clip": 10 * D,
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed}},
        "drop": {"type": "ply", "filename": str(tmp / "free.ply"),
                 "bsdf": {"type": "dielectric", "int_ior": WATER_N, "ext_ior": 1.0}},
        "red": disc(LED_DISTANCE_MM * source_direction(+1), LED_DIAMETER_MM / 2, [1.0, 0.0, 0.0]),
        "green": disc(LED_DISTANCE_MM * source_direction(-1), LED_DIAMETER_MM / 2, [0.0, 1.0, 0.0]),
        "backlight": {"type": "disk",
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [0.0, 0.0, 1.0]}},
                      "bsdf": black,
                      "to_world": T().look_at(origin=[0.0, BACKLIGHT_DISTANCE_MM, zc], target=[0.0, 0.0, zc],
                                              up=[0, 0, 1])
                      @ T().scale([BACKLIGHT_DISTANCE_MM * math.tan(math.radians(BACKLIGHT_RADIUS_DEG))] * 2 + [1.0])},
        "dry_top": {"type": "rectangle", "bsdf": interface(1.0),
                    "to_world": T().translate([0.0, 0.0, DRY_TOP_Z_MM]) @ T().scale([L, L, 1.0])},
        "below": {"type": "cube", "bsdf": black,
                  "to_world": T().translate([0.0, 0.0, DRY_TOP_Z_MM - 1e-5 - 5.0]) @ T().scale([L, L, 5.0])},
    }
    if len(bf):
        write_ply(tmp / "base.ply", bv, bf)
        scene["base"] = {"type": "ply", "filename": str(tmp / "base.ply"), "face_normals": True,
                         "bsdf": interface(WATER_N)}
    return scene


def mitsuba_render(mesh, material: str, size: int, spp: int, seed: int, crop=None) -> np.ndarray:
    """(size, size, 3) float64 radiance [red LED, green LED, backlight] from Mitsuba 3 scalar_rgb.

    crop (row0, col0, height, width) renders only that window of the film: (height, width, 3).
    """
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    with tempfile.TemporaryDirectory() as tmp:
        d = mitsuba_scene(mesh, material, size, spp, seed, Path(tmp))
        if crop is not None:
            r0, c0, h, w = (int(v) for v in crop)
            d["sensor"]["film"].update(crop_offset_x=c0, crop_offset_y=r0, crop_width=w, crop_height=h)
        return np.array(mi.render(mi.load_dict(d), seed=seed), np.float64)


def led_roi(img: np.ndarray, fraction: float = ROI_FRACTION, pad: int = ROI_PAD_PX) -> list:
    """Boxes (row0, col0, height, width) around every LED glare candidate of an image (H, W, 3).

    The pixels of the red or green channel, smoothed as for detection, above `fraction` of that
    channel's peak, and their mirror images x -> -x (the rig is mirror-symmetric: red on +x, green
    on -x at the same angles, and the scenes' drops too, so a point one LED shows has a twin of the
    other's; a faint one found by a few samples in one channel is then refined in both), dilated by
    `pad` px; one box per connected region.
    """
    from scipy import ndimage

    m = np.zeros(img.shape[:2], bool)
    for k in (0, 1):
        c = ndimage.gaussian_filter(img[..., k], SMOOTH_PX)
        if c.max() > 0:
            m |= c > fraction * c.max()
    m |= m[:, ::-1]
    m = ndimage.binary_dilation(m, iterations=pad)
    lab, _ = ndimage.label(m, np.ones((3, 3), bool))
    return [(sl[0].start, sl[1].start, sl[0].stop - sl[0].start, sl[1].stop - sl[1].start)
            for sl in ndimage.find_objects(lab)]


_MITSUBA_SRC = None


def _key(*parts) -> str:
    """Cache key: the parts, the mesh arrays among them, and this file's Mitsuba code."""
    global _MITSUBA_SRC
    if _MITSUBA_SRC is None:
        src = Path(__file__).read_bytes()
        _MITSUBA_SRC = src[src.index(b"def mitsuba_scene"):src.index(b"def led_roi")]
    h = hashlib.sha1(_MITSUBA_SRC)
    for p in parts:
        h.update(np.ascontiguousarray(p).tobytes() if isinstance(p, np.ndarray) else repr(p).encode())
    return h.hexdigest()[:12]


def _cached(f: Path, fn) -> tuple:
    """(image, seconds it took to render): from the cache file `f` when there, else rendered and stored."""
    t_file = f.with_suffix(".seconds")
    if f.exists():
        return np.load(f), (float(t_file.read_text()) if t_file.exists() else None)
    t = time.perf_counter()
    img = fn()
    dt = time.perf_counter() - t
    f.parent.mkdir(parents=True, exist_ok=True)
    np.save(f, img)
    t_file.write_text(f"{dt:.3f}")
    return img, dt


def mitsuba_halves(name: str, mesh, material: str, size: int, spp: int, roi_factor: int, cache: Path):
    """Two independent Mitsuba images (seeds 0 and 1) of `spp` each, their LED channels refined.

    A glare point of an LED is lit by few samples (the reflected ray must meet the 1 deg LED
    through the 2.2 deg aperture, and Mitsuba's dielectric reflects with probability R ~ 0.03), so
    the red and green channels are rendered again with `roi_factor` x `spp` samples inside the
    boxes of `led_roi` (found on the mean of the two halves) and combined sample-weighted with the
    full image there. Returns ([half0, half1], {"full": [s, s], "roi": [s, s]} render seconds per
    half (None where a cached render's time is unknown), roi boxes).
    """
    mk = _key(mesh.vertices, mesh.faces, material, size, spp)
    halves, times = [], {"full": [], "roi": [0.0, 0.0]}
    for seed in (0, 1):
        img, dt = _cached(cache / f"{name}_{size}_{spp}_s{seed}_{mk}.npy",
                          lambda: mitsuba_render(mesh, material, size, spp, seed))
        halves.append(img)
        times["full"].append(dt)
    boxes = led_roi(0.5 * (halves[0] + halves[1])) if roi_factor > 1 else []
    for i, seed in enumerate((2, 3)):
        for (r0, c0, h, w) in boxes:
            crop, dt = _cached(cache / f"{name}_{size}_{spp}x{roi_factor}_s{seed}_{r0}_{c0}_{h}_{w}_{mk}.npy",
                               lambda: mitsuba_render(mesh, material, size, spp * roi_factor, seed,
                                                      (r0, c0, h, w)))
            win = halves[i][r0:r0 + h, c0:c0 + w, :2]
            win[:] = (win + roi_factor * crop[..., :2]) / (1 + roi_factor)
            times["roi"][i] = None if dt is None or times["roi"][i] is None else times["roi"][i] + dt
    return halves, times, boxes


# ---------------------------------------------------------------- glare points and pairing
def glare_points(channel: np.ndarray, region: np.ndarray | None = None, fraction: float = FRACTION,
                 low_fraction: float = LOW_FRACTION, smooth_px: float = SMOOTH_PX) -> tuple[list, list, float]:
    """Glare points of one channel (H, W): (strong, weak, peak).

    strong: the 8-connected components of the smoothed channel above `fraction` of its peak
    (inside `region` when given: the channel is zeroed outside it before and after smoothing, so that
    a bright background does not bleed into its edge; the peak taken there too); weak: those above `low_fraction` that
    hold no strong pixel (the hysteresis partners). Each point a dict: row, col (px, the
    intensity-weighted centroid, weights the smoothed value less the threshold: plain values bias a
    1 px spot's centroid by up to 0.05 px towards the pixel grid through the mask's pixel edge,
    these by under 0.02 px), energy (sum of the unsmoothed channel over
    the component), peak_fraction (its maximum / the channel's peak), pixels (its area, px).
    """
    from scipy import ndimage

    img = np.asarray(channel, np.float64)
    s = img if region is None else np.where(region, img, 0.0)  # nothing from outside leaks in
    s = ndimage.gaussian_filter(s, smooth_px) if smooth_px > 0 else s.copy()
    if region is not None:
        s = np.where(region, s, 0.0)
    peak = float(s.max())
    if peak <= 0:
        return [], [], 0.0
    eight = np.ones((3, 3), bool)
    strong_mask = s > fraction * peak

    def comps(thr, keep):
        lab, n = ndimage.label(s > thr, eight)
        out = []
        for i, sl in enumerate(ndimage.find_objects(lab), 1):
            m = lab[sl] == i
            if not keep(m, sl):
                continue
            w = (s[sl] - thr) * m
            rr, cc = np.mgrid[sl[0], sl[1]]
            tot = w.sum()
            out.append({"row": float((w * rr).sum() / tot), "col": float((w * cc).sum() / tot),
                        "energy": float(img[sl][m].sum()), "peak_fraction": float(s[sl][m].max() / peak),
                        "pixels": int(m.sum()), "_mask": (sl, m)})
        return out

    strong = comps(fraction * peak, lambda m, sl: True)
    weak = comps(low_fraction * peak, lambda m, sl: not strong_mask[sl][m].any())
    return strong, weak, peak


def pair_points(a: list, b_strong: list, b_weak: list, tol: float = PAIR_PX) -> list:
    """For each point of `a`, its nearest partner among `b_strong` + `b_weak`.

    Returns one dict per point of a: distance_px (None when b has no point), partner index into
    b_strong (or None), via_weak (the nearest partner is one of b's weak points), paired
    (distance <= tol).
    """
    cand = [(p, False, i) for i, p in enumerate(b_strong)] + [(p, True, None) for p in b_weak]
    out = []
    for p in a:
        best = None
        for q, weak, i in cand:
            d = math.hypot(p["row"] - q["row"], p["col"] - q["col"])
            if best is None or d < best[0]:
                best = (d, weak, i, q)
        if best is None:
            out.append({"distance_px": None, "partner": None, "via_weak": False, "paired": False, "partner_rc": None})
        else:
            out.append({"distance_px": best[0], "partner": best[2], "via_weak": best[1], "paired": best[0] <= tol,
                        "partner_rc": [best[3]["row"], best[3]["col"]]})
    return out


def _public(p: dict) -> dict:
    return {k: v for k, v in p.items() if not k.startswith("_")}


def compare_channel(ref: np.ndarray, ours: np.ndarray, region: np.ndarray | None) -> dict:
    """Glare points of both images of one channel, paired both ways (see the module docstring)."""
    rs, rw, rpk = glare_points(ref, region)
    os_, ow, opk = glare_points(ours, region)
    fwd = pair_points(rs, os_, ow)
    back = pair_points(os_, rs, rw)
    # energies of paired points over the same pixels (the union of both components)
    for p, m in zip(rs, fwd):
        if m["paired"] and not m["via_weak"]:
            q = os_[m["partner"]]
            u = np.zeros(ref.shape, bool)
            for (sl, mk) in (p["_mask"], q["_mask"]):
                u[sl] |= mk
            m["energy_union"] = {"mitsuba": float(ref[u].sum()), "labkit": float(ours[u].sum())}
    points = []
    for p, m in zip(rs, fwd):
        points.append({"side": "mitsuba", **_public(p), **m})
    for p, m in zip(os_, back):
        points.append({"side": "labkit", **_public(p), **m})
    return {"mitsuba_peak": rpk, "labkit_peak": opk, "points": points,
            "unpaired_mitsuba": sum(not m["paired"] for m in fwd),
            "unpaired_labkit": sum(not m["paired"] for m in back),
            "max_distance_px": max([m["distance_px"] for m in fwd + back if m["distance_px"] is not None],
                                   default=None)}


# ---------------------------------------------------------------- labkit's side
def labkit_render(mesh, material: str, size: int, spp: int, aperture: str = "overlap",
                  seed: int = 0) -> tuple[np.ndarray, dict]:
    """labkit's noise-free radiance (size, size, 3) of the mesh on `material` and what its optics were;
    `seed` picks labkit's sample positions and directions (spp > 1)."""
    from labkit.synth.optics import Camera, RigOptics
    from labkit.synth.render import render

    cam = Camera.square(size)
    api = "substrate_material"
    try:
        opt = RigOptics.paper(camera=cam, substrate_material=material)
    except TypeError:  # a labkit before its Fresnel substrates: its default substrate
        opt = RigOptics.paper(camera=cam)
        api = "legacy (no substrate_material)"
    t = time.perf_counter()
    kw = {} if aperture == "overlap" else {"aperture": aperture}  # a labkit before the option: overlap
    if seed:
        kw["seed"] = seed
    r = render(mesh, opt, spp=spp, noise=False, counts=False, **kw)
    info = {"api": api, "aperture": aperture, "seed": seed, "seconds": time.perf_counter() - t,
            "acceptance_deg": getattr(cam, "acceptance_deg", None),
            "blur_px_per_mm": getattr(cam, "blur_px_per_mm", None),
            "backlight": getattr(opt, "backlight", None),
            "backlight_radius_deg": getattr(opt, "backlight_radius_deg", None),
            "lights": [{"distance_mm": getattr(li, "distance_mm", None),
                        "diameter_mm": getattr(li, "diameter_mm", None)} for li in opt.lights]}
    return np.asarray(r.radiance, np.float64), info


def train_spp() -> int:
    try:
        from labkit.synth.dataset import TRAIN_SPP
        return int(TRAIN_SPP)
    except ImportError:
        return 4


def train_aperture() -> str:
    try:
        from labkit.synth.dataset import TRAIN_APERTURE
        return str(TRAIN_APERTURE)
    except ImportError:  # a labkit before the option: the overlap camera
        return "overlap"


# ---------------------------------------------------------------- images
def side_by_side(ours: np.ndarray, ref: np.ndarray, mask: np.ndarray, points: dict) -> np.ndarray:
    """BGR uint8: labkit | Mitsuba over the drop's box down to the view's bottom (the substrate's
    mirror images), each image's channel / its own peak on the drop (the renderers' LED units
    differ), gamma 2.2; glare points marked (labkit's +, Mitsuba's x, in both halves)."""
    import cv2

    rr, cc = np.nonzero(mask)
    pad = 8
    r0, r1 = max(rr.min() - pad, 0), mask.shape[0]
    c0, c1 = max(cc.min() - pad, 0), min(cc.max() + pad + 1, mask.shape[1])

    def png(img):
        peak = np.maximum(np.where(mask[..., None], img, 0).max((0, 1)), 1e-12)
        v = np.clip(img[r0:r1, c0:c1] / peak, 0, 1) ** (1 / 2.2)
        return np.ascontiguousarray((v[..., ::-1] * 255).astype(np.uint8))

    f = max(1, int(round(900 / (2 * (c1 - c0)))))
    halves = [cv2.resize(png(x), None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST) for x in (ours, ref)]
    for h in halves:
        for ch, pts in points.items():
            for p in pts:
                y, x = int((p["row"] - r0 + 0.5) * f), int((p["col"] - c0 + 0.5) * f)
                mark = cv2.MARKER_CROSS if p["side"] == "labkit" else cv2.MARKER_TILTED_CROSS
                cv2.drawMarker(h, (x, y), (255, 255, 255), mark, 2 * f + 4, 1)
    return np.concatenate([halves[0], np.full((halves[0].shape[0], 3, 3), 255, np.uint8), halves[1]], 1)


def _git(*args) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    except OSError:
        return ""


# ---------------------------------------------------------------- main
def run_scene(name: str, size: int, spp: int, labkit_spps: list, cache: Path, outdir: Path,
              roi_factor: int = ROI_FACTOR, apertures=("overlap",), labkit_seed: int = 0) -> dict:
    from scipy import ndimage
    import cv2

    case, material, t_s, desc = scenes()[name]
    mesh = scene_mesh(name)
    halves, times, boxes = mitsuba_halves(name, mesh, material, size, spp, roi_factor, cache)
    ref = 0.5 * (halves[0] + halves[1])
    mask = silhouette(mesh, size)
    inner = ndimage.binary_erosion(mask, iterations=EDGE_PX)
    regions = (None, None, inner)
    # Monte-Carlo noise: the two halves against each other, and their pixel difference
    noise = {}
    for k, ch in enumerate(CHANNELS):
        c = compare_channel(halves[0][..., k], halves[1][..., k], regions[k])
        reg = np.ones(mask.shape, bool) if regions[k] is None else regions[k]
        pk = max(float(halves[0][..., k][reg].max()), 1e-30)
        sm = [ndimage.gaussian_filter(h[..., k], SMOOTH_PX) for h in halves]
        e = [abs(p["energy_union"]["mitsuba"] - p["energy_union"]["labkit"])
             / (0.5 * (p["energy_union"]["mitsuba"] + p["energy_union"]["labkit"]))
             for p in c["points"] if "energy_union" in p and p["energy_union"]["mitsuba"] > 0]
        noise[ch] = {"max_distance_px": c["max_distance_px"], "unpaired": c["unpaired_mitsuba"] + c["unpaired_labkit"],
                     "peak_rel_diff": abs(c["mitsuba_peak"] - c["labkit_peak"])
                     / max(0.5 * (c["mitsuba_peak"] + c["labkit_peak"]), 1e-30),
                     "max_point_energy_rel_diff": max(e, default=None),
                     "points": sum(p["side"] == "mitsuba" for p in c["points"]),
                     "rms_diff_over_peak":
                         float(np.sqrt(np.mean((halves[0][..., k] - halves[1][..., k])[reg] ** 2)) / pk),
                     "rms_diff_over_peak_smoothed": float(np.sqrt(np.mean((sm[0] - sm[1])[reg] ** 2)) / pk)}
    out = {"scene": name, "description": desc, "case": case, "substrate": material, "t_ms": t_s * 1e3,
           "size_px": size, "mitsuba_spp": [spp, spp], "mitsuba_s": times,
           "led_roi": {"boxes": [list(map(int, b)) for b in boxes], "spp": [spp * roi_factor] * 2},
           "mc_noise": noise, "labkit": {}}
    for lspp, aperture in [(v, a) for v in labkit_spps for a in apertures]:
        key = run_key(lspp, aperture)
        ours, info = labkit_render(mesh, material, size, lspp, aperture, labkit_seed)
        chans = {ch: compare_channel(ref[..., k], ours[..., k], regions[k]) for k, ch in enumerate(CHANNELS)}
        # blue in units of each image's direct backlight (its median in the view's top rows, off the drop)
        top = np.zeros(mask.shape, bool)
        top[: size // 10] = True
        top &= ~ndimage.binary_dilation(mask, iterations=10)
        bl = {"mitsuba": float(np.median(ref[..., 2][top])) if top.any() else None,
              "labkit": float(np.median(ours[..., 2][top])) if top.any() else None}
        tot = {"mitsuba": ref.reshape(-1, 3).sum(0).tolist(), "labkit": ours.reshape(-1, 3).sum(0).tolist()}
        out["labkit"][key] = {"info": info, "channels": chans, "backlight_level": bl, "channel_totals": tot}
        pts = {ch: chans[ch]["points"] for ch in CHANNELS}
        outdir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(outdir / f"{name}_labkit{key}spp.png"), side_by_side(ours, ref, mask, pts))
        out["labkit"][key]["png"] = f"mitsuba/{name}_labkit{key}spp.png"
    return out


def run_key(lspp: int, aperture: str) -> str:
    """Key of one labkit render in the results: its spp, with "t" appended for the traced aperture."""
    return str(lspp) if aperture == "overlap" else f"{lspp}{aperture[0]}"


def print_table(results: list) -> None:
    f2 = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    print(f"{'scene':14s} {'lk spp':>6s} {'ch':5s} {'#':>2s} {'side':7s} {'row,col':>15s} {'partner row,col':>15s} "
          f"{'d px':>5s} {'paired':6s} {'weak':4s} {'E frac':>7s}")
    for r in results:
        for lspp, lk in r["labkit"].items():
            for ch, c in lk["channels"].items():
                for i, p in enumerate(c["points"]):
                    rc = f"{p['row']:.2f},{p['col']:.2f}"
                    prc = "-" if p["partner_rc"] is None else f"{p['partner_rc'][0]:.2f},{p['partner_rc'][1]:.2f}"
                    print(f"{r['scene']:14s} {lspp:>6s} {ch:5s} {i:2d} {p['side']:7s} {rc:>15s} {prc:>15s} "
                          f"{f2(p['distance_px']):>5s} {'yes' if p['paired'] else 'NO':6s} "
                          f"{'w' if p['via_weak'] else '':4s} {p['peak_fraction']:7.2f}")
                if not c["points"]:
                    print(f"{r['scene']:14s} {lspp:>6s} {ch:5s}  - no glare points on either side")


def print_summary(results: list) -> None:
    """Per scene, labkit spp and channel: point counts, unpaired, worst distance, energy ratios.

    E ratio: labkit / Mitsuba energy of each paired point over the union of both components (blue
    in units of each image's direct backlight; red and green in each renderer's own LED units, so
    only their spread across points and scenes compares the renderers).
    """
    f2 = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    print(f"{'scene':14s} {'lk spp':>6s} {'ch':5s} {'n mi':>4s} {'n lk':>4s} {'unp mi':>6s} {'unp lk':>6s} "
          f"{'max d':>5s} {'MC d':>5s} {'E ratio (paired points)':s}")
    for r in results:
        for lspp, lk in r["labkit"].items():
            bl = lk["backlight_level"]
            for ch, c in lk["channels"].items():
                scale = (bl["mitsuba"] / bl["labkit"]) if ch == "blue" and bl["labkit"] else 1.0
                ratios = [p["energy_union"]["labkit"] * scale / p["energy_union"]["mitsuba"]
                          for p in c["points"] if "energy_union" in p and p["energy_union"]["mitsuba"] > 0]
                n_mi = sum(p["side"] == "mitsuba" for p in c["points"])
                print(f"{r['scene']:14s} {lspp:>6s} {ch:5s} {n_mi:4d} {len(c['points']) - n_mi:4d} "
                      f"{c['unpaired_mitsuba']:6d} {c['unpaired_labkit']:6d} {f2(c['max_distance_px']):>5s} "
                      f"{f2(r['mc_noise'][ch]['max_distance_px']):>5s} " + " ".join(f"{v:.2f}" for v in ratios))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=",".join(scenes()), help="comma-separated, from: " + ", ".join(scenes()))
    ap.add_argument("--spp", type=int, default=512, help="Mitsuba samples per pixel per half (two halves, seeds 0, 1)")
    ap.add_argument("--size", type=int, default=256, help="image side, px")
    ap.add_argument("--labkit-spp", default=None,
                    help="labkit spp values, comma-separated (default: TRAIN_SPP)")
    ap.add_argument("--roi-factor", type=int, default=ROI_FACTOR,
                    help="LED glare regions rendered again at this many times --spp (1: off)")
    ap.add_argument("--labkit-aperture", default=None,
                    help="labkit's camera model(s), comma-separated: overlap, traced (default: TRAIN_APERTURE)")
    ap.add_argument("--labkit-seed", type=int, default=0,
                    help="seed of labkit's samples (another seed shows what is labkit's sampling noise)")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "labkit_bench_mitsuba"))
    ap.add_argument("--out", default=str(HERE / "results" / "mitsuba.json"))
    args = ap.parse_args(argv)
    names = [s for s in args.scenes.split(",") if s]
    unknown = [s for s in names if s not in scenes()]
    if unknown:
        raise SystemExit(f"unknown scene(s) {', '.join(unknown)}; known: {', '.join(scenes())}")
    lspps = ([int(v) for v in args.labkit_spp.split(",")] if args.labkit_spp
             else [train_spp()])
    apertures = [a for a in (args.labkit_aperture or train_aperture()).split(",") if a]
    if not apertures or any(a not in ("overlap", "traced") for a in apertures):
        raise SystemExit(f"--labkit-aperture takes overlap and/or traced, got {args.labkit_aperture!r}")
    keys = [run_key(v, a) for v in lspps for a in apertures]
    outdir = Path(args.out).parent / "mitsuba"
    results = []
    for name in names:
        r = run_scene(name, args.size, args.spp, lspps, Path(args.cache), outdir, args.roi_factor, apertures,
                      args.labkit_seed)
        results.append(r)
        ts = "; ".join(f"{k} " + ", ".join("?" if t is None else f"{t:.1f} s" for t in v)
                       for k, v in r["mitsuba_s"].items())
        print(f"{name}: Mitsuba {ts}; MC noise (half vs half) max "
              + ", ".join(f"{ch} {r['mc_noise'][ch]['max_distance_px'] or 0:.2f} px" for ch in CHANNELS)
              + "; peak / point energy differences "
              + ", ".join(f"{ch} {100 * r['mc_noise'][ch]['peak_rel_diff']:.1f} / "
                          f"{100 * (r['mc_noise'][ch]['max_point_energy_rel_diff'] or 0):.1f} %" for ch in CHANNELS),
              flush=True)
    print_table(results)
    print_summary(results)
    summary = {}
    for lspp in keys:
        rows = [(r["scene"], ch, c) for r in results for ch, c in r["labkit"][lspp]["channels"].items()]
        d = [c["max_distance_px"] for _, _, c in rows if c["max_distance_px"] is not None]
        summary[lspp] = {"worst_distance_px": max(d, default=None),
                              "unpaired_mitsuba": sum(c["unpaired_mitsuba"] for _, _, c in rows),
                              "unpaired_labkit": sum(c["unpaired_labkit"] for _, _, c in rows),
                              "points_mitsuba": sum(p["side"] == "mitsuba" for _, _, c in rows for p in c["points"]),
                              "points_labkit": sum(p["side"] == "labkit" for _, _, c in rows for p in c["points"])}
        s = summary[lspp]
        s["met"] = s["unpaired_mitsuba"] == 0 and s["unpaired_labkit"] == 0
        print(f"labkit {lspp} spp: {s['points_mitsuba']} Mitsuba / {s['points_labkit']} labkit points, unpaired "
              f"{s['unpaired_mitsuba']} / {s['unpaired_labkit']} (target 0 / 0: {'met' if s['met'] else 'NOT met'}), "
              f"worst nearest distance {s['worst_distance_px']}")
    meta = {"labkit_commit": _git("rev-parse", "--short", "HEAD"),
            "labkit_synth_dirty": bool(_git("status", "--porcelain", "--", "labkit/synth")),
            "blur_px_per_mm_mitsuba_camera": blur_px_per_mm(args.size),
            "lens_half_angle_deg": LENS_HALF_ANGLE_DEG, "substrates": {k: list(v) for k, v in SUBSTRATES.items()},
            "detection": {"smooth_px": SMOOTH_PX, "fraction": FRACTION, "low_fraction": LOW_FRACTION,
                          "edge_px": EDGE_PX, "pair_px": PAIR_PX},
            "command": "python benchmarks/bench_mitsuba.py --scenes " + ",".join(names)
            + f" --spp {args.spp} --size {args.size} --labkit-spp {','.join(map(str, lspps))}"
            + f" --roi-factor {args.roi_factor} --labkit-aperture {','.join(apertures)}"
            + (f" --labkit-seed {args.labkit_seed}" if args.labkit_seed else "")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "summary": summary, "scenes": results}, indent=1))


if __name__ == "__main__":
    main()
