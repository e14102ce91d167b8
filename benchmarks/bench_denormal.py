"""Benchmark: what denormal floats cost the bundled model on the CPU, and what flushing them saves.

Training on from trained weights produces many float32 values below the normal range
(< 1.2e-38) in gradients and activations (the weights themselves hold none: see the table's
share); x86 cores compute on those slowly. labkit therefore switches
`torch.set_flush_denormal(True)` on before training and inference (`labkit.recon.train.flush_denormals`).
This script measures, in one run and on one thread, for the bundled model's weights and for
freshly initialised ones, with the switch off and on:

- one training step (batch 12, 2048 query points per image, all stacks' loss, RMSprop);
- one frame of inference at R^3 (features + narrow band + marching cubes), from a rendered frame;

and prints a table plus ratios, writing benchmarks/results/denormal.json.

    python benchmarks/bench_denormal.py [--variant C] [--resolution 128] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from bench_recon import sample_input  # this folder (python puts the script's folder first on the path)
from labkit.recon.infer import extract_narrow_band, load_model, mesh_from_field, network_field
from labkit.recon.model import PIFu

HERE = Path(__file__).parent


def denormal_share(model: torch.nn.Module) -> float:
    """Fraction of the parameters that are non-zero and below float32's normal range."""
    tiny = torch.finfo(torch.float32).tiny
    n = d = 0
    for p in model.parameters():
        a = p.detach().abs()
        d += int(((a > 0) & (a < tiny)).sum())
        n += a.numel()
    return d / n


def train_step_seconds(net: PIFu, repeats: int, points: int = 2048) -> float:
    g = torch.Generator().manual_seed(0)
    c = net.cfg.in_channels
    img = torch.rand(12, c, 128, 128, generator=g)
    pts = torch.rand(12, points, 3, generator=g) * 2 - 1
    lab = (torch.rand(12, points, generator=g) > 0.5).float()
    opt = torch.optim.RMSprop(net.parameters(), lr=1e-5)
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        loss = torch.stack([((p - lab) ** 2).mean() for p in net(img, pts)]).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return float(np.median(times[1:]))


def frame_seconds(model, x: np.ndarray, R: int, repeats: int) -> float:
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        nb = extract_narrow_band(network_field(model, x), R, coarse=32)
        mesh_from_field(nb, model.view)
        times.append(time.perf_counter() - t)
    return float(np.median(times[1:]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="C")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)

    model = load_model(None, args.variant)
    x = sample_input(None, model)
    trained = {k: v.clone() for k, v in model.net.state_dict().items()}
    rows = []
    for flush in (False, True):
        torch.set_flush_denormal(flush)
        for weights in ("bundled", "fresh"):
            torch.manual_seed(0)
            net = PIFu(model.net.cfg)
            if weights == "bundled":
                net.load_state_dict(trained)
            share = denormal_share(net)
            step = train_step_seconds(net, args.repeats)
            model.net.load_state_dict(net.state_dict())
            model.net.eval()
            frame = frame_seconds(model, x, args.resolution, args.repeats)
            rows.append({"flush_denormal": flush, "weights": weights, "denormal_parameter_share": share,
                         "train_step_s": step, f"frame_{args.resolution}_s": frame})
    torch.set_flush_denormal(True)
    key = f"frame_{args.resolution}_s"
    print(f"model {model.variant} ({model.sha256[:10]}), 1 thread, training step batch 12 x 2048 points, "
          f"inference {args.resolution}^3 narrow band")
    print(f"{'flush':6} {'weights':8} {'denormal params':>16} {'train step s':>13} {'frame s':>9}")
    for r in rows:
        print(f"{str(r['flush_denormal']):6} {r['weights']:8} {100 * r['denormal_parameter_share']:15.3f}% "
              f"{r['train_step_s']:13.3f} {r[key]:9.3f}")
    off, on = rows[0], rows[2]
    ratios = {"train_step_off_over_on": off["train_step_s"] / on["train_step_s"],
              "frame_off_over_on": off[key] / on[key]}
    print(f"bundled weights: flushing makes a training step x{ratios['train_step_off_over_on']:.2f} and a frame "
          f"x{ratios['frame_off_over_on']:.2f} faster")
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "denormal.json").write_text(json.dumps({"model_sha256": model.sha256, "rows": rows,
                                                                "ratios": ratios}, indent=1))


if __name__ == "__main__":
    main()
