"""3D reconstruction with PIFu: the network, its training, inference (narrow-band extraction,
meshes in mm) and the per-recording pipeline. (`train` here is the submodule; the function is
`labkit.train` / `labkit.recon.train.train`.)"""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "LoadedModel": ".infer:LoadedModel",
    "load_model": ".infer:load_model",
    "reconstruct_recording": ".pipeline:reconstruct_recording",
    "calibrate_sequence": ".pipeline:calibrate_sequence",
    "FrameResult": ".pipeline:FrameResult",
    "SequenceResult": ".pipeline:SequenceResult",
    "unmix": ".preprocess:unmix",
    "shadow_mask": ".preprocess:shadow_mask",
    "View": ".data:View",
    "PIFu": ".model:PIFu",
    "PIFuConfig": ".model:PIFuConfig",
    "TrainConfig": ".train:TrainConfig",
})
