"""Dataset augmentation: defaults change nothing, every option is seeded, recorded and does what it says."""

import json

import h5py
import numpy as np
import pytest

from labkit.errors import ModelError
from labkit.recon.data import prepare_counts, View
from labkit.synth import augment as A
from labkit.synth.dataset import DatasetConfig, build_dataset, load_manifest
from labkit.synth.optics import Sensor


def _tiny(**kw):
    base = dict(cases=[{"case": "flat", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=1, t_min_s=2e-3,
                t_max_s=2e-3, rotations=2, rotations_axisymmetric=2, size_px=48, points=64, grid=16, spp=4, aperture="overlap")
    base.update(kw)
    return DatasetConfig(**base)


def _shard(folder):
    with h5py.File(next(folder.glob("shard_*.h5")), "r") as f:
        return {k: f[k][:] for k in f}, {k: f.attrs[k] for k in f.attrs}


def test_default_augmentation_is_the_identity():
    p = A.Augment().draw(np.random.default_rng(3))
    assert p["backlight_level"] == 1.0 and p["bits"] == 12 and not p["diffuse"] and not p["mono"]
    s = A.sensor_for(p)
    ref = Sensor()
    assert (s.bits, s.full_scale, s.dark_counts, s.read_noise_counts, s.electrons_per_count) == (
        ref.bits, ref.full_scale, ref.dark_counts, ref.read_noise_counts, ref.electrons_per_count)
    rad = np.random.default_rng(0).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    assert np.array_equal(A.radiance_for(rad, p), rad)
    c = np.arange(0, 4000, 7, dtype=np.uint16)
    assert np.array_equal(A.to_reference_counts(c, s), c)


def test_bit_depths_keep_their_steps_and_dark_level():
    for bits in (8, 10, 12, 16):
        p = {**A.Augment().draw(np.random.default_rng(0)), "bits": bits}
        s = A.sensor_for(p)
        assert s.dark_counts == pytest.approx(20.0 * 2 ** (bits - 12))
        assert s.full_scale == pytest.approx(0.8 * (2 ** bits - 1))
        native = np.arange(0, 2 ** bits, max(1, 2 ** bits // 300), dtype=np.uint16)
        ref = A.to_reference_counts(native, s)
        # the dark level maps onto the reference dark level, full scale onto full scale
        step = Sensor().full_scale / s.full_scale  # one native count on the reference scale
        dark = A.to_reference_counts(np.array([round(s.dark_counts)], np.uint16), s)[0]
        assert dark == pytest.approx(20, abs=max(1.0, step / 2 + 0.5))
        top = A.to_reference_counts(np.array([round(s.dark_counts + s.full_scale)], np.uint16), s)[0]
        assert top == pytest.approx(20 + Sensor().full_scale, abs=max(1.0, step / 2 + 0.5))
        if bits == 8:
            assert len(np.unique(ref)) <= 256 and np.min(np.diff(np.unique(ref))) >= 15  # 8-bit steps


def test_bad_augmentation_is_named():
    with pytest.raises(ModelError, match="unknown keys.*blurr"):
        A.Augment.from_dict({"blurr": [0, 1]})
    with pytest.raises(ModelError, match="bits = \\[9\\]"):
        A.Augment.from_dict({"bits": [9]})
    with pytest.raises(ModelError, match="D0_mm = \\[3.0, 1.0\\] is out of range"):
        A.Augment.from_dict({"D0_mm": [3.0, 1.0]})
    with pytest.raises(ModelError, match="mono_fraction"):
        A.Augment.from_dict({"mono_fraction": 1.5})


def test_augmented_dataset_is_reproducible_and_recorded(tmp_path):
    aug = A.PRESETS["real"].to_dict()
    build_dataset(tmp_path / "a", _tiny(augment=aug, seed=5), workers=1)
    build_dataset(tmp_path / "b", _tiny(augment=aug, seed=5), workers=1)
    build_dataset(tmp_path / "c", _tiny(augment=aug, seed=6), workers=1)
    (a, at), (b, _), (c, ct) = _shard(tmp_path / "a"), _shard(tmp_path / "b"), _shard(tmp_path / "c")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["counts_C"], c["counts_C"])
    man = load_manifest(tmp_path / "a")
    assert man["config"]["augment"] == aug and man["config"]["D0_mm"] == 2.1
    drawn = json.loads(at["augment"])
    assert len(drawn) == 2 and {"bits", "blur_px", "diffuse", "mono", "backlight_level"} <= set(drawn[0])
    assert 0.3 <= at["D0_mm"] <= 4.0 and at["view_scale"] == pytest.approx(at["D0_mm"] / 2.1)
    assert at["volume_world_mm3"] == pytest.approx(np.pi / 6 * at["D0_mm"] ** 3, rel=1e-9)
    assert at["volume_mm3"] == pytest.approx(np.pi / 6 * 2.1 ** 3, rel=1e-9)  # the view follows the drop


def test_view_follows_the_drop(tmp_path):
    """Drops of 0.5 and 3 mm fill the input alike (same mask area), in world mm they differ."""
    area = {}
    for d0 in (0.5, 3.0):
        cfg = _tiny(augment={"D0_mm": [d0, d0]})
        build_dataset(tmp_path / str(d0), cfg, workers=1)
        arr, at = _shard(tmp_path / str(d0))
        area[d0] = arr["mask"].sum()
        assert at["D0_mm"] == pytest.approx(d0)
    assert area[0.5] == pytest.approx(area[3.0], rel=0.15)  # the shape differs (We, Bo), not its size


def test_diffuse_backlight_gives_a_dark_drop_and_mono_holds_every_light(tmp_path):
    view = View(4.8, -0.3, 48)
    out = {}
    for key, augm in (("parallel", {}), ("diffuse", {"diffuse_fraction": 1.0}), ("mono", {"mono_fraction": 1.0})):
        build_dataset(tmp_path / key, _tiny(augment=augm, t_min_s=-0.5e-3, t_max_s=-0.5e-3), workers=1)
        arr, _ = _shard(tmp_path / key)
        out[key] = arr
    from scipy import ndimage

    m = ndimage.binary_erosion(out["parallel"]["mask"][0], iterations=3)  # clear of the defocused edge
    blue = {k: prepare_counts(v["counts_E"][0], "E", view)[0] for k, v in out.items()}
    from labkit.recon.preprocess import unmix

    lights = {k: unmix(v["counts_E"][0], Sensor().crosstalk, dark=20.0)[0][..., 2] for k, v in out.items()}
    # a falling drop in a parallel backlight has its bright p=1 centre; in a diffuse one it is dark
    assert lights["parallel"][m].max() > 0.3 * Sensor().full_scale
    assert lights["diffuse"][m].max() < 0.05 * Sensor().full_scale
    # the mono plane adds the LEDs' glare points to the backlight's
    assert lights["mono"][m].sum() > 1.05 * lights["parallel"][m].sum()
    assert all(b.shape == (48, 48) for b in blue.values())


def test_synth_dataset_cli_augmentation(tmp_path):
    from click.testing import CliRunner

    from labkit.cli import cli

    cases = tmp_path / "cases.yaml"
    cases.write_text("- {case: flat}\n")
    args = ["synth", "dataset", str(tmp_path / "ds"), "--size", "32", "--time-steps", "1", "--rotations", "2",
            "--points", "64", "--workers", "1", "--cases", str(cases)]
    r = CliRunner().invoke(cli, args + ["--augment", "real", "--bits", "8,16", "--D0-range", "1:1.5"])
    assert r.exit_code == 0, r.output
    aug = load_manifest(tmp_path / "ds")["config"]["augment"]
    assert aug["bits"] == [8, 16] and aug["D0_mm"] == [1.0, 1.5] and aug["mono_fraction"] == 0.25
    bad = tmp_path / "aug.yaml"
    bad.write_text("blur_px: [0, 1]\nbitz: [8]\n")
    r = CliRunner().invoke(cli, args[:2] + [str(tmp_path / "ds2")] + args[3:] + ["--augment", str(bad)])
    assert r.exit_code == 1 and "aug.yaml" in str(r.exception) and "bitz" in str(r.exception)
    r = CliRunner().invoke(cli, args[:2] + [str(tmp_path / "ds3")] + args[3:] + ["--bits", "9"])
    assert r.exit_code == 1 and "bits = [9]" in str(r.exception)
    assert not (tmp_path / "ds2" / "manifest.json").exists()
