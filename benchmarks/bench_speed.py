"""Benchmark: seconds per frame of `reconstruct`, where they go, and the baseline code in the same run.

Reconstructs the same frames of a demo-like simulated export (labkit.synth: 320 x 256 px at
0.02 mm/px, 7500 fps, a drop spreading on SiOx) with both bundled models (C and E) at 128^3 and
256^3, once with this checkout's code and once with a baseline commit's (default 72d700d, checked
out with `git worktree add`), each in its own subprocess (PYTHONPATH set to that code), on the
same model files, one after the other, with the same torch thread count. Per frame: seconds,
grid points asked of the field, canonical network queries (MLP passes over one point), and the
breakdown

    image features : the image filter, the turn classifier and (new code) the projected map
    point queries  : the MLP over the query points
    band           : the narrow band's bookkeeping (cells, upsampling, carving to the silhouette)
    marching cubes : marching cubes and the mesh (volume, area)
    data           : the rest of the frame: reading, crop, unmixing, gating, sections, checks

Accuracy: per frame the volume difference and the IoU of the occupancy grids (nodes > 0.5) of the
new code against the baseline, and at 128^3 on the first --dense-frames frames against the dense
evaluation (every grid node queried) with the new code. Prints a table and writes
benchmarks/results/speed.json. The machine is shared: compare the ratios, not the seconds.

    python benchmarks/bench_speed.py [--frames 12] [--resolutions 128 256] [--variants C E]
                                     [--threads 1] [--dense-frames 2] [--base-commit 72d700d]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
ROOT = HERE.parent
CACHE = Path(tempfile.gettempdir()) / "labkit_bench_speed"
FIRST_FRAME = 56  # the drop has touched the substrate and spreads


def make_export(frames: int) -> Path:
    """The demo-like export (rendered once, cached in the temp folder): its header path."""
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    n = FIRST_FRAME + frames + 1
    stem = CACHE / f"demo_{n}"
    hp = stem.with_suffix(".cihx")
    if not hp.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        record_impact(stem, sequence_for("flat"), CameraSettings(frames=n), seed=1)
    return hp


# ------------------------------------------------------------------------------------ worker

def worker(a: argparse.Namespace) -> None:
    """One code base, one model, one resolution: reconstruct the frames, instrumented; write a .npz."""
    import torch

    torch.set_num_threads(a.threads)
    from labkit.recon import infer, pipeline

    model = infer.load_model(a.model)
    clock = {"features": 0.0, "mlp": 0.0, "extract": 0.0, "mesh": 0.0, "evals": 0}
    grids, per = [], []

    def timed(fn, key):
        def wrapped(*args, **kw):
            t = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                clock[key] += time.perf_counter() - t
        return wrapped

    nf = pipeline.network_field
    pipeline.network_field = timed(nf, "features")
    if hasattr(infer, "NetworkField"):  # the new code: canonical queries in one method
        canon = infer.NetworkField._canonical

        def counted(self, points, signs):
            clock["evals"] += len(points) * len(signs)
            return canon(self, points, signs)
        infer.NetworkField._canonical = timed(counted, "mlp")
    else:  # the baseline: PIFu.query per call of query_turned
        q = model.net.query

        def counted_q(feats, points):
            clock["evals"] += int(points.shape[1])
            return q(feats, points)
        model.net.query = timed(counted_q, "mlp")
    extract = pipeline.extract_narrow_band
    if a.dense:
        def extract(field, resolution, coarse=32):
            return infer.extract_dense(field, resolution)
    pipeline.extract_narrow_band = timed(extract, "extract")
    mesh = pipeline.mesh_from_field

    def mesh_and_grid(res, view, *args, **kw):
        grids.append(np.packbits(res.values > 0.5))
        return mesh(res, view, *args, **kw)
    pipeline.mesh_from_field = timed(mesh_and_grid, "mesh")

    def run(frames):
        if hasattr(pipeline, "ReconOptions") or "options" in pipeline.reconstruct_recording.__code__.co_varnames:
            from labkit.recon.options import ReconOptions

            return pipeline.reconstruct_recording(a.export, model, a.mm_per_px, ReconOptions(resolution=a.resolution),
                                                  frames=frames, on_frame=on_frame)
        return pipeline.reconstruct_recording(a.export, model, a.mm_per_px, resolution=a.resolution, frames=frames,
                                              on_frame=on_frame)

    def on_frame(fr):
        per.append({"index": fr.index, "ok": fr.ok, "seconds": fr.seconds, "queries": fr.queries,
                    "volume_mm3": fr.volume_mm3, **{k: clock[k] for k in clock}})
        for k in clock:
            clock[k] = 0 if k == "evals" else 0.0

    run((a.first, a.first + 1))  # warm-up: imports, allocator, caches
    per.clear()
    grids.clear()
    for k in clock:
        clock[k] = 0 if k == "evals" else 0.0
    run((a.first, a.first + a.count))
    ok = [p for p in per if p["ok"]]
    if len(grids) != len(ok):
        raise SystemExit(f"worker: {len(grids)} grids for {len(ok)} reconstructed frames")
    import labkit

    np.savez(a.out, grids=np.stack(grids), frames=json.dumps(ok), code=str(Path(labkit.__file__).parent))


# ------------------------------------------------------------------------------------ parent

def run_worker(code_root: Path, export: Path, model: Path, resolution: int, first: int, count: int,
               threads: int, dense: bool = False) -> dict:
    out = Path(tempfile.mkdtemp(prefix="labkit_bench_speed_")) / "w.npz"
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--export", str(export), "--model", str(model),
           "--resolution", str(resolution), "--first", str(first), "--count", str(count), "--threads", str(threads),
           "--out", str(out)] + (["--dense"] if dense else [])
    subprocess.run(cmd, env=env, check=True, cwd=tempfile.gettempdir())
    z = np.load(out)
    frames = json.loads(str(z["frames"]))
    if Path(str(z["code"])).resolve() != (code_root / "labkit").resolve():
        raise SystemExit(f"worker imported labkit from {z['code']}, not {code_root}")
    return {"frames": frames, "grids": list(z["grids"])}


def grid_iou(a: np.ndarray, b: np.ndarray) -> float:
    ua, ub = np.unpackbits(a).astype(bool), np.unpackbits(b).astype(bool)
    union = (ua | ub).sum()
    return float((ua & ub).sum() / union) if union else 1.0


def summarise(run: dict) -> dict:
    f = run["frames"]
    med = lambda k: statistics.median(p[k] for p in f)  # noqa: E731
    mean = lambda k: float(np.mean([p[k] for p in f]))  # noqa: E731
    br = {"image features": mean("features"), "point queries (MLP)": mean("mlp"),
          "band bookkeeping": mean("extract") - mean("mlp"), "marching cubes + mesh": mean("mesh")}
    br["I/O and data handling"] = mean("seconds") - sum(br.values())
    return {"seconds_per_frame": med("seconds"), "mean_seconds": mean("seconds"), "grid_points": mean("queries"),
            "network_queries": mean("evals"), "breakdown_s": br, "per_frame_seconds": [p["seconds"] for p in f]}


def compare(new: dict, ref: dict) -> dict:
    vn = {p["index"]: p["volume_mm3"] for p in new["frames"]}
    vr = {p["index"]: p["volume_mm3"] for p in ref["frames"]}
    gn = dict(zip([p["index"] for p in new["frames"]], new["grids"]))
    gr = dict(zip([p["index"] for p in ref["frames"]], ref["grids"]))
    common = sorted(set(vn) & set(vr))
    dv = [abs(vn[i] - vr[i]) / vr[i] if vr[i] else abs(vn[i]) for i in common]
    ious = [grid_iou(gn[i], gr[i]) for i in common]
    return {"frames": common, "volume_rel_diff": dv, "grid_iou": ious,
            "max_volume_rel_diff": max(dv) if dv else float("nan"), "min_grid_iou": min(ious) if ious else float("nan")}


def ensure_base(commit: str) -> Path:
    root = Path(tempfile.gettempdir()) / f"lk_base_{commit}"
    if not (root / "labkit").exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(root), commit], check=True)
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--resolutions", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--variants", nargs="+", default=["C", "E"])
    ap.add_argument("--threads", type=int, default=1, help="torch threads of both code bases (default 1)")
    ap.add_argument("--dense-frames", type=int, default=2, help="frames checked against the dense grid at 128^3")
    ap.add_argument("--base-commit", default="72d700d")
    ap.add_argument("--base", type=Path, help="a checkout of the baseline (default: a git worktree of --base-commit)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dense", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--export", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--model", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--resolution", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--first", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--mm-per-px", dest="mm_per_px", type=float, default=0.02, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a)
        return
    sys.path.insert(0, str(ROOT))
    base = a.base or ensure_base(a.base_commit)
    export = make_export(a.frames)
    models = ROOT / "labkit" / "recon" / "models"
    results = {"export": "demo-like simulated export: 320 x 256 px, 0.02 mm/px, 7500 fps, SiOx (flat), seed 1",
               "frames": [FIRST_FRAME, FIRST_FRAME + a.frames], "threads": a.threads, "cpus": os.cpu_count(),
               "base_commit": a.base_commit, "runs": {},
               "machine": f"{os.cpu_count()} cores shared with other work: compare ratios"}
    rows = []
    for v in a.variants:
        model = models / f"pifu_small_{v}.pt"
        for R in a.resolutions:
            b = run_worker(base, export, model, R, FIRST_FRAME, a.frames, a.threads)
            n = run_worker(ROOT, export, model, R, FIRST_FRAME, a.frames, a.threads)
            sb, sn = summarise(b), summarise(n)
            entry = {"baseline": sb, "new": sn, "speedup": sb["seconds_per_frame"] / sn["seconds_per_frame"],
                     "query_ratio": sb["network_queries"] / max(sn["network_queries"], 1),
                     "new_vs_baseline": compare(n, b)}
            if R == 128 and a.dense_frames > 0:
                d = run_worker(ROOT, export, model, R, FIRST_FRAME, a.dense_frames, a.threads, dense=True)
                entry["new_vs_dense"] = compare(n, d)
                entry["dense_seconds_per_frame"] = summarise(d)["seconds_per_frame"]
            results["runs"][f"{v}_{R}"] = entry
            rows.append((v, R, entry))
            print(f"{v} {R}^3 done: {sb['seconds_per_frame']:.3f} -> {sn['seconds_per_frame']:.3f} s/frame", flush=True)
    print(f"\n{a.frames} frames from {FIRST_FRAME} of a demo-like export, {a.threads} torch thread(s), "
          f"{os.cpu_count()} cores shared with other work; baseline = {a.base_commit}")
    hdr = (f"{'model':>5} {'R':>4} {'code':>8} {'s/frame':>8} {'grid pts':>9} {'net q':>9} "
           f"{'features':>9} {'MLP':>7} {'band':>7} {'mc+mesh':>8} {'data':>7}")
    print(hdr)
    for v, R, e in rows:
        for name in ("baseline", "new"):
            s = e[name]
            br = list(s["breakdown_s"].values())
            print(f"{v:>5} {R:>4} {name:>8} {s['seconds_per_frame']:>8.3f} {s['grid_points']:>9.0f} "
                  f"{s['network_queries']:>9.0f} " + " ".join(f"{x:>7.3f}" for x in br))
        c = e["new_vs_baseline"]
        line = (f"{'':>5} {'':>4} {'ratio':>8} {e['speedup']:>7.2f}x  queries {e['query_ratio']:.1f}x fewer; "
                f"max |dV|/V {c['max_volume_rel_diff']:.2e}, min grid IoU {c['min_grid_iou']:.5f} vs baseline")
        if "new_vs_dense" in e:
            d = e["new_vs_dense"]
            line += f"; vs dense: max |dV|/V {d['max_volume_rel_diff']:.2e}, min IoU {d['min_grid_iou']:.5f}"
        print(line)
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "speed.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
