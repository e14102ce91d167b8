"""Benchmark: near-surface (narrow-band) evaluation against the dense grid, and seconds per frame.

(a) the same image through both at 256^3 in one run: network queries, time, and the IoU between
    their occupancy grids (and meshes' volumes);
(b) seconds per frame at 256^3 with the bundled model, end to end from the network input:
    features + narrow band + marching cubes + mesh.
(c) --full-size: the cost of the paper's full-size network (4 stacks x 256 channels, 512 px input,
    MLP [257, 1024, 512, 256, 128, 1]) at R^3 (default 512), the target being <= 1 s per frame on
    a GPU. No trained full-size model ships, so the surface (and hence the narrow band's query
    points, level by level) comes from the bundled model's field, and the full-size network, with
    its initial weights, is evaluated on exactly those points: features of a 512 px image, every
    query of every level, in the same batches. The cost does not depend on the weights.
Prints a table and writes benchmarks/results/recon_R.json (recon_full_R.json for --full-size).

    python benchmarks/bench_recon.py [--dataset DATASET] [--resolution 256] [--variant C]
    python benchmarks/bench_recon.py --full-size --resolution 512      # on a GPU
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from labkit.recon.infer import extract_dense, extract_narrow_band, load_model, mesh_from_field, network_field
from labkit.recon.preprocess import input_options

HERE = Path(__file__).parent


def sample_input(dataset: Path | None, model) -> np.ndarray:
    if dataset:
        from labkit.recon.data import load_split

        data, _, _ = load_split(dataset, "test", model.variant, limit=40, glare=input_options(model.meta["preprocess"]))
        return data.inputs[len(data) // 2].astype(np.float32)
    # no dataset: render one frame of a spreading drop
    from labkit.recon.data import prepare_counts
    from labkit.synth.dataset import DatasetConfig, optics_for, sequence_of
    from labkit.synth.render import render

    cfg = DatasetConfig(size_px=model.view.size_px)
    job = {"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0}
    seq = sequence_of(job)
    r = render(seq.shape_at(3e-3), optics_for(seq, cfg.camera()))
    return prepare_counts(r.counts, model.variant, model.view, glare=input_options(model.meta["preprocess"]))


def full_size_timing(model, x: np.ndarray, R: int, repeats: int = 3) -> dict:
    """(c): time the full-size PIFu on the queries of a narrow band found with `model` (see above)."""
    from labkit.recon.model import PIFu, PIFuConfig

    dev = model.device
    big = PIFu(PIFuConfig(in_channels=x.shape[0], variant=model.variant)).to(dev).eval()
    small_field = network_field(model, x)
    batches: list[np.ndarray] = []

    def recording_field(points):  # remember the query batches the narrow band asks for
        batches.append(np.ascontiguousarray(points, np.float32))
        return small_field(points)

    extract_narrow_band(recording_field, R, coarse=32)
    queries = sum(len(b) for b in batches)
    img = torch.nn.functional.interpolate(torch.from_numpy(x)[None].float(), size=(512, 512), mode="bilinear",
                                          align_corners=False).to(dev)
    chunk = 1 << 18 if dev.type == "cuda" else 1 << 16
    dtype_runs = [("float32", torch.float32)] + ([("float16 autocast", torch.float16)] if dev.type == "cuda" else [])
    out = {"queries": queries, "levels": len(batches), "parameters": sum(p.numel() for p in big.parameters())}
    for name, dt in dtype_runs:
        times = []
        for _ in range(repeats + 1):  # the first run warms up (cuDNN, allocator)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            with torch.no_grad(), torch.autocast(dev.type, dtype=dt, enabled=dt != torch.float32):
                feats = big.features(img)[-1]
                for b in batches:
                    for s0 in range(0, len(b), chunk):
                        big.query(feats, torch.from_numpy(b[s0:s0 + chunk]).to(dev)[None])
            if dev.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
        out[name] = {"seconds_median": float(np.median(times[1:])), "seconds_all": times[1:]}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--variant", default="C")
    ap.add_argument("--model", default=None)
    ap.add_argument("--full-size", action="store_true", help="(c): time the paper's full-size network instead")
    args = ap.parse_args()
    model = load_model(args.model, args.variant)
    x = sample_input(args.dataset, model)
    R = args.resolution
    if args.full_size:
        res = full_size_timing(model, x, R)
        res.update({"resolution": R, "device": str(model.device), "gpu": torch.cuda.get_device_name(0)
                    if model.device.type == "cuda" else None, "threads": torch.get_num_threads()})
        print(f"full-size PIFu ({res['parameters'] / 1e6:.1f} M parameters) at {R}^3 on {res['gpu'] or res['device']}: "
              f"{res['queries']} queries in {res['levels']} levels")
        for k in ("float32", "float16 autocast"):
            if k in res:
                print(f"  {k:17} {res[k]['seconds_median']:8.3f} s per frame (median of {len(res[k]['seconds_all'])})")
        (HERE / "results").mkdir(exist_ok=True)
        (HERE / "results" / f"recon_full_{R}.json").write_text(json.dumps(res, indent=1))
        return
    out = {"resolution": R, "device": str(model.device), "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
           "model_sha256": model.sha256}
    # (b) end to end, narrow band, twice (the first warms up)
    for _ in range(2):
        t = time.perf_counter()
        f = network_field(model, x)
        nb = extract_narrow_band(f, R, coarse=32)
        mesh = mesh_from_field(nb, model.view)
        t_nb = time.perf_counter() - t
    out["narrow_band"] = {"seconds": t_nb, "queries": nb.queries, "volume_mm3": float(mesh.volume)}
    # (a) dense reference
    t = time.perf_counter()
    dense = extract_dense(network_field(model, x), R)
    mesh_d = mesh_from_field(dense, model.view)
    t_dense = time.perf_counter() - t
    a, b = nb.values > 0.5, dense.values > 0.5
    iou = float((a & b).sum() / max((a | b).sum(), 1))
    out["dense"] = {"seconds": t_dense, "queries": dense.queries, "volume_mm3": float(mesh_d.volume)}
    out["query_ratio"] = dense.queries / nb.queries
    out["time_ratio"] = t_dense / t_nb
    out["grid_iou_narrow_vs_dense"] = iou
    print(f"{R}^3, model {model.variant} ({model.sha256[:10]}), {out['device']}, {out['threads']} threads")
    print(f"{'method':12} {'queries':>12} {'seconds':>9} {'volume uL':>10}")
    print(f"{'dense':12} {dense.queries:12d} {t_dense:9.2f} {mesh_d.volume:10.4f}")
    print(f"{'narrow band':12} {nb.queries:12d} {t_nb:9.2f} {mesh.volume:10.4f}")
    print(f"queries x{out['query_ratio']:.1f} fewer, time x{out['time_ratio']:.1f} less, occupancy IoU {iou:.5f}")
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / f"recon_{R}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
