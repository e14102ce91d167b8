"""Tests of benchmarks/bench_mitsuba.py's own pieces: glare-point detection and pairing on numpy-drawn
spots, the contact-line crease split, the PLY writer, the rig geometry; a tiny Mitsuba render when
mitsuba is installed (CI does not install it: those tests skip)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_mitsuba.py"


@pytest.fixture(scope="module")
def bm():
    spec = importlib.util.spec_from_file_location("bench_mitsuba", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _spots(shape, spots):
    """Sum of Gaussian spots (row, col, amplitude, sigma px) on a zero image."""
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    img = np.zeros(shape)
    for r, c, a, s in spots:
        img += a * np.exp(-0.5 * ((rr - r) ** 2 + (cc - c) ** 2) / s ** 2)
    return img


def test_glare_points_finds_known_spots_and_drops_faint_ones(bm):
    img = _spots((64, 64), [(20.3, 15.7, 1.0, 1.2), (40.6, 44.2, 0.3, 1.0), (10.0, 50.0, 0.04, 1.0)])
    strong, weak, peak = bm.glare_points(img)
    got = sorted((round(p["row"], 1), round(p["col"], 1)) for p in strong)
    assert got == [(20.3, 15.7), (40.6, 44.2)]  # the 4 % spot is below 10 % of the peak
    assert weak == []  # and below the 5 % hysteresis floor too
    assert 0.7 < peak < 1.0  # the smoothed image's peak (sigma 0.7 px over a 1.2 px spot)
    big = max(strong, key=lambda p: p["energy"])
    assert big["peak_fraction"] == pytest.approx(1.0)
    assert big["energy"] > 0.8 * 2 * math.pi * 1.2 ** 2  # most of the spot's volume lies above 10 %


def test_glare_points_region_limits_points_and_peak(bm):
    img = _spots((48, 48), [(10, 10, 1.0, 1.0), (35, 35, 0.2, 1.0)])
    region = np.zeros(img.shape, bool)
    region[25:, 25:] = True
    strong, _, peak = bm.glare_points(img, region)
    assert len(strong) == 1 and abs(strong[0]["row"] - 35) < 0.05
    assert peak < 0.25  # the peak is the region's, not the brighter spot's outside it


def test_pairing_within_one_px_and_hysteresis(bm):
    a = _spots((64, 64), [(20, 20, 1.0, 1.0), (40, 40, 0.12, 1.0)])
    b = _spots((64, 64), [(20.6, 20.0, 1.0, 1.0), (40.3, 40.0, 0.08, 1.0), (10, 50, 0.5, 1.0)])
    c = bm.compare_channel(a, b, None)
    mits = [p for p in c["points"] if p["side"] == "mitsuba"]
    lab = [p for p in c["points"] if p["side"] == "labkit"]
    assert len(mits) == 2 and len(lab) == 2  # b's 8 % spot is only a weak point of b
    near = {round(p["row"]): p for p in mits}
    assert near[20]["paired"] and near[20]["distance_px"] == pytest.approx(0.6, abs=0.05)
    assert near[40]["paired"] and near[40]["via_weak"]  # 12 % in a, 8 % in b: compared by position
    assert c["unpaired_mitsuba"] == 0
    assert c["unpaired_labkit"] == 1  # b's spot at (10, 50) has no partner in a
    assert "energy_union" in near[20]


def test_pair_points_with_nothing_to_pair(bm):
    out = bm.pair_points([{"row": 1.0, "col": 2.0}], [], [])
    assert out == [{"distance_px": None, "partner": None, "via_weak": False, "paired": False, "partner_rc": None}]


def _cylinder_on_substrate():
    m = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=24)
    m.apply_translation((0, 0, 0.5))  # base at z = 0
    return m


def test_split_base_creases_the_contact_line(bm):
    m = _cylinder_on_substrate()
    fv, ff, fn, bv, bf = bm.split_base(m.vertices, m.faces)
    assert len(bf) > 0 and len(ff) + len(bf) == len(m.faces)
    assert np.allclose(bv[:, 2], 0.0)
    t = bv[bf]
    bn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    assert (bn[:, 2] > 0).all()  # the base is wound upwards, into the water
    # the free surface's contact-line vertices average the side and nothing of the base: horizontal
    ring = np.abs(fv[:, 2]) < 1e-9
    ring &= np.hypot(fv[:, 0], fv[:, 1]) > 0.99
    assert ring.sum() >= 24
    assert np.allclose(fn[ring, 2], 0.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(fn, axis=1), 1.0)
    # normals point outwards
    c = fv - [0, 0, 0.5]
    assert ((c * fn).sum(1) > 0).all()


def test_split_base_leaves_a_floating_drop_whole(bm):
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    m.apply_translation((0, 0, 1.0))
    fv, ff, fn, bv, bf = bm.split_base(m.vertices, m.faces)
    assert len(ff) == len(m.faces) and len(bf) == 0
    assert np.allclose((fn * (fv - [0, 0, 1.0])).sum(1) / 0.5, 1.0, atol=0.05)


def test_write_ply_round_trip(bm, tmp_path):
    m = _cylinder_on_substrate()
    fv, ff, fn, _, _ = bm.split_base(m.vertices, m.faces)
    p = tmp_path / "free.ply"
    bm.write_ply(p, fv, ff, fn)
    back = trimesh.load(p, process=False)
    assert np.allclose(back.vertices, fv, atol=1e-6)
    assert np.array_equal(back.faces, ff)
    assert np.allclose(back.vertex_normals, fn, atol=1e-5)


def test_rig_geometry(bm):
    for side in (+1, -1):
        s = bm.source_direction(side)
        assert np.linalg.norm(s) == pytest.approx(1.0)
        travel = -s
        assert math.degrees(math.acos(travel @ [0, -1, 0])) == pytest.approx(95.6)
        assert math.degrees(math.asin(s[2])) == pytest.approx(45.0)
        assert np.sign(s[0]) == side
    assert bm.blur_px_per_mm(256) == pytest.approx(math.tan(math.radians(2.2)) * 256 / 4.8)
    x, z = bm.pixel_centres(256)
    assert x[0] == pytest.approx(-2.4 + 0.5 * 4.8 / 256) and z[0] == pytest.approx(4.5 - 0.5 * 4.8 / 256)
    assert z[-1] == pytest.approx(-0.3 + 0.5 * 4.8 / 256)


def test_silhouette_of_a_sphere(bm):
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    m.apply_translation((0.5, 0, 2.0))
    mask = bm.silhouette(m, 128)
    px = 4.8 / 128
    assert mask.sum() * px ** 2 == pytest.approx(math.pi, rel=0.03)
    rr, cc = np.nonzero(mask)
    x, z = bm.pixel_centres(128)
    assert x[cc].mean() == pytest.approx(0.5, abs=px) and z[rr].mean() == pytest.approx(2.0, abs=px)


def test_scenes_cover_the_substrates(bm):
    sc = bm.scenes()
    assert len(sc) >= 8
    assert {v[1] for v in sc.values()} == set(bm.SUBSTRATES) == {"SiOx", "PLA", "PDMS"}


def test_mitsuba_tiny_render_orientation(bm):
    pytest.importorskip("mitsuba")
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    m.apply_translation((1.0, 0, 1.5))
    img = bm.mitsuba_render(m, "PLA", 32, 16, 0)
    x, z = bm.pixel_centres(32)
    blue = img[..., 2]
    r = int(np.argmin(abs(z - 1.5)))
    assert blue[2, 2] == pytest.approx(1.0, abs=0.02)  # the backlight fills the lens off the drop
    assert blue[r, int(np.argmin(abs(x - 1.0)))] < 0.9  # the drop sits at +x, z 1.5: right of centre
    assert blue[r, int(np.argmin(abs(x + 1.0)))] == pytest.approx(1.0, abs=0.02)
    assert blue[-1].max() < 0.5  # below the substrate: dark


def test_led_roi_boxes_cover_both_mirror_twins(bm):
    img = np.zeros((64, 64, 3))
    img[..., 0] = _spots((64, 64), [(20, 10, 1.0, 1.0)])  # red only: its green twin at col 53 is unseen
    img[..., 1] = _spots((64, 64), [(40, 30, 1.0, 1.0)])
    boxes = bm.led_roi(img, fraction=0.02, pad=2)

    def covered(r, c):
        return any(r0 <= r < r0 + h and c0 <= c < c0 + w for r0, c0, h, w in boxes)

    assert covered(20, 10) and covered(20, 53) and covered(40, 30) and covered(40, 33)
    assert not covered(5, 32)
