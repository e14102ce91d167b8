"""Accuracy of the bundled C and E models, the way the paper reports it.

1. Held-out synthetic test split (time steps never seen in training, every rotation): 3D-IoU of
   each model against the exact shape, per case, at a grid resolution R.
2. Simulated impact sequences (simulated camera -> Photron export -> calibration -> crop ->
   reconstruction) per orientation alpha = 0/45/90 on the grooved substrates and on flat SiOx:
   bias delta_V and uncertainty sigma_V against V_GT measured from the falling drop, and mean
   3D-IoU against the true shape. Laid out per orientation like the paper's appendix tables.
   Beside them the substrate's numbers from the reconstructed surface (labkit.analysis.surface)
   against the true shape's footprint: beta_max and t_max, the footprint's extents along and
   across the grooves and their ratio (anisotropy) at the true beta_max, and the rms error of the
   extents over the frames in contact. The truth is read from the exact shape alone
   (`footprint_truth`: its occupancy on a 0.01 mm grid just above z = 0), not from labkit's mesh
   or section code.

    python experiments/eval_models.py --dataset DATASET [--resolution 128] [--limit N] [--variants C E]
    python experiments/eval_models.py --merge C/eval_models.json E/eval_models.json --out DIR
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from labkit.recon.data import load_split
from labkit.recon.infer import extract_narrow_band, load_model, network_field, occupancy_iou
from labkit.recon.preprocess import input_options
from labkit.synth.dataset import TRAIN_SPP, DatasetConfig, grid_points, sequence_of, view_scale

HERE = Path(__file__).parent


def orientation_bin(alpha_deg: float) -> int:
    """The paper's observation angles: groove-to-camera angle folded to [0, 90], nearest of 0/45/90."""
    a = alpha_deg % 180.0
    a = min(a, 180.0 - a)
    return 0 if a < 22.5 else 45 if a < 67.5 else 90


def case_label(m: dict) -> str:
    """'PLA U0=0.7', with ' aspect 1.4' where the case sets its own footprint anisotropy."""
    return f"{m['case']} U0={m['U0_m_s']}" + (f" aspect {m['aspect_eq']:g}" if "aspect_eq" in m else "")


def _summary(groups: dict) -> dict:
    return {k: {"mean": float(np.mean(v)), "n": len(v)} for k, v in groups.items()}


def test_split_iou(dataset: Path, variant: str, model, resolution: int, limit: int | None) -> dict:
    """3D-IoU over the test split (or `limit` samples spread evenly over it), grouped per case and,
    on the grooved substrates, per observation angle of the view."""
    data, view, man = load_split(dataset, "test", variant, glare=input_options(model.meta["preprocess"]))
    cfg = DatasetConfig(**man["config"])
    gpts = grid_points(cfg)
    per_case: dict[str, list[float]] = {}
    per_orientation: dict[str, list[float]] = {}
    samples = []
    idx = range(len(data)) if not limit else np.unique(np.linspace(0, len(data) - 1, limit).astype(int))
    cache = {}
    for i in idx:
        m = data.meta[i]
        key = (case_label(m), m["alpha_deg"], m["t_s"], m.get("D0_mm"))
        if key not in cache:
            world = sequence_of(m).shape_at(m["t_s"])
            # a drop-size-augmented shard holds its drop scaled into the reference view
            scale = view_scale(m, cfg.D0_mm)
            cache[key] = world.scaled(1.0 / scale) if scale != 1.0 else world
        shape = cache[key]
        shape = shape.rotated(m["rotation_deg"]) if m["rotation_deg"] else shape
        # the truth is recomputed from today's shape code: it must still be the dataset's shape
        stored = np.unpackbits(data.grid[i]).astype(bool)
        agree = (stored == shape.contains(gpts)).mean()
        if agree < 0.999:
            raise SystemExit(f"{dataset}: test sample {i} ({m['case']}, t {m['t_s']:.4g} s) differs from today's "
                             f"shape code in {100 * (1 - agree):.2f} % of its {cfg.grid}^3 grid; evaluate on a "
                             "dataset rendered by this code")
        f = network_field(model, data.inputs[i].astype(np.float32))
        res = extract_narrow_band(f, resolution, coarse=32)
        iou = occupancy_iou(res, view, shape.contains)
        per_case.setdefault(case_label(m), []).append(iou)
        alpha = (m["alpha_deg"] + m["rotation_deg"]) % 180.0  # the grooves turn with the view
        if m["case"] != "flat":
            pinned = f" aspect {m['aspect_eq']:g}" if "aspect_eq" in m else ""
            per_orientation.setdefault(f"{m['case']}{pinned} {orientation_bin(alpha)}", []).append(iou)
        samples.append({"index": int(i), "case": m["case"], "U0_m_s": m["U0_m_s"], "t_s": m["t_s"],
                        **{k: m[k] for k in ("aspect_eq", "aspect_spread") if k in m},
                        "rotation_deg": m["rotation_deg"], "iou": iou})
    allv = [s["iou"] for s in samples]
    return {"mean": float(np.mean(allv)), "n": len(allv), "per_case": _summary(per_case),
            "per_orientation": _summary(per_orientation), "samples": samples}


