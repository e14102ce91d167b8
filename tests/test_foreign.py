"""Frames nobody rendered for labkit: liquids, substrate kinds, camera levels, image folders, the view."""

import math

import cv2
import numpy as np
import pytest

from labkit.calib.substrate import (CONTRADICTED_CONFIDENCE, detect_substrate_line, fit_mirror_line)
from labkit.errors import CalibrationError, ConfigError, LabkitError, ModelError
from labkit.io import images, photron, recording
from labkit.liquids import PRESETS, WATER, dimensionless, from_config, liquid


def draw(H=160, W=200, line=120.0, centre=(100.0, 60.0), a=20.0, b=20.0, bg=200.0, dark=10.0,
         substrate="dark", spot=False, ss=4):
    """A backlit drop (ellipse, semi-axes a x b px) over a substrate, pixel coverage by supersampling."""
    yy, xx = np.mgrid[0:H * ss, 0:W * ss]
    x = (xx + 0.5) / ss - 0.5
    y = (yy + 0.5) / ss - 0.5
    drop = ((x - centre[0]) / a) ** 2 + ((y - centre[1]) / b) ** 2 <= 1
    img = np.where(drop, dark, bg).astype(float)
    if spot:
        img[((x - centre[0]) ** 2 + (y - centre[1]) ** 2) <= (0.2 * a) ** 2] = 0.8 * bg
    below = y >= line
    if substrate == "dark":
        img[below] = dark
    elif substrate == "grey":
        img[below] = 0.6 * bg
    elif substrate == "mirror":
        mirrored = ((x - centre[0]) / a) ** 2 + ((2 * line - y - centre[1]) / b) ** 2 <= 1
        img[below] = np.where(mirrored[below], dark, 0.9 * bg)
    return img.reshape(H, ss, W, ss).mean((1, 3))


def test_liquid_presets_and_custom():
    assert liquid() is WATER and liquid("water") is WATER
    g = liquid("glycerol-water-70")
    assert g.mu == pytest.approx(22.5e-3) and g.rho > WATER.rho
    oil = PRESETS["silicone-oil-10cSt"]
    assert oil.mu == pytest.approx(10e-6 * 935)
    c = liquid(rho=1000, sigma=0.05, mu=2e-3)
    assert c.name == "custom"
    with pytest.raises(ConfigError, match="missing: mu"):
        liquid(rho=1000, sigma=0.05)
    with pytest.raises(ConfigError, match="not a preset"):
        liquid("honey")
    assert from_config({"name": "ethanol", "sigma": 0.03}).sigma == 0.03
    d_w, d_e = dimensionless(2.0, 1.0, WATER), dimensionless(2.0, 1.0, liquid("ethanol"))
    assert d_e["We"] == pytest.approx(789.3 * 2e-3 / 0.02239) and d_e["We"] > 2.5 * d_w["We"]


def test_one_liquid_for_calib_and_synth():
    from labkit.calib import drop
    from labkit.synth import impact

    assert drop.Liquid is impact.Liquid and drop.G == impact.G
    assert impact.ImpactSequence().liquid == WATER


@pytest.mark.parametrize("kind", ["dark", "grey", "mirror"])
def test_substrate_kind_found_within_half_a_pixel(kind):
    line = 120.3
    frames = [draw(line=line, centre=(100, -80), substrate=kind)]  # drop above the frame
    for c in (60.0, 80.0, 95.0):  # falling, still apart from its reflection
        frames.append(draw(line=line, centre=(100.4, c), substrate=kind))
    got = detect_substrate_line(frames)
    assert got.kind == kind, got.note
    assert abs(got.row_at(100) - line) < 0.5
    assert got.confidence > 0.9


def test_wrong_kind_is_never_trusted_highly():
    frames = [draw(line=120.0, centre=(100, -80), substrate="mirror"),
              draw(line=120.0, centre=(100, 80), substrate="mirror")]
    with pytest.raises(CalibrationError):
        detect_substrate_line(frames, kind="dark")  # no band there at all
    grey = [draw(substrate="grey", centre=(100, -80)), draw(substrate="grey", centre=(100, 80))]
    forced = detect_substrate_line(grey, kind="dark")
    assert forced.confidence <= CONTRADICTED_CONFIDENCE and "grey" in forced.note
    manual = detect_substrate_line(grey, line_row=119.5)
    assert manual.kind == "manual" and manual.row_at(0) == 119.5


