"""The embedded default job: a simulated impact recorded, registered, measured and reconstructed.

No hardware and no downloads: the simulated camera renders a water drop hitting a substrate into
a real Photron export, a session file registers it, the calibration measures V_GT and U0, and the
bundled PIFu model reconstructs every frame; the volume over time is plotted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import yaml

from . import capture
from .io.session import Session
from .synth.camera import CameraSettings, record_impact
from .synth.impact import sequence_for

DEMO_RIG = {
    "name": "simulated rig (labkit demo)",
    "simulated": True,
    "camera": {"export_folder": "exports", "mm_per_px": 0.02, "fps": 7500, "width": 320, "height": 256},
}


def run_demo(out: str | Path, case: str = "flat", U0_m_s: float = 0.7, alpha_deg: float = 0.0, frames: int = 110,
             resolution: int = 128, variant: str = "C", model=None, log: Callable[[str], None] = print,
             progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Run the demo into folder `out`; returns the reconstruction summary of the recording."""
    from . import workflows

    out = Path(out)
    exports = out / "exports"
    exports.mkdir(parents=True, exist_ok=True)
    session_path = out / "session.h5"
    session = Session.create(session_path, name="labkit demo", rig_yaml=yaml.safe_dump(DEMO_RIG), exist_ok=True)
    header = exports / "drop_0001.cihx"
    st = CameraSettings(frames=frames)
    if not header.exists():
        log(f"simulated camera: recording a {case} impact (D0 2.1 mm, U0 {U0_m_s} m/s) at {st.fps:g} fps ...")
        seq = sequence_for(case, U0_m_s=U0_m_s, alpha_deg=alpha_deg)
        session.expect({"substrate": seq.substrate.name, "alpha_deg": alpha_deg, "drop_index": 1,
                        "protocol_step": "demo", "leds": {"red": {"on": True}, "green": {"on": True},
                                                          "blue": {"on": True}}})
        record_impact(header, seq, st, progress=(lambda k, n: progress("record", k, n)) if progress else None)
    rep = capture.ingest(session, exports)
    rid = (rep.added + rep.known)[0]
    log(f"session {session_path}: {rid} registered")
    meas = workflows.measure(session, [rid])[rid]
    log(f"measured: V_GT {meas['V_GT_mm3']:.3f} uL (+- {meas['V_GT_std_mm3']:.4f}), D0 {meas['D0_mm']:.3f} mm, "
        f"U0 {meas['U0_m_s']:.3f} m/s, We {meas['We']:.1f}, contact at frame {meas['contact_frame']}")
    total = frames

    def on_frame(rec_id, fr):
        if progress:
            progress("reconstruct", fr.index + 1, total)

    summ = workflows.reconstruct(session, [rid], model, variant, resolution, out_dir=out / "meshes",
                                 on_frame=on_frame)[rid]
    plot = workflows.volume_plot(session, rid, summ["run"], out / "volume.png")
    summ["plot"] = str(plot)
    summ["session"] = str(session_path)
    summ["measurement"] = meas
    return summ