TRUTH_Z_MM = 0.005      # the true footprint: the shape's section this far above z = 0
TRUTH_STEP_MM = 0.01    # grid spacing of that section


def footprint_truth(shape, alpha_deg: float) -> dict:
    """The exact shape's wetted footprint: its occupancy on a TRUTH_STEP_MM grid in the plane
    z = TRUTH_Z_MM; area (mm^2) and extents (mm) along and across the grooves (alpha: the angle
    between the grooves and the camera axis y, labkit's convention) and along x and y."""
    b = shape.bounds()
    half = float(max(abs(b[0][0]), abs(b[1][0]), abs(b[0][1]), abs(b[1][1]))) + 2 * TRUTH_STEP_MM
    g = np.arange(-half, half + TRUTH_STEP_MM / 2, TRUTH_STEP_MM)
    x, y = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, TRUTH_Z_MM)], 1)
    inside = shape.contains(pts)
    if not inside.any():
        return {"area_mm2": 0.0, "along_mm": 0.0, "across_mm": 0.0, "x_mm": 0.0, "y_mm": 0.0}
    xy = pts[inside, :2]
    a = np.radians(alpha_deg)
    along, across = np.array([np.sin(a), np.cos(a)]), np.array([np.cos(a), -np.sin(a)])

    def ext(d):
        q = xy @ d
        return float(q.max() - q.min() + TRUTH_STEP_MM)

    return {"area_mm2": float(inside.sum() * TRUTH_STEP_MM ** 2), "along_mm": ext(along), "across_mm": ext(across),
            "x_mm": ext(np.array([1.0, 0.0])), "y_mm": ext(np.array([0.0, 1.0]))}


def surface_against_truth(session, rid: str, run: str, truth_file: Path, alpha_deg: float) -> dict:
    """The run's per-frame footprint and per-recording beta_max against the exact shape's
    (footprint_truth), over the reconstructed frames whose true shape touches the substrate."""
    import json as _json

    from labkit.analysis.runs import RUNS, surface_frames
    from labkit.synth.camera import sequence_from_truth

    truth = _json.loads(Path(truth_file).read_text())
    seq = sequence_from_truth(truth)
    t_of = {f["index"]: f["t_s"] for f in truth["frames"]}
    sf = surface_frames(session, f"{RUNS}/{rid}/{run}")
    if sf is None:
        return {}
    D0 = seq.D0_mm
    rows = []
    for k, fr in enumerate(sf["frame"]):
        if not sf["ok"][k] or t_of.get(fr) is None or t_of[fr] < 0:
            continue
        ft = footprint_truth(seq.shape_at(t_of[fr]), alpha_deg)
        if ft["area_mm2"] <= 0:
            continue
        rows.append({"frame": fr, "t_ms": t_of[fr] * 1e3, "true": ft,
                     "rec": {q: sf[q][k] for q in ("footprint_area_mm2", "footprint_along_mm", "footprint_across_mm",
                                                   "footprint_x_mm", "footprint_y_mm")}})
    if not rows:
        return {}

    def beta(area):
        return float(np.sqrt(4 * area / np.pi) / D0) if area and np.isfinite(area) else float("nan")

    bt = np.array([beta(r["true"]["area_mm2"]) for r in rows])
    br = np.array([beta(r["rec"]["footprint_area_mm2"]) for r in rows])
    kt, kr = int(np.nanargmax(bt)), int(np.nanargmax(br))
    grooved = all(r["rec"]["footprint_along_mm"] is not None and np.isfinite(r["rec"]["footprint_along_mm"])
                  for r in rows)
    ax = ("along", "across") if grooved else ("x", "y")

    def err(q):
        e = np.array([(r["rec"][f"footprint_{q}_mm"] or np.nan) - r["true"][f"{q}_mm"] for r in rows], float)
        return float(np.sqrt(np.nanmean(e ** 2)))

    at = rows[kt]
    return {"frames": len(rows), "axes": ax,
            "beta_max_true": float(bt[kt]), "beta_max_rec": float(br[kr]),
            "t_max_true_ms": rows[kt]["t_ms"], "t_max_rec_ms": rows[kr]["t_ms"],
            f"{ax[0]}_true_mm": at["true"][f"{ax[0]}_mm"], f"{ax[0]}_rec_mm": at["rec"][f"footprint_{ax[0]}_mm"],
            f"{ax[1]}_true_mm": at["true"][f"{ax[1]}_mm"], f"{ax[1]}_rec_mm": at["rec"][f"footprint_{ax[1]}_mm"],
            "anisotropy_true": at["true"][f"{ax[0]}_mm"] / at["true"][f"{ax[1]}_mm"],
            "anisotropy_rec": (at["rec"][f"footprint_{ax[0]}_mm"] or np.nan) / (at["rec"][f"footprint_{ax[1]}_mm"] or np.nan),
            f"rms_{ax[0]}_mm": err(ax[0]), f"rms_{ax[1]}_mm": err(ax[1])}


