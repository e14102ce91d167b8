"""Script a session with labkit's Python API: open an export, make a session, measure the drop,
reconstruct the recording and read the results back.

    python examples/api_session.py EXPORT.cihx [MODEL]     # MODEL: a model file, default bundled-C
"""

import sys

import labkit

export = sys.argv[1]                       # a Photron export: .cihx/.cih + .mraw
model = sys.argv[2] if len(sys.argv) > 2 else "bundled-C"

rec = labkit.open_export(export)           # lazy: rec[i] is frame i in counts, (H, W) or (H, W, 3)
print(f"{len(rec)} frames of {rec.header.width}x{rec.header.height} at {rec.header.fps:g} fps")

s = labkit.Session.create("run1.h5", exist_ok=True)         # or labkit.Session("run1.h5")
rid, _ = s.add_recording(export, {"substrate": "SiOx", "alpha_deg": 0.0})
labkit.calibrate_scale(s, mm_per_px=0.04, source="calibration target")
# a real colour camera also needs its crosstalk: labkit.calibrate_crosstalk(s, red, green, blue)

m = labkit.measure(s, [rid])[rid]
print(f"V_GT {m['V_GT_mm3']:.3f} uL, U0 {m['U0_m_s']:.3f} m/s, We {m['We']:.1f}, "
      f"contact at frame {m['contact_frame']}")

labkit.reconstruct(s, [rid], model, resolution=64, frames=(46, len(rec)))
rows, summary = labkit.read_reconstruction(s, rid)          # rows: one entry per frame
ok = rows["ok"] == 1
print(f"{ok.sum()} of {len(ok)} frames reconstructed; V/V_GT from {rows['volume_mm3'][ok].min() / m['V_GT_mm3']:.2f} "
      f"to {rows['volume_mm3'][ok].max() / m['V_GT_mm3']:.2f}; delta_V {100 * summary['delta_V']:.1f} %")
