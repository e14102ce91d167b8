"""labkit.bluesky: labkit's devices in a real RunEngine on the simulated rig - a count with the
camera (each trigger records an export), a dispense as a `set`, the static description and
configuration (no device I/O), and a failing or interrupted plan that ends in the rig's safe stop."""

import pytest
import yaml

bluesky = pytest.importorskip("bluesky", reason="the optional extra labkit[bluesky] (ophyd, bluesky) is not installed")
pytest.importorskip("ophyd", reason="the optional extra labkit[bluesky] (ophyd, bluesky) is not installed")

from bluesky import RunEngine  # noqa: E402
from bluesky import plan_stubs as bps  # noqa: E402
from bluesky import plans as bp  # noqa: E402

from labkit import capture  # noqa: E402
from labkit.bluesky import as_bluesky  # noqa: E402
from labkit.config import load_rig  # noqa: E402
from labkit.hardware.rig import open_rig  # noqa: E402


def _rig(tmp_path, dispenser="grbl"):
    """A connected simulated rig with a fast camera (8 frames of 48 x 40 px) and the `dispenser` backend."""
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump({
        "name": "bluesky rig", "simulated": True, "dispenser": {"backend": dispenser, "timeout_s": 0.5},
        "camera": {"export_folder": "exports", "width": 48, "height": 40, "mm_per_px": 0.1},
        "simulation": {"camera_mode": "fast", "frames": 8, "pre_trigger_frames": 4}}))
    return open_rig(load_rig(p)).connect()


def test_count_with_the_camera_and_a_dispense_as_a_set(tmp_path):
    rig = _rig(tmp_path)
    sim = rig.simulation
    devs = as_bluesky(rig)
    docs = []
    RE = RunEngine({})
    RE.subscribe(lambda name, doc: docs.append((name, doc)))
    try:
        RE(bp.count([devs["camera"], devs["dispenser"]], num=2))
        z0 = sim.grbl.pos[2]

        def dispense_plan():
            yield from bps.open_run()
            yield from bps.mv(devs["dispenser"], 1.5)  # a set: dispense 1.5 uL
            yield from bps.trigger_and_read([devs["dispenser"]])
            yield from bps.close_run()
        RE(dispense_plan())
    finally:
        rig.safe_stop()
        rig.close()
    events = [d for n, d in docs if n == "event"]
    assert len(events) == 3
    assert [e["data"]["camera_recordings"] for e in events[:2]] == [1, 2]  # one export per trigger
    assert len(capture.find_headers(tmp_path / "exports")) == 2
    # the firmware moves whole motor steps: 1.5 uL is 22.47 steps, so 22 steps (1.469 uL) are pushed
    sy = rig.dispenser.syringe
    step_ul = sy.ul_per_mm / sy.steps_per_mm
    assert events[2]["data"]["dispenser_dispensed_ul"] == pytest.approx(1.5, abs=0.5 * step_ul)
    assert sim.grbl.pos[2] - z0 == pytest.approx(1.5 / sy.ul_per_mm, abs=0.5 / sy.steps_per_mm)
    desc = [d for n, d in docs if n == "descriptor"][0]
    assert desc["data_keys"]["dispenser_z_mm"]["dtype"] == "number"
    assert [d["exit_status"] for n, d in docs if n == "stop"] == ["success", "success"]


def test_configuration_is_static_and_a_failing_plan_ends_in_the_rigs_safe_stop(tmp_path):
    rig = _rig(tmp_path)
    devs = as_bluesky(rig)
    stops = []
    real = rig.safe_stop
    rig.safe_stop = lambda: stops.append(real()) or stops[-1]
    try:
        cfg = devs["dispenser"].read_configuration()
        assert cfg["dispenser_backend"]["value"] == "grbl" and cfg["dispenser_push_direction"]["value"] in ("+Z", "-Z")
        assert set(devs["dispenser"].describe_configuration()) == set(cfg)
        assert devs["leds"].read_configuration()["leds_backend"]["value"] == "pulsegen"

        def failing_plan():
            yield from bps.open_run()
            yield from bps.mv(devs["dispenser"], 0.5)
            raise RuntimeError("the plan failed after a move")
        RE = RunEngine({})
        with pytest.raises(RuntimeError, match="the plan failed after a move"):
            RE(failing_plan())
        assert stops, "the RunEngine's stop of the touched dispenser did not reach the rig's safe stop"
        assert stops[-1].motion_stopped and stops[-1].leds_off
        assert devs["dispenser"].last_stop is stops[-1]
    finally:
        rig.safe_stop = real
        rig.safe_stop()
        rig.close()


