"""`labkit train`: train a PIFu model on a synthetic dataset."""

from __future__ import annotations

from pathlib import Path

import click

from ._common import err_console, plain
from .params import ModelFamily


def _check_points(dataset: Path, points: int) -> None:
    """Refuse --points beyond the occupancy samples each image of the dataset holds."""
    from ..errors import LabkitError
    from ..synth.dataset import load_manifest

    have = int(load_manifest(dataset)["config"]["points"])
    if not 0 < points <= have:
        raise LabkitError(f"--points {points}: {dataset} holds {have} occupancy samples per image; "
                          f"give --points {have} or fewer (or build the dataset with --points {points})")


@click.command()
@click.argument("dataset", type=click.Path(exists=True, path_type=Path))
@click.option("--variant", type=ModelFamily(), default="C", show_default=True,
              help="Model family: C / glare-points (RGB glare points); E / silhouette (shadowgraph only).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder (checkpoints, logs, model).")
@click.option("--size", type=click.Choice(["small", "full"]), default="small", show_default=True)
@click.option("--epochs", default=8, show_default=True)
@click.option("--milestones", default="4,6", show_default=True, help="Epochs after which lr drops x0.1.")
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--batch", default=12, show_default=True)
@click.option("--points", default=2048, show_default=True, help="Query points per image and step.")
@click.option("--feature-stride", type=click.Choice(["2", "4"]), default="2", show_default=True,
              help="Small network: feature maps at 1/2 of the input (the bundled models) or 1/4 (PIFu's; ~2.5x "
                   "faster, less accurate on thin lamellae).")
@click.option("--rotation-stride", default=1, show_default=True, help="Train on every n-th view of a time step.")
@click.option("--turn-views", is_flag=True, help="Start that stride at view (time index mod n), so every angle is seen.")
@click.option("--hg-depth", default=2, show_default=True,
              help="Small network: levels of each hourglass (2 as in PIFu; 4 reaches across the whole drop).")
@click.option("--global-channels", default=0, show_default=True,
              help="Small network: an image-wide code of this many channels appended to every query (0: PIFu).")
@click.option("--turn-weight", default=0.0, show_default=True,
              help="With --global-channels: also fit the footprint's principal axis from the global code, with this loss weight.")
@click.option("--canonical-turn", is_flag=True,
              help="Train on one canonical turn of the drop (views turned the other way mirrored in depth) with a "
                   "turn classifier that mirrors the answer back at inference.")
@click.option("--glare-gain", default=1.0, show_default=True,
              help="Variant C: multiply the glare (red, green) channels by this.")
@click.option("--glare-dilate", default=0, show_default=True,
              help="Variant C: grow each glare point by a disk of this radius, px.")
@click.option("--e-input", type=click.Choice(["silhouette", "backlight"]), default="silhouette", show_default=True,
              help="Variant E: what it sees. 'silhouette': the shadowgraph contour alone (the paper's DFS2023E); "
                   "'backlight': also the backlight seen through the drop, which carries depth (labkit's E before).")
@click.option("--seed", default=0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.pt.")
@click.option("--max-minutes", type=float, help="Stop (resumably) after this long.")
@click.option("--threads", type=int, help="CPU threads for torch.")
@click.option("--init", "init", type=click.Path(exists=True, dir_okay=False),
              help="Start from the weights of this model file (same network), e.g. a bundled model, "
                   "to fine-tune it on a new dataset.")
def train(dataset, variant, out, size, epochs, milestones, lr, batch, points, feature_stride, rotation_stride, turn_views,
          hg_depth, global_channels, turn_weight, canonical_turn, glare_gain, glare_dilate, e_input, seed, resume, max_minutes,
          threads, init):
    """Train a PIFu model on a synthetic DATASET (the paper's schedule by default)."""
    from ..recon.train import TrainConfig
    from ..recon.train import train as run_training

    _check_points(dataset, points)
    cfg = TrainConfig(variant=variant, size=size, epochs=epochs,
                      milestones=[int(m) for m in milestones.split(",") if m], lr=lr, batch=batch,
                      points_per_sample=points, feature_stride=int(feature_stride), hg_depth=hg_depth,
                      global_channels=global_channels, turn_weight=turn_weight, rotation_stride=rotation_stride, turn_views=turn_views,
                      canonical_turn=canonical_turn,
                      glare_gain=glare_gain, glare_dilate_px=glare_dilate, e_input=e_input, seed=seed, max_minutes=max_minutes, threads=threads,
                      init=str(init) if init else None)
    run_training(dataset, out, cfg, resume=resume, log=lambda m: err_console.print(plain(m), highlight=False))


@click.command("train-turn")
@click.argument("model", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The new model file.")
@click.option("--channels", default=None,
              help="Input channels the classifier sees: 'all' (the default; the bundled models), 'glare' (C: red, "
                   "green and mask only, so that the glare points alone decide the turn), or numbers like 0,1,3.")
@click.option("--epochs", type=click.IntRange(min=1), default=40, show_default=True)
@click.option("--batch", type=click.IntRange(min=1), default=32, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--flip/--no-flip", default=True, show_default=True,
              help="Also train on each view mirrored left-right (red and green swapped, the turn reversed).")
@click.option("--resume", is_flag=True, help="Continue from OUT.turn-ckpt.")
@click.option("--threads", type=int, help="CPU threads for torch.")
def train_turn(model, dataset, out, channels, epochs, batch, lr, seed, flip, resume, threads):
    """Refit the turn classifier of a canonical-turn MODEL on DATASET, its occupancy network frozen.

    The new file keeps MODEL's network and records how its classifier was trained; the epoch with
    the best validation accuracy is kept.
    """
    from ..recon.turn import TurnTrainConfig
    from ..recon.turn import train_turn as run

    import shlex
    import sys

    cfg = TurnTrainConfig(channels=channels, epochs=epochs, batch=batch, lr=lr, seed=seed, flip=flip,
                          threads=threads)
    run(model, dataset, out, cfg, resume=resume, log=lambda m: err_console.print(plain(m), highlight=False),
        command="labkit " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
