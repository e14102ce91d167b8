"""Benchmark: near-surface (narrow-band) evaluation against the dense grid, and seconds per frame.

(a) the same image through both at 256^3 in one run: network queries, time, and the IoU between
    their occupancy grids (and meshes' volumes);
(b) seconds per frame at 256^3 with the bundled model, end to end from the network input:
    features + narrow band + marching cubes + mesh.
Prints a table and writes benchmarks/results/recon.json.

    python benchmarks/bench_recon.py [--dataset DATASET] [--resolution 256] [--variant C]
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

HERE = Path(__file__).parent


def sample_input(dataset: Path | None, model) -> np.ndarray:
    if dataset:
        from labkit.recon.data import load_split

        data, _, _ = load_split(dataset, "test", model.variant, limit=40)
        return data.inputs[len(data) // 2].astype(np.float32)
    # no dataset: render one frame of a spreading drop
    from labkit.recon.data import prepare_counts
    from labkit.synth.dataset import DatasetConfig, optics_for, sequence_of
    from labkit.synth.render import render

    cfg = DatasetConfig(size_px=model.view.size_px)
    job = {"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0}
    seq = sequence_of(job)
    r = render(seq.shape_at(3e-3), optics_for(seq, cfg.camera()))
    return prepare_counts(r.counts, model.variant, model.view)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--variant", default="C")
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    model = load_model(args.model, args.variant)
    x = sample_input(args.dataset, model)
    R = args.resolution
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