def _links(rig):
    """The serial links of the rig's dispenser and pulse generator."""
    return [rig.dispenser.link, rig.leds.gen.link]


@pytest.mark.parametrize("dispenser", ["grbl", "ne1000"])
def test_describe_and_configuration_touch_no_device(tmp_path, dispenser):
    rig = _rig(tmp_path, dispenser)
    devs = as_bluesky(rig)
    try:
        readings = {name: d.read() for name, d in devs.items()}  # with device I/O, before it is forbidden
        asked = []

        def no_io(*a, **k):
            asked.append(a)
            raise AssertionError("device I/O during describe/read_configuration")
        for link in _links(rig):
            link._need_port = no_io  # every write and read of a link goes through it
        for d in devs.values():
            d.device.read = no_io
        for name, d in devs.items():
            desc, cfg, cdesc = d.describe(), d.read_configuration(), d.describe_configuration()
            assert set(desc) == set(readings[name]), name  # every key read() gives, and no other
            for key, v in readings[name].items():
                want = {bool: "boolean", int: "integer", float: "number", str: "string"}[type(v["value"])]
                assert desc[key]["dtype"] == want and desc[key]["shape"] == [], (key, desc[key], v)
            assert set(cdesc) == set(cfg) and cfg, name
        assert asked == []
        volume = {"grbl": "dispenser_dispensed_ul", "ne1000": "dispenser_infused_ul"}[dispenser]
        assert devs["dispenser"].describe()[volume]["units"] == "uL"
        assert devs["dispenser"].read_configuration()["dispenser_backend"]["value"] == dispenser
        assert devs["leds"].describe()["leds_red_width_s"]["units"] == "s"
        assert devs["stage"].describe()["stage_alpha_deg"]["units"] == "deg"
    finally:
        for link in _links(rig):
            link.__dict__.pop("_need_port", None)
        for d in devs.values():
            d.device.__dict__.pop("read", None)
        rig.safe_stop()
        rig.close()


def test_an_interrupted_plan_stops_every_moved_device_through_the_safe_stop(tmp_path):
    from bluesky.utils import RunEngineInterrupted

    rig = _rig(tmp_path)
    sim = rig.simulation
    devs = as_bluesky(rig)
    stops = []
    real = rig.safe_stop
    rig.safe_stop = lambda: stops.append(real()) or stops[-1]
    docs = []
    try:
        def paused_plan():
            yield from bps.open_run()
            yield from bps.mv(devs["stage"], ("PDMS", 45.0))
            yield from bps.mv(devs["dispenser"], 0.5)
            rig.leds.arm()  # the LEDs flash until the safe stop turns them off
            yield from bps.checkpoint()
            yield from bps.pause()  # as Ctrl-C would
            yield from bps.mv(devs["dispenser"], 0.5)  # never reached: the plan is aborted
            yield from bps.close_run()
        RE = RunEngine({})
        RE.subscribe(lambda name, doc: docs.append((name, doc)))
        with pytest.raises(RunEngineInterrupted):
            RE(paused_plan())
        assert RE.state == "paused"
        assert len(stops) == 2, "pausing must stop both moved devices (stage, dispenser) through the safe stop"
        assert all(s.motion_stopped and s.leds_off for s in stops)
        assert not sim.pulsegen.running and all(ch["STAT"] == "0" for ch in sim.pulsegen.ch.values())
        z_moved = sim.grbl.pos[2]
        RE.abort("operator aborted")
        assert len(stops) == 4  # the abort stops them again
        assert {id(devs["stage"].last_stop), id(devs["dispenser"].last_stop)} == {id(s) for s in stops[2:]}
        sim.grbl.advance()
        assert sim.grbl.pos[2] == z_moved and not sim.grbl.queue  # nothing moved after the stop
        assert [d["exit_status"] for n, d in docs if n == "stop"] == ["abort"]
    finally:
        rig.safe_stop = real
        rig.safe_stop()
        rig.close()
