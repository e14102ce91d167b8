"""The embedded default job: one drop on the simulated rig, measured and reconstructed.

No hardware and no downloads. A one-drop protocol runs on the simulated rig through the real
drivers: the GRBL simulator's syringe forms a drop (Tate's law) that detaches and falls, the
armed pulse generator triggers the simulated camera, which renders the impact with the rig's
optics into a real Photron export; the runner registers it in the session; the calibration
measures V_GT and U0 from the falling drop and the bundled PIFu model reconstructs every frame.
The volume over time is plotted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import yaml

from .config import RigConfig
from .errors import LabkitError
from .hardware.rig import open_rig
from .io.session import Session
from .protocol.runner import Runner
from .protocol.schema import Protocol


def demo_rig(out: Path, frames: int, pre_trigger_frames: int = 50) -> RigConfig:
    """The simulated rig of the demo, its files under `out`: `frames` frames per export, of which
    `pre_trigger_frames` come before the drop touches the substrate."""
    return RigConfig.model_validate({
        "name": "simulated rig (labkit demo)", "simulated": True, "base_dir": str(out),
        "dispenser": {"drop": {"step_ul": 0.25, "rate_ul_s": 5.0, "max_ul": 15}},
        "camera": {"export_folder": "exports", "mm_per_px": 0.02, "fps": 7500, "width": 320, "height": 256,
                   "settle_s": 0.2, "export_timeout_s": 300},
        "simulation": {"camera_mode": "render", "frames": frames, "pre_trigger_frames": pre_trigger_frames,
                        "fall_height_mm": 25.0},
    })


def demo_protocol(substrate: str, alpha_deg: float) -> Protocol:
    return Protocol.model_validate({"name": "labkit demo", "steps": [
        {"prompt": {"message": f"Mount the {substrate} substrate (alpha = {alpha_deg:g} deg)"}},
        {"drop_series": {"drops": 1, "substrate": substrate, "alpha_deg": alpha_deg}},
    ]})


def run_demo(out: str | Path, case: str = "flat", alpha_deg: float = 0.0, frames: int = 110,
             resolution: int = 128, variant: str = "C", model=None, log: Callable[[str], None] = print,
             progress: Callable[[str, int, int], None] | None = None, pre_trigger_frames: int = 50) -> dict:
    """Run the demo into folder `out`; returns the reconstruction summary of the recording.

    `frames` frames are recorded, `pre_trigger_frames` of them before contact (the measurement
    averages the last complete ones in flight), and reconstructed on a `resolution`^3 grid.
    """
    from .analysis.measure import measure
    from .analysis.reconstruct import reconstruct
    from .plotting import volume_plot

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    substrate = {"flat": "SiOx"}.get(case, case)
    cfg = demo_rig(out, frames, pre_trigger_frames)
    session = Session.create(out / "session.h5", name="labkit demo", rig_yaml=yaml.safe_dump(cfg.model_dump()),
                             exist_ok=True)
    proto = demo_protocol(substrate, alpha_deg)
    held = session.recordings()
    if held:
        # a folder of an earlier demo: its recording is continued, so it must be the one asked for
        h = held[0].get("header", {})
        if (h.get("frames"), h.get("start_frame")) != (frames, -pre_trigger_frames):
            raise LabkitError(f"{out} holds a demo recording of {h.get('frames')} frames "
                              f"({-(h.get('start_frame') or 0)} before contact), not {frames} ({pre_trigger_frames} "
                              "before contact): give another --out, or the settings of that demo")
    else:
        rig = open_rig(cfg)
        rig.stage.set(substrate, alpha_deg).wait()
        log(f"simulated rig: forming a drop and recording its impact on {substrate} at {cfg.camera.fps:g} fps "
            f"({frames} frames, {pre_trigger_frames} before contact, rendered) ...")
        runner = Runner(proto, rig, session, resume=True, confirm=lambda m: log(f"operator: {m} (auto-confirmed)"),
                        log=log, progress=(lambda k, n, u: progress("protocol", k, n)) if progress else None,
                        resume_hint=f"Run `labkit demo` again with the same output folder ({out}) to continue.")
        try:
            runner.run()
        finally:
            rig.close()
    rid = session.recordings()[0]["id"]
    log(f"session {session.path}: {rid} registered")
    meas = measure(session, [rid])[rid]
    log(f"measured: V_GT {meas['V_GT_mm3']:.3f} uL, D0 {meas['D0_mm']:.3f} mm, U0 {meas['U0_m_s']:.3f} m/s, "
        f"We {meas['We']:.1f}, contact at frame {meas['contact_frame']}")

    def on_frame(rec_id, fr):
        if progress:
            progress("reconstruct", fr.index + 1, frames)

    # the simulated camera wrote the drop's true shapes beside the export: evaluate against them
    from .synth.camera import truth_path_for

    truth = truth_path_for(session.export_path(session.recording(rid)))
    which = ("the bundled model" if model is None else f"model {model}" if isinstance(model, (str, Path))
             else "the given model")
    log(f"reconstructing {frames} frames on a {resolution}^3 grid with {which}, variant {variant} ...")
    summ = reconstruct(session, [rid], model, variant, resolution, out_dir=out / "meshes",
                       truth=truth if truth.exists() else None, on_frame=on_frame)[rid]
    summ["plot"] = str(volume_plot(session, rid, summ["run"], out / "volume.png"))
    summ["recording"] = rid
    summ["session"] = str(session.path)
    summ["measurement"] = meas
    return summ
