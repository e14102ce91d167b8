"""Benchmark: are the training images clean? Glare points at the training setting against a
converged render of the same renderer, and what each setting costs.

For each scene (substrate, time after contact) labkit renders the radiance (noise-free) with the
camera model `--aperture` (default labkit.synth.dataset.TRAIN_APERTURE, the training images') at
- spp 1: the pixel centre alone, without refinement (overlap camera only: what the datasets used
  first), or spp 4 with refinement (traced camera: a quarter of the training samples);
- spp TRAIN_SPP (labkit.synth.dataset): jittered samples with adaptive refinement (what they use);
and a converged reference of the same camera model: the mean of two 256-sample renders with
different seeds. Glare points
are found per channel (labkit.synth.glare, 10 % of the channel's peak on both sides, both images
smoothed by 0.7 px, the backlight's only inside the silhouette less its edge) and each reference
point is paired with the nearest point of the setting under test. A last row per scene pairs the
reference's two 256-sample halves with each other: the benchmark's own noise floor (a weak point
lit by a rare path comes and goes between them too). Printed per scene and setting:
the largest distance (px), points farther than 1 px, unpaired points (none within 3 px), the
peak ratio setting / reference per channel (spikes show as ratios far above 1), and seconds per
image. Everything here is labkit's own renderer: this checks sampling, not physics (for that,
benchmarks/bench_mitsuba.py). Writes benchmarks/results/antialias.json.

    python benchmarks/bench_antialias.py [--size 128] [--scenes PLA@3,SiOx@1.8,...] [--aperture traced]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from labkit.synth.dataset import TRAIN_APERTURE, TRAIN_SPP
from labkit.synth.glare import glare_points, match
from labkit.synth.impact import sequence_for
from labkit.synth.optics import Camera, RigOptics
from labkit.synth.render import render

HERE = Path(__file__).parent
SCENES = "SiOx@0.6,SiOx@1.8,SiOx@5,PLA@0.6,PLA@3,PDMS@1.8,PDMS@3,PDMS@5"


def _points(img: np.ndarray, ch: int, region: np.ndarray):
    c = ndimage.gaussian_filter(img[..., ch].astype(np.float64), 0.7)
    return glare_points(c, region=region if ch == 2 else None, min_area=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--scenes", default=SCENES, help="CASE@T_MS, comma-separated")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "antialias.json")
    ap.add_argument("--aperture", default=TRAIN_APERTURE, choices=["overlap", "traced"],
                    help="labkit's camera model, for the settings and the reference alike")
    a = ap.parse_args()
    first = ("spp 1", 1, False) if a.aperture == "overlap" else ("spp 4 + refine", 4, True)
    settings = [first, (f"spp {TRAIN_SPP} + refine", TRAIN_SPP, True)]
    print(f"camera model: {a.aperture}")
    rows = []
    print(f"{'scene':10s} {'setting':16s} {'worst px':>8s} {'>1 px':>5s} {'unpaired':>8s} {'points':>6s} "
          f"{'peak r/g/b vs converged':>24s} {'s/image':>7s}")
    for spec in a.scenes.split(","):
        case, t_ms = spec.split("@")
        mesh = sequence_for(case).shape_at(float(t_ms) * 1e-3).mesh()
        opt = RigOptics.paper(camera=Camera.square(a.size), substrate_material=case)
        t_ref = time.perf_counter()
        halves = [render(mesh, opt, spp=256, noise=False, counts=False, seed=s, aperture=a.aperture).radiance
                  for s in (11, 12)]
        t_ref = (time.perf_counter() - t_ref) / 2
        ref = (halves[0] + halves[1]) / 2
        region = ndimage.binary_erosion(render(mesh, opt, spp=1, noise=False, counts=False).mask, iterations=1)
        for name, spp, refine in settings + [("ref half/half", 256, True)]:
            t0 = time.perf_counter()
            if spp == 256:  # the reference's noise floor: its one half against the other
                r, ref_cmp = halves
            else:
                r = render(mesh, opt, spp=spp, noise=False, counts=False, seed=1, refine=refine,
                           aperture=a.aperture).radiance
                ref_cmp = ref
            dt = t_ref if spp == 256 else time.perf_counter() - t0
            dists, n_ref = [], 0
            for ch in range(3):
                theirs = _points(ref_cmp, ch, region)
                n_ref += len(theirs)
                dists += [m["distance_px"] for m in match(_points(r, ch, region), theirs, max_px=3.0)]
            got = [d for d in dists if d is not None]
            peaks = [float(r[..., ch][region if ch == 2 else slice(None)].max()
                           / max(ref_cmp[..., ch][region if ch == 2 else slice(None)].max(), 1e-12)) for ch in range(3)]
            row = {"scene": spec, "setting": name, "spp": spp, "refine": refine, "aperture": a.aperture,
                   "points": n_ref,
                   "worst_px": max(got) if got else None, "over_1px": sum(d > 1.0 for d in got),
                   "unpaired": sum(d is None for d in dists), "peak_ratio": peaks, "seconds": dt}
            rows.append(row)
            print(f"{spec:10s} {name:16s} {row['worst_px'] or 0:8.2f} {row['over_1px']:5d} {row['unpaired']:8d} "
                  f"{n_ref:6d} {' / '.join(f'{p:.2f}' for p in peaks):>24s} {dt:7.2f}", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"size": a.size, "train_spp": TRAIN_SPP, "aperture": a.aperture, "rows": rows},
                                indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
