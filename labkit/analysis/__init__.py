"""The analysis layer over a session: calibrate, measure and reconstruct its recordings.

Each function takes a `labkit.io.session.Session`, stores its results in the session's HDF5
groups and returns them as plain dicts. (`measure` and `reconstruct` themselves are
`labkit.measure` / `labkit.reconstruct`: here those names are the submodules.)
"""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "Calibration": ".session_ops:Calibration",
    "calibration_for": ".session_ops:calibration_for",
    "scale_of": ".session_ops:scale_of",
    "crosstalk_of": ".session_ops:crosstalk_of",
    "session_for": ".session_ops:session_for",
    "calibrate_scale": ".calibrate:calibrate_scale",
    "calibrate_crosstalk": ".calibrate:calibrate_crosstalk",
    "store_synthetic_crosstalk": ".calibrate:store_synthetic_crosstalk",
    "measure_recording": ".measure:measure_recording",
    "measure_each": ".measure:measure_each",
    "read_measurement": ".measure:read_measurement",
    "count_frames": ".reconstruct:count_frames",
    "check_resolution": "..recon.options:check_resolution",
    "runs_of": ".runs:runs_of",
    "read_reconstruction": ".runs:read_run",
})