def sequences(out: Path, models: dict, resolution: int, frames: int, aspects: tuple | None = None,
              only: list | None = None, aperture: str = "overlap") -> list[dict]:
    """Simulated recordings at U0 = 0.7 m/s: flat, PLA and PDMS at alpha 0/45/90 with the contact-angle
    anisotropy, and with `aspects` = (aspect_eq, aspect_spread) the grooved ones once more at that.
    `aperture` "traced" records them with the training images' camera (TRAIN_SPP samples through the
    traced aperture, ~12x the render time) instead of the simulated camera's default."""
    from labkit.analysis.reconstruct import reconstruct
    from labkit.io.session import Session
    from labkit.synth.camera import CameraSettings, record_impact, truth_path_for
    from labkit.synth.impact import sequence_for

    import hashlib
    import shutil

    import labkit.synth as synth

    # the exports depend on the shape model, the optics and the camera: record them afresh
    # whenever that code changed (a stamp of its source beside them)
    code = hashlib.sha256(b"".join(f.read_bytes() for f in sorted(Path(synth.__file__).parent.glob("*.py"))))
    stamp = out / "sequences" / "code.sha256"
    if not stamp.exists() or stamp.read_text() != code.hexdigest():
        shutil.rmtree(out / "sequences", ignore_errors=True)
        stamp.parent.mkdir(parents=True)
        stamp.write_text(code.hexdigest())
    rows = []
    cases = [("flat", 0.0, {})] + [(c, a, {}) for c in ("PLA", "PDMS") for a in (0.0, 45.0, 90.0)]
    if aspects:
        pin = {"aspect_eq": aspects[0], "aspect_spread": aspects[1]}
        cases += [(c, a, pin) for c in ("PLA", "PDMS") for a in (0.0, 45.0, 90.0)]
    if only:
        cases = [c for c in cases if (c[0], c[1]) in only]
    for case, alpha, extra in cases:
        tag = f"_aspect{extra['aspect_eq']:g}" if extra else ""
        folder = out / "sequences" / f"{case}{tag}_a{alpha:g}"
        folder.mkdir(parents=True, exist_ok=True)
        header = folder / "drop.cihx"
        if not header.exists():
            record_impact(header, sequence_for(case, U0_m_s=0.7, alpha_deg=alpha, **extra),
                          CameraSettings(frames=frames, aperture=aperture,
                                         spp=TRAIN_SPP if aperture == "traced" else 1))
        s = Session.create(folder / "session.h5", exist_ok=True)
        s.write_group("calibration/scale", {}, {"mm_per_px": 0.02, "source": "simulated camera"})
        rid, _ = s.add_recording(header, {"substrate": case, "alpha_deg": alpha})
        for variant, model in models.items():
            summ = reconstruct(s, [rid], model, variant, resolution, truth=truth_path_for(header))[rid]
            surf = surface_against_truth(s, rid, summ["run"], truth_path_for(header), alpha)
            rows.append({"case": case, **extra, "alpha_deg": alpha, "variant": variant, "delta_V": summ["delta_V"],
                         "sigma_V": summ["sigma_V"], "mean_iou": summ["mean_iou"],
                         "frames": summ["reconstructed"], "seconds_per_frame": summ["seconds_per_frame"],
                         "surface": surf})
            print(f"  {case:5}{tag:11} alpha {alpha:4.0f}  {variant}: delta_V {100 * summ['delta_V']:5.2f} %  "
                  f"sigma_V {100 * summ['sigma_V']:5.2f} %  IoU {summ['mean_iou']:.4f}  beta_max "
                  f"{surf.get('beta_max_rec', float('nan')):.3f} (true {surf.get('beta_max_true', float('nan')):.3f})  "
                  f"anisotropy {surf.get('anisotropy_rec', float('nan')):.3f} "
                  f"(true {surf.get('anisotropy_true', float('nan')):.3f})", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, help="the dataset whose test split is evaluated (not needed with --merge)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--limit", type=int, default=None, help="test samples per model (default: all)")
    ap.add_argument("--frames", type=int, default=110)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--skip-sequences", action="store_true")
    ap.add_argument("--skip-test", action="store_true", help="only the sequences (the test results are kept)")
    ap.add_argument("--sequence-cases", metavar="CASE:ALPHA,...",
                    help="only these simulated sequences, e.g. flat:0,PLA:45,PDMS:90 (default: all seven)")
    ap.add_argument("--sequence-aspects", metavar="EQ,SPREAD",
                    help="also simulate the grooved sequences with this footprint anisotropy (e.g. 1.4,1.5)")
    ap.add_argument("--sequence-aperture", default="overlap", choices=["overlap", "traced"],
                    help="the simulated camera's model: its default (one ray per pixel) or the training "
                         "images' (traced aperture, TRAIN_SPP samples; ~12x the render time)")
    ap.add_argument("--variants", nargs="+", default=["C", "E"], choices=["C", "E"],
                    help="evaluate only these; the results of the others are kept from the last run")
    ap.add_argument("--model-C", dest="model_C", help="model file for C (default: the bundled one)")
    ap.add_argument("--model-E", dest="model_E", help="model file for E (default: the bundled one)")
    ap.add_argument("--merge", nargs=2, type=Path, metavar=("C_JSON", "E_JSON"),
                    help="only combine two runs made in parallel (--variants C and --variants E, separate --out) "
                         "into OUT/eval_models.json")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "eval_models.json"
    if args.merge:
        runs = [json.loads(p.read_text()) for p in args.merge]
        if runs[0]["resolution"] != runs[1]["resolution"]:
            raise SystemExit("the two runs were made at different resolutions")
        result = {"resolution": runs[0]["resolution"], "models": {}, "sequences": [], "seconds": {}}
        for v, r in zip(("C", "E"), runs):
            if f"test_{v}" not in r:
                raise SystemExit(f"the {v} run has no test_{v}")
            result[f"test_{v}"] = r[f"test_{v}"]
            result["models"][v] = r["models"][v]
            result["sequences"] += [x for x in r.get("sequences", []) if x["variant"] == v]
            result["seconds"].update(r.get("seconds", {}))
        c, e = result["test_C"]["mean"], result["test_E"]["mean"]
        result["one_minus_iou_reduction_C_vs_E"] = 1 - (1 - c) / (1 - e)
        path.write_text(json.dumps(result, indent=1))
        print(f"{path}: C {c:.4f}, E {e:.4f}, (1 - IoU) of C {100 * result['one_minus_iou_reduction_C_vs_E']:.1f} % "
              "below E's")
        return
    if args.dataset is None and not args.skip_test:
        raise SystemExit("--dataset is required (or --skip-test for the sequences alone)")
    t0 = time.time()
    models = {v: load_model(getattr(args, f"model_{v}"), v) for v in args.variants}
    result = json.loads(path.read_text()) if path.exists() and (len(args.variants) < 2 or args.skip_test) else {}
    if result.get("resolution", args.resolution) != args.resolution:
        raise SystemExit(f"{path} holds results at another resolution; evaluate both variants")
    result["resolution"] = args.resolution
    result.setdefault("models", {}).update({v: {"sha256": m.sha256, "path": str(m.path)} for v, m in models.items()})
    for v, m in ({} if args.skip_test else models).items():
        print(f"test split, model {v} ...", flush=True)
        result[f"test_{v}"] = test_split_iou(args.dataset, v, m, args.resolution, args.limit)
        print(f"  mean 3D-IoU {result[f'test_{v}']['mean']:.4f} over {result[f'test_{v}']['n']} images", flush=True)
        path.write_text(json.dumps(result, indent=1))
    if "test_C" in result and "test_E" in result:
        c, e = result["test_C"]["mean"], result["test_E"]["mean"]
        result["one_minus_iou_reduction_C_vs_E"] = 1 - (1 - c) / (1 - e)
    if not args.skip_sequences:
        print("simulated sequences ...", flush=True)
        aspects = tuple(float(v) for v in args.sequence_aspects.split(",")) if args.sequence_aspects else None
        only = ([(c.split(":")[0], float(c.split(":")[1])) for c in args.sequence_cases.split(",")]
                if args.sequence_cases else None)
        rows = sequences(args.out, models, args.resolution, args.frames, aspects, only, args.sequence_aperture)
        result["sequences"] = [r for r in result.get("sequences", []) if r["variant"] not in models] + rows
    result.setdefault("seconds", {})
    if not isinstance(result["seconds"], dict):
        result["seconds"] = {}
    result["seconds"]["+".join(args.variants)] = time.time() - t0
    path.write_text(json.dumps(result, indent=1))
    print(json.dumps({k: ({kk: vv for kk, vv in v.items() if kk != "samples"} if isinstance(v, dict) else v)
                      for k, v in result.items() if k != "sequences"}, indent=1))


if __name__ == "__main__":
    main()