def test_mirror_line_refuses_a_frame_without_a_drop():
    with pytest.raises(CalibrationError, match="reflection"):
        fit_mirror_line(draw(centre=(100, -80), substrate="mirror"))
    with pytest.raises(CalibrationError):
        fit_mirror_line(draw(centre=(100, -80), substrate="dark"))
    got = fit_mirror_line(draw(centre=(100, 80), substrate="mirror", line=120.25))
    assert abs(got.row_at(100) - 120.25) < 0.3


def _folder(tmp_path, n=6, ext="png", dtype=np.uint8, colour=False, scale=1):
    d = tmp_path / f"imgs_{ext}_{np.dtype(dtype).name}_{colour}"
    d.mkdir()
    for i in range(n):
        img = (draw(centre=(100, 30 + 10 * i)) * scale).astype(dtype)
        if colour:
            img = np.stack([img, img // 2, img], -1)
        cv2.imwrite(str(d / f"shot{i + 1}.{ext}"), img)  # natural order: shot10 after shot9
    return d


def test_image_folder_reads_like_an_export(tmp_path):
    d = _folder(tmp_path, n=11)
    rec = images.open(d, fps=5000, mm_per_px=0.01)
    assert len(rec) == 11 and rec.frame_shape == (160, 200) and rec.header.fps == 5000
    assert [p.name for p in rec.frame_paths[-3:]] == ["shot9.png", "shot10.png", "shot11.png"]
    assert rec.header.effective_bit_depth == 8 and rec[0].dtype == np.uint16
    assert np.array_equal(rec[2:4][1], rec[3])
    with pytest.raises(images.ImageFolderError, match="frame rate"):
        images.open(d)
    images.write_sidecar(d, 5000, 0.01)
    again = recording.open(d)  # the registry opens the folder too, with its sidecar
    assert again.header.fps == 5000 and again.mm_per_px == 0.01 and again.files[0].name == images.SIDECAR
    d16 = _folder(tmp_path, ext="tif", dtype=np.uint16, scale=16)  # 12-bit data in 16-bit files
    r16 = images.open(d16, fps=100)
    assert r16.header.effective_bit_depth == 12 and r16[0].max() == 3200
    grey_rgb = _folder(tmp_path, ext="jpg", colour=False)
    assert images.open(grey_rgb, fps=10).frame_shape == (160, 200)
    rgb = _folder(tmp_path, ext="bmp", colour=True)
    assert images.open(rgb, fps=10).frame_shape == (160, 200, 3)


def test_image_folder_refusals(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    with pytest.raises(images.ImageFolderError, match="no numbered"):
        images.open(empty, fps=10)
    d = _folder(tmp_path, n=3)
    cv2.imwrite(str(d / "shot4.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(images.ImageFolderError, match="one size"):
        images.open(d, fps=10)
    with pytest.raises(images.ImageFolderError, match="fps must be a positive"):
        images.open(d, fps=-1)


def _png_claiming(path, w, h):
    """A few-byte PNG whose header claims w x h px (a decompression bomb's shape)."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def test_image_folder_refuses_a_huge_claimed_frame_before_decoding(tmp_path):
    d = tmp_path / "bomb"
    d.mkdir()
    for k in range(2):
        _png_claiming(d / f"f{k}.png", 10000, 10000)
    assert (d / "f0.png").stat().st_size < 200
    with pytest.raises(images.ImageFolderError, match=r"f0.png: header claims a 10000x10000 px frame \(100 MP\)"):
        images.open(d, fps=10)
    for k in range(2):  # beyond Pillow's own bomb limit: the same kind of message
        _png_claiming(d / f"f{k}.png", 30000, 30000)
    with pytest.raises(images.ImageFolderError, match=r"f0.png: header claims a frame of more than \d+ MP"):
        images.open(d, fps=10)


def _export(tmp_path, bits=12, n=24, D_px=40.0, bg=None, dark=None, W=240, H=200, line=170.0, name="drop"):
    """A falling spheroid over a dark band, written with labkit's Photron writer (mono)."""
    full = 2 ** bits - 1
    bg = 0.8 * full if bg is None else bg
    dark = (0.01 * full) if dark is None else dark
    frames = []
    for i in range(n):
        c = -D_px + i * (line - 0.5 * D_px + D_px) / (n - 4)  # enters, falls, touches the band near the end
        c = min(c, line - 0.5 * D_px * 0.9)
        frames.append(draw(H, W, line, (W / 2, c), 0.5 * D_px, 0.5 * D_px * 0.95, bg, dark, "dark"))
    arr = np.clip(np.round(np.stack(frames)), 0, full).astype(np.uint16)
    photron.write(tmp_path / name, arr, fps=10000, bit_depth=bits) if hasattr(photron, "write") else None
    return tmp_path / f"{name}.cihx", arr


def test_camera_levels_follow_the_bit_depth(tmp_path):
    from labkit.recon.pipeline import camera_levels

    for bits in (8, 10, 12, 16):
        hp, arr = _export(tmp_path, bits=bits, name=f"d{bits}")
        rec = photron.open(hp)
        lv = camera_levels(rec, np.eye(3))
        assert lv.saturation == 2 ** bits - 1 and lv.bits == bits and lv.mono
        assert lv.dark == pytest.approx(0.01 * (2 ** bits - 1), abs=1.0)
        assert "from the data" in lv.source["dark"] and "from the data" in lv.source["gain"]


def test_eight_bit_volume_has_no_twelve_bit_dark_offset(tmp_path):
    """V_GT of one drop recorded at 8 and at 12 bit agrees (it was +1.9 % at 8 bit)."""
    from labkit.recon.pipeline import calibrate

    vols = []
    for bits in (8, 12):
        hp, _ = _export(tmp_path, bits=bits, name=f"v{bits}")
        cal = calibrate(photron.open(hp), 0.01, np.eye(3))
        vols.append(cal.measurement.V_GT_mm3)
    assert vols[0] == pytest.approx(vols[1], rel=0.005)


def test_view_scales_with_the_drop_and_size_flags():
    from labkit.recon.data import View
    from labkit.recon.pipeline import MIN_DROP_PX, scaled_view, size_problem

    v = scaled_view(View(4.8, -0.3, 128), 0.3, 2.1)
    assert v.fov_mm == pytest.approx(4.8 * 0.3 / 2.1) and v.substrate_row == pytest.approx(120.0)
    assert "too small" in size_problem(0.2, 0.01, (512, 512))  # 20 px across
    assert size_problem(0.3, 0.005, (512, 512)) == ""
    assert "too large" in size_problem(5.0, 0.004, (512, 1024))
    assert MIN_DROP_PX > 0


def test_c_model_refused_on_mono(tmp_path, tiny_model):
    from labkit.recon.infer import load_model
    from labkit.recon.options import ReconOptions
    from labkit.recon.pipeline import reconstruct_recording

    hp, _ = _export(tmp_path)
    with pytest.raises(ModelError, match="mono|one-plane"):
        reconstruct_recording(hp, load_model(tiny_model), 0.01, ReconOptions(resolution=32))


def test_carving_keeps_the_field_inside_the_silhouette():
    from labkit.recon.infer import carve_field, extract_narrow_band, silhouette_field

    S = 64
    blue = np.full((S, S), 100.0)
    cv2.circle(blue, (32, 30), 10, 0.0, -1)
    mask = blue < 50
    sil = silhouette_field(blue, 100.0, mask, substrate_row=48.0)
    everything = carve_field(lambda p: np.ones(len(p), np.float32), sil)  # a network that fills the view
    res = extract_narrow_band(everything, 64, coarse=16)
    proj = (res.values > 0.5).any(1)  # (x, z) nodes
    ax = np.arange(65) / 64 * S - 0.5  # node -> pixel-centre coordinates
    X, Z = np.meshgrid(ax, ax, indexing="ij")
    inside_circle = (X - 32) ** 2 + ((S - 1 - Z) - 30) ** 2 <= 10.5 ** 2
    assert proj.sum() > 0 and not (proj & ~inside_circle).any()
