"""Synthetic droplets: impact shapes with exact volume, the rig's optics, a geometric-optics
renderer, a simulated camera writing real Photron exports, and training datasets. (`render`
here is the submodule; the function is `labkit.synth.render.render`.)"""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "ImpactSequence": ".impact:ImpactSequence",
    "sequence_for": ".impact:sequence_for",
    "Sphere": ".shapes:Sphere",
    "Spheroid": ".shapes:Spheroid",
    "load_mesh": ".shapes:load_mesh",
    "RigOptics": ".optics:RigOptics",
    "Camera": ".optics:Camera",
    "Sensor": ".optics:Sensor",
    "CameraSettings": ".camera:CameraSettings",
    "record_impact": ".camera:record_impact",
    "truth_path_for": ".camera:truth_path_for",
    "DatasetConfig": ".dataset:DatasetConfig",
    "build_dataset": ".dataset:build_dataset",
    "shape_from_spec": ".files:shape_from_spec",
})
