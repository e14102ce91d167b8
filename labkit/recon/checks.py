"""Checks of a reconstruction against what the camera saw: silhouette, depth extent, volume.

    values, bits, reason = check_frame(field_result, mesh, silhouette_field, V_GT)

A failed check marks the frame suspect (bits of CHECK_BITS, the reason in words) but keeps its
volume: the checks say where to look, they do not decide what is true.
"""

from __future__ import annotations

from typing import Callable

import numpy as np


#: a frame is suspect when its reconstruction's silhouette overlaps the camera's by less than this
MIN_REPROJECTION_IOU = 0.9
#: ... when its depth (y) extent is this far from its in-plane (x) width (ratio or its inverse)
MAX_DEPTH_RATIO = 1.7
#: ... when its volume is this far from V_GT (relative)
MAX_VOLUME_ERROR = 0.15

CHECK_BITS = {"reprojection": 1, "depth": 2, "volume": 4}


def check_frame(res, mesh, sil_field: Callable, V_GT: float | None,
                volume_mm3: float | None = None) -> tuple[dict, int, str]:
    """Reprojection IoU, depth/width ratio and V/V_GT of one reconstruction; (values, check bits, reason).

    `volume_mm3`: the mesh's volume when the caller has it (else the mesh's own)."""
    n = res.resolution
    proj = np.zeros((n + 1, n + 1), bool)  # (x, z) nodes: anything along the camera axis
    sx, _, sz = res.box_slices
    proj[sx, sz] = (res.box > 0.5).any(axis=1)  # outside the box every node is below 0.5
    ax = np.arange(n + 1) / n * 2.0 - 1.0
    X, Z = np.meshgrid(ax, ax, indexing="ij")
    seen = sil_field(np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)).reshape(X.shape) > 0.5
    union = (proj | seen).sum()
    iou = float((proj & seen).sum() / union) if union else 1.0
    vals = {"reproj_iou": iou, "depth_ratio": float("nan"), "volume_ratio": float("nan")}
    bits, why = 0, []
    if iou < MIN_REPROJECTION_IOU:
        bits |= CHECK_BITS["reprojection"]
        why.append(f"silhouette reprojection IoU {iou:.2f} < {MIN_REPROJECTION_IOU}")
    if len(mesh.faces):
        ext = mesh.bounds[1] - mesh.bounds[0]
        if ext[0] > 0:
            r = float(ext[1] / ext[0])
            vals["depth_ratio"] = r
            if not 1 / MAX_DEPTH_RATIO <= r <= MAX_DEPTH_RATIO:
                bits |= CHECK_BITS["depth"]
                why.append(f"depth extent {ext[1]:.2f} mm vs in-plane width {ext[0]:.2f} mm (ratio {r:.2f})")
    if V_GT and np.isfinite(V_GT) and len(mesh.faces):
        q = float(mesh.volume if volume_mm3 is None else volume_mm3) / V_GT
        vals["volume_ratio"] = q
        if abs(q - 1) > MAX_VOLUME_ERROR:
            bits |= CHECK_BITS["volume"]
            why.append(f"volume {100 * (q - 1):+.0f} % off V_GT")
    return vals, bits, "; ".join(why)
