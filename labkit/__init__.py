"""labkit: droplet-impact lab toolkit.

Runs the rig (syringe dispenser, pulsed LEDs, Photron camera exports), calibrates the images and
reconstructs each frame's 3D gas-liquid interface with a PIFu network trained on synthetic
renderings of glare-point shadowgraphs (Dreisbach et al. 2023). Every result goes to one HDF5
session file.

The names below are the public Python API (imported on first use, so `import labkit` stays
cheap); the subpackages (`labkit.io`, `labkit.calib`, `labkit.analysis`, `labkit.recon`,
`labkit.synth`, `labkit.hardware`, `labkit.protocol`) curate theirs the same way.

    import labkit

    rec = labkit.open_recording("exports/drop_0001.cihx")     # frames: rec[i], len(rec), rec.header
    s = labkit.Session.create("run1.h5")                       # or labkit.Session("run1.h5")
    rid, _ = s.add_recording(rec.header_path, {"substrate": "PLA", "alpha_deg": 45})
    labkit.calibrate_scale(s, mm_per_px=0.02)
    m = labkit.measure(s, [rid])[rid]                          # V_GT_mm3, D0_mm, U0_m_s, We, ...
    summary = labkit.reconstruct(s, [rid], "bundled-C")[rid]   # delta_V, sigma_V, ...
    rows, summary = labkit.read_reconstruction(s, rid)         # per-frame volume_mm3, t_s, ok, ...
"""

from ._lazy import lazy_names

__version__ = "0.1.0"

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    # files
    "open_recording": ".io.recording:open",   # any format: Photron, image folder, TIFF stack
    "open_export": ".io.recording:open",      # the same (the name earlier releases used)
    "Session": ".io.session:Session",
    "LabkitError": ".errors:LabkitError",
    # a session's recordings: calibrate, measure, reconstruct, read back
    "session_for": ".analysis.session_ops:session_for",
    "calibration_for": ".analysis.session_ops:calibration_for",
    "calibrate_scale": ".analysis.calibrate:calibrate_scale",
    "calibrate_crosstalk": ".analysis.calibrate:calibrate_crosstalk",
    "measure": ".analysis.measure:measure",
    "measure_each": ".analysis.measure:measure_each",
    "read_measurement": ".analysis.measure:read_measurement",
    "reconstruct": ".analysis.reconstruct:reconstruct",
    "read_reconstruction": ".analysis.runs:read_run",
    "load_model": ".recon.infer:load_model",
    "volume_plot": ".plotting:volume_plot",
    "contour_plot": ".plotting:contour_plot",
    "write_report": ".report:write_report",
    # exports into a session
    "ingest": ".capture:ingest",
    "watch": ".capture:watch",
    # the rig and its protocols
    "load_rig": ".config:load_rig",
    "open_rig": ".hardware.rig:open_rig",
    "load_protocol": ".protocol.schema:load_protocol",
    "Runner": ".protocol.runner:Runner",
    "run_demo": ".demo:run_demo",
    # synthetic data and training
    "build_dataset": ".synth.dataset:build_dataset",
    "train": ".recon.train:train",
})
