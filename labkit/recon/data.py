"""Load a synthetic dataset (labkit.synth.dataset) as network-ready tensors.

Images go through the same preprocessing as real frames (unmix with the sensor's crosstalk,
shadowgraph mask, masked channels + mask). Points are normalised to the view: with h the view's
half-width, x_n = x/h, y_n = y/h, z_n = (z - z_c)/h, z_c the view's centre height.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import ModelError
from ..synth.dataset import load_manifest
from ..synth.optics import Sensor
from .preprocess import network_input, shadow_mask, unmix


@dataclass
class View:
    """The square view a model works in: side fov_mm, bottom at z_bottom_mm, size_px pixels."""

    fov_mm: float
    z_bottom_mm: float
    size_px: int

    @property
    def half(self) -> float:
        return self.fov_mm / 2

    @property
    def z_center(self) -> float:
        return self.z_bottom_mm + self.half

    def normalise(self, pts_mm: np.ndarray) -> np.ndarray:
        p = np.asarray(pts_mm, np.float32).copy()
        p[..., 0] /= self.half
        p[..., 1] /= self.half
        p[..., 2] = (p[..., 2] - self.z_center) / self.half
        return p

    def denormalise(self, pts_n: np.ndarray) -> np.ndarray:
        p = np.asarray(pts_n, np.float64).copy()
        p[..., 0] *= self.half
        p[..., 1] *= self.half
        p[..., 2] = p[..., 2] * self.half + self.z_center
        return p

    @property
    def substrate_row(self) -> float:
        """Continuous image row of z = 0 (rows at or below it are substrate)."""
        # rounded: a view scaled to a drop (fov and z_bottom times D0/D0_train) must keep the exact row
        # (120.00000000000001 would keep a substrate row in the mask after ceil())
        return round((self.z_bottom_mm + self.fov_mm) / (self.fov_mm / self.size_px), 9)

    def to_dict(self) -> dict:
        return {"fov_mm": self.fov_mm, "z_bottom_mm": self.z_bottom_mm, "size_px": self.size_px}


def prepare_counts(counts: np.ndarray, variant: str, view: View, sensor: Sensor | None = None,
                   glare: dict | None = None) -> np.ndarray:
    """Camera counts (S, S, 3) of a view-cropped frame -> network input (C, S, S) float32.

    `glare`: glare-channel options of `preprocess.network_input` (glare_gain, glare_dilate_px).
    """
    sensor = sensor or Sensor()
    lights, _ = unmix(counts, sensor.crosstalk, dark=sensor.dark_counts)
    blue = lights[..., 2]
    background = float(np.percentile(blue, 95))
    mask = shadow_mask(blue, background, substrate_row=view.substrate_row)
    return network_input(lights, mask, variant, gain=sensor.full_scale, **(glare or {}))


@dataclass
class SplitData:
    """Every sample of one split, in memory."""

    inputs: np.ndarray  # (N, C, S, S) float16
    points: np.ndarray  # (N, P, 3) float32, normalised
    labels: np.ndarray  # (N, P) uint8
    grid: np.ndarray  # (N, G^3/8) uint8 packed exact occupancy
    meta: list  # per sample: case, t_s, rotation, volume (view mm^3), view_scale, D0_mm, augment drawn

    def __len__(self):
        return len(self.inputs)


def load_split(folder: str | Path, split: str, variant: str, limit: int | None = None,
               progress=None, rotation_stride: int = 1, turn_views: bool = False,
               glare: dict | None = None) -> tuple[SplitData, View, dict]:
    """Read one split ('train', 'val' or 'test') of a dataset folder.

    `glare`: glare-channel options for C inputs (see `prepare_counts`); a model's own are
    `preprocess.input_options(model.meta["preprocess"])`.
    `rotation_stride` keeps every n-th view of each time step (n = 2: 20 deg steps of 36 views),
    from the first view, or with `turn_views` from view (time index mod n), so that consecutive
    time steps see the drop from different sides and the split as a whole covers every angle.
    """
    folder = Path(folder)
    man = load_manifest(folder)
    cfg = man["config"]
    view = View(cfg["fov_mm"], cfg["z_bottom_mm"], cfg["size_px"])
    shards = [s for s in man["shards"] if s["split"] == split and (folder / s["file"]).exists()]
    if not shards:
        raise ModelError(f"{folder}: no finished shards in split {split!r}")
    inputs, points, labels, grids, meta = [], [], [], [], []
    for k, s in enumerate(shards):
        with h5py.File(folder / s["file"], "r") as f:
            counts = f[f"counts_{variant}"][:]
            rots = json.loads(f.attrs["rotations_deg"])
            first = int(f.attrs["time_index"]) % rotation_stride if turn_views else 0
            keep = list(range(first, len(counts), rotation_stride)) or [0]
            drawn = json.loads(f.attrs["augment"]) if "augment" in f.attrs else [{}] * len(counts)
            for r in keep:
                inputs.append(prepare_counts(counts[r], variant, view, glare=glare).astype(np.float16))
                meta.append({"case": f.attrs["case"], "t_s": float(f.attrs["t_s"]), "rotation_deg": rots[r],
                             "volume_mm3": float(f.attrs["volume_mm3"]), "shard": s["file"],
                             "U0_m_s": float(f.attrs["U0_m_s"]), "alpha_deg": float(f.attrs["alpha_deg"]),
                             "time_index": int(f.attrs["time_index"]),
                             "view_scale": float(f.attrs.get("view_scale", 1.0)),
                             "augment": drawn[r],
                             **{k: float(f.attrs[k]) for k in ("aspect_eq", "aspect_spread", "D0_mm") if k in f.attrs}})
            points.append(view.normalise(f["points"][keep]))
            labels.append(f["labels"][keep])
            grids.append(f["grid"][keep])
        if progress:
            progress(k + 1, len(shards))
        if limit and len(inputs) >= limit:
            break
    data = SplitData(np.stack(inputs), np.concatenate(points), np.concatenate(labels), np.concatenate(grids), meta)
    if limit:
        data = SplitData(data.inputs[:limit], data.points[:limit], data.labels[:limit], data.grid[:limit],
                         data.meta[:limit])
    return data, view, man
