"""The options of a reconstruction, as one typed, frozen object.

    opts = ReconOptions(resolution=128, carve=True, scale_free=True)
    reconstruct_recording(rec, model, mm_per_px, crosstalk, opts)

Every field changes what a reconstruction gives (except `mesh_format`, which only changes how a
mesh is written), so every field but that one is part of a run's spec
(labkit.analysis.runs.RunSpec).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from ..calib.substrate import KINDS as SUBSTRATE_KINDS  # "auto", "dark", "grey", "mirror"
from ..errors import LabkitError
from ..liquids import WATER, Liquid

MAX_RESOLUTION = 1024
MESH_FORMATS = ("ply", "stl", "obj", "glb")


def check_resolution(resolution: int) -> int:
    """`resolution` if it is a grid the narrow-band extraction can refine to (32 times a power of
    two, at most MAX_RESOLUTION voxels per side); LabkitError otherwise."""
    r = int(resolution)
    if r < 32 or r > MAX_RESOLUTION or r & (r - 1):
        allowed = ", ".join(str(32 << k) for k in range((MAX_RESOLUTION // 32).bit_length()))
        raise LabkitError(f"resolution {resolution}: expected 32 x a power of two ({allowed})")
    return r


@dataclass(frozen=True)
class ReconOptions:
    """How a sequence is reconstructed.

    resolution : grid cells per axis of the model's view (32 x a power of two).
    carve : cut the occupancy to the silhouette's cylinder (orthographic camera: nothing outside it).
    scale_free : the view follows the drop: scaled to its D0, and moved to it in free flight
        (labkit.recon.sequence); False: the model's fixed training view in mm, on the substrate.
    substrate_kind : "auto" (detected), "dark", "grey" or "mirror" (labkit.calib.substrate).
    line_row : the substrate line's row in camera px (None: detected).
    liquid : density, surface tension and viscosity (for We, Re, Oh in the drop measurement).
    dark : camera dark level in counts (None: from the data's darkest region).
    gain : counts of backlight signal the network sees as 1.0 (None: from frame 0's background).
    coarse : first grid of the narrow-band extraction (cells per axis).
    mesh_format : file format of the meshes written (ply, stl, obj, glb); not part of a run's spec.
    """

    resolution: int = 128
    carve: bool = True
    scale_free: bool = True
    substrate_kind: str = "auto"
    line_row: float | None = None
    liquid: Liquid = field(default=WATER)
    dark: float | None = None
    gain: float | None = None
    coarse: int = 32
    mesh_format: str = "ply"

    def __post_init__(self):
        check_resolution(self.resolution)
        if self.substrate_kind not in SUBSTRATE_KINDS:
            raise LabkitError(f"substrate kind {self.substrate_kind!r}: expected one of {', '.join(SUBSTRATE_KINDS)}")
        if self.mesh_format not in MESH_FORMATS:
            raise LabkitError(f"mesh format {self.mesh_format!r}: expected one of {', '.join(MESH_FORMATS)}")
        for name in ("line_row", "dark", "gain"):
            v = getattr(self, name)
            if v is not None and not (float(v) == float(v) and abs(float(v)) != float("inf")):
                raise LabkitError(f"{name} {v!r}: expected a finite number")
        if self.gain is not None and self.gain <= 0:
            raise LabkitError(f"gain {self.gain!r}: expected a positive number of counts")

    def replace(self, **changes) -> "ReconOptions":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["liquid"] = self.liquid.to_dict()
        return d
