"""PIFu model, narrow-band inference, training (tiny), and the reconstruction pipeline."""

import json

import numpy as np
import pytest
import torch

from labkit.errors import ModelError
from labkit.recon import infer
from labkit.recon.data import View, load_split
from labkit.recon.model import PIFu, PIFuConfig, count_parameters
from labkit.recon.train import TrainConfig, train
from labkit.synth.dataset import DatasetConfig, build_dataset


def test_full_size_network_shape():
    cfg = PIFuConfig()
    m = PIFu(cfg)
    assert cfg.mlp == [257, 1024, 512, 256, 128, 1] and cfg.stacks == 4
    n = count_parameters(m)
    assert n == 15_591_234  # the original PIFu's filter and MLP with 4 input channels
    x = torch.rand(1, 4, 64, 64)
    feats = m.features(x)
    assert len(feats) == 4 and feats[0].shape == (1, 256, 16, 16)  # features at 1/4 resolution


def test_full_size_network_is_the_original_pifu():
    """The default config pins PIFu's structure (Saito et al. 2019, their HGFilter/HGPIFuNet code):
    parameter count, 32 GroupNorm groups at every width, the `al` feedback convs, depth x1.28 and
    occupancy 0 outside the image."""
    cfg = PIFuConfig()
    m = PIFu(cfg).eval()
    assert count_parameters(m) == 15_591_234  # 4 input channels
    assert count_parameters(PIFu(PIFuConfig(in_channels=3))) == 15_591_234 - 7 * 7 * 64  # PIFu's RGB input
    norms = [mod for mod in m.modules() if isinstance(mod, torch.nn.GroupNorm)]
    assert len(norms) == 112 and {n.num_groups for n in norms} == {32}
    fb = [mod for mod in m.filter.feedbacks if isinstance(mod, torch.nn.Conv2d)]
    assert len(fb) == 3 and all(c.weight.shape == (256, 256, 1, 1) and c.bias is not None for c in fb)
    # the older rules differ exactly where they were found wrong: 40 of the 112 norms and the `al` layers
    leg = PIFu(PIFuConfig(**{**cfg.to_dict(), "norm_rule": "capped", "feedback_convs": False}))
    assert count_parameters(m) - count_parameters(leg) == 3 * (256 * 256 + 256)
    leg_norms = [mod for mod in leg.modules() if isinstance(mod, torch.nn.GroupNorm)]
    assert sum(a.num_groups != b.num_groups for a, b in zip(norms, leg_norms)) == 40
    # the feedback conv is used: changing it changes the last stack's features
    x = torch.rand(1, 4, 32, 32)
    with torch.no_grad():
        before = m.features(x)[-1].clone()
        fb[0].weight.add_(0.1)
        assert not torch.allclose(before, m.features(x)[-1])
    # depth channel: the MLP's first layer sees z * 1.28 (captured with a forward hook)
    seen = {}
    h = m.mlp.layers[0].register_forward_hook(lambda mod, inp, out: seen.update(x=inp[0]))  # returns None
    feats = torch.rand(1, 256, 8, 8)
    with torch.no_grad():
        m.query(feats, torch.tensor([[[0.1, 0.5, 0.2]]]))
    h.remove()
    assert cfg.depth_scale == 1.28 and seen["x"][0, 256, 0].item() == pytest.approx(0.5 * 1.28)
    # out-of-image rule: points projecting outside [-1, 1]^2 get occupancy 0, inside ones do not
    with torch.no_grad():
        occ = m.query(feats, torch.tensor([[[1.5, 0.0, 0.0], [0.0, 0.0, -1.01], [0.3, 0.0, 0.3]]]))
    assert occ[0, 0] == 0 and occ[0, 1] == 0 and occ[0, 2] > 0


def test_old_model_files_load_with_their_own_rules():
    """Config dicts written before the fidelity fields mean labkit's older choices (the bundled models)."""
    from labkit.recon.model import LEGACY

    old = PIFuConfig.small("C").to_dict()
    for k in LEGACY:
        del old[k]
    cfg = PIFuConfig.from_dict(old)
    assert {k: getattr(cfg, k) for k in LEGACY} == LEGACY
    with pytest.raises(ValueError, match="unknown"):
        PIFuConfig.from_dict({**old, "bogus": 1})
    m = infer.load_model(None, "C")
    assert m.net.cfg.norm_rule == "capped" and not m.net.cfg.feedback_convs


def test_crafted_model_file_runs_no_code(tmp_path):
    """A model file whose pickle would run code on load is refused, and the code does not run."""
    import pickle

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    bad = tmp_path / "evil.pt"
    torch.save({"format": "labkit-pifu", "config": Payload()}, bad, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    marker.unlink(missing_ok=True)  # torch.save itself pickled (and so ran nothing); start clean
    with pytest.raises(ModelError, match="never pickled code"):
        infer.load_model(bad)
    assert not marker.exists()


def test_query_is_pixel_aligned():
    """A point's prediction depends on the features at its own pixel (align_corners=True grid)."""
    m = PIFu(PIFuConfig.small("E"))
    feats = torch.zeros(1, 64, 9, 9)
    feats[0, :, 0, 8] = 1.0  # top-right feature pixel
    # top-right corner in normalised coordinates: x = +1, z = +1 (image row 0)
    p_corner = torch.tensor([[[1.0, 0.0, 1.0]]])
    p_other = torch.tensor([[[-1.0, 0.0, -1.0]]])
    with torch.no_grad():
        a, b = m.query(feats, p_corner), m.query(feats, p_other)
        ref = m.query(torch.zeros_like(feats), p_corner)
    assert not torch.allclose(a, ref) and torch.allclose(b, ref)


def _sphere_field(r=0.45, c=(0.1, -0.05, -0.2)):
    c = np.asarray(c)
    return lambda p: (1 / (1 + np.exp((np.linalg.norm(p - c, axis=1) - r) * 60))).astype(np.float32)


def test_narrow_band_matches_dense():
    f = _sphere_field()
    dense = infer.extract_dense(f, 64)
    nb = infer.extract_narrow_band(f, 64, coarse=16)
    assert np.array_equal(dense.values > 0.5, nb.values > 0.5)
    assert nb.queries * 3 < dense.queries
    view = View(4.8, -0.3, 128)
    m = infer.mesh_from_field(nb, view)
    assert m.is_watertight
    assert m.volume == pytest.approx(4 / 3 * np.pi * (0.45 * 2.4) ** 3, rel=0.03)
    with pytest.raises(ValueError, match="power of two"):
        infer.extract_narrow_band(f, 48, coarse=32)


def test_dataset_layout_and_split(tiny_dataset):
    man = json.loads((tiny_dataset / "manifest.json").read_text())
    assert len(man["shards"]) == 10
    splits = {s["split"] for s in man["shards"]}
    assert splits == {"train", "val", "test"}
    data, view, _ = load_split(tiny_dataset, "train", "C")
    assert data.inputs.shape[1:] == (4, 64, 64) and data.points.shape[2] == 3
    # balanced labels; every time step keeps all its rotations in one split
    assert 0.4 < data.labels.mean() < 0.6
    times = {(m["t_s"], m["rotation_deg"]) for m in data.meta}
    assert len(times) == len(data)
    val, _, _ = load_split(tiny_dataset, "val", "E")
    assert not {m["t_s"] for m in val.meta} & {m["t_s"] for m in data.meta}


def test_dataset_resume_skips_existing(tiny_dataset):
    before = {p.name: p.stat().st_mtime for p in tiny_dataset.glob("shard_*.h5")}
    (tiny_dataset / "shard_00003.h5").unlink()
    cfg = DatasetConfig(cases=[{"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=10, rotations=2,
                        size_px=64, points=512, grid=32, spp=4, aperture="overlap")
    build_dataset(tiny_dataset, cfg, workers=1)
    after = {p.name: p.stat().st_mtime for p in tiny_dataset.glob("shard_*.h5")}
    assert set(after) == set(before)
    assert all(after[k] == before[k] for k in before if k != "shard_00003.h5")
    with pytest.raises(ModelError, match="another configuration"):
        build_dataset(tiny_dataset, DatasetConfig(time_steps=3), workers=1)


def test_training_learns_and_resumes(tiny_dataset, tmp_path):
    cfg = TrainConfig(variant="C", epochs=3, milestones=[2], batch=4, points_per_sample=256, eval_samples=4,
                      threads=1, seed=1)
    model_path = train(tiny_dataset, tmp_path / "run", cfg, log=lambda m: None)
    card = json.loads((tmp_path / "run" / "model.json").read_text())
    hist = card["history"]
    assert len(hist) == 3 and hist[-1]["loss"] < hist[0]["loss"]
    # a C run also logs its validation IoU with the glare points blanked (does it use them?)
    assert all(0.0 <= h["iou_val_no_glare"] <= 1.0 for h in hist)
    import h5py

    with h5py.File(tmp_path / "run" / "train_log.h5") as f:
        assert f["iou_val_no_glare"].shape == (3,)
    assert (tmp_path / "run" / "training.png").exists()
    with pytest.raises(ModelError, match="--resume"):
        train(tiny_dataset, tmp_path / "run", cfg, log=lambda m: None)
    m = infer.load_model(model_path)
    assert m.variant == "C" and m.view.size_px == 64
    # resume: stop mid-run, then continue to the same number of epochs
    cfg2 = TrainConfig(**{**cfg.__dict__, "max_minutes": 1e-4})
    train(tiny_dataset, tmp_path / "run2", cfg2, log=lambda m: None)
    assert (tmp_path / "run2" / "checkpoint.pt").exists() and not (tmp_path / "run2" / "model.pt").exists()
    train(tiny_dataset, tmp_path / "run2", cfg, resume=True, log=lambda m: None)
    assert len(json.loads((tmp_path / "run2" / "model.json").read_text())["history"]) == 3


def test_bad_model_file(tmp_path):
    p = tmp_path / "x.pt"
    p.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot be read"):
        infer.load_model(p)
    with pytest.raises(ModelError, match="not found"):
        infer.load_model(tmp_path / "none.pt")


def test_occupancy_iou_counts_voxels_not_the_substrate_plane():
    """A disc standing on z = 0: exact field -> IoU 1 whether z = 0 counts as inside or not;
    a disc one voxel (12.5 %) too thick -> IoU 0.6/0.675 (voxel centres, trilinear values)."""
    from labkit.recon.data import View
    from labkit.recon.infer import FieldResult, _grid_coords, occupancy_iou

    view = View(fov_mm=4.8, z_bottom_mm=-0.3, size_px=128)
    n = 64
    ax = np.arange(n + 1)
    idx = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    p = view.denormalise(_grid_coords(idx, n))

    def disc(top):
        return lambda q: (np.hypot(q[:, 0], q[:, 1]) < 1.5) & (q[:, 2] >= 0) & (q[:, 2] <= top)

    def field(top):  # smooth field, exactly 0.5 (not inside) on the plane z = 0
        sdf = np.maximum(np.maximum(np.hypot(p[:, 0], p[:, 1]) - 1.5, -p[:, 2]), p[:, 2] - top)
        return FieldResult(np.clip(0.5 - sdf / 0.4, 0, 1).astype(np.float32).reshape(n + 1, n + 1, n + 1), 0, n)

    assert occupancy_iou(field(0.6), view, disc(0.6), stride=1) == pytest.approx(1.0, abs=0.005)
    assert occupancy_iou(field(0.675), view, disc(0.6), stride=1) == pytest.approx(0.6 / 0.675, abs=0.005)


def test_rotation_stride_turns_with_the_time_step(tiny_dataset):
    """Every 2nd view, starting at the time index mod 2: the split still sees every view angle."""
    full, _, _ = load_split(tiny_dataset, "train", "C")
    half, _, _ = load_split(tiny_dataset, "train", "C", rotation_stride=2, turn_views=True)
    plain, _, _ = load_split(tiny_dataset, "train", "C", rotation_stride=2)
    assert {m["rotation_deg"] for m in plain.meta} == {0.0}
    assert len(half) == len(full) // 2
    assert {m["rotation_deg"] for m in half.meta} == {m["rotation_deg"] for m in full.meta}
    for m in half.meta:
        assert m["rotation_deg"] == [0.0, 180.0][m["time_index"] % 2]


def test_two_scale_sampling_concentrates_points_at_the_surface():
    from labkit.synth.dataset import sample_points
    from labkit.synth.shapes import Sphere

    ball = Sphere(1.0, (0.0, 0.0, 0.0))
    lo, hi = np.full(3, -2.0), np.full(3, 2.0)

    def near_fraction(sig):
        pts, lab = sample_points(ball, np.random.default_rng(0), 4000, sig, lo, hi)
        r = np.linalg.norm(pts, axis=1)
        assert np.array_equal(lab == 1, r < 1.0)  # labels from the exact inside test
        return np.mean(np.abs(r - 1.0) < 0.01)

    one, two = near_fraction(0.1), near_fraction([0.005, 0.1])
    assert two > 0.4 and two > 3 * one


def test_feature_stride_two_keeps_half_resolution_maps():
    """feature_stride=2 leaves out the stem's pool: maps at 1/2 of the input, same parameters."""
    c4, c2 = PIFuConfig.small("C", feature_stride=4), PIFuConfig.small("C")
    m4, m2 = PIFu(c4), PIFu(c2)
    x = torch.rand(1, 4, 64, 64)
    assert m4.features(x)[0].shape[-2:] == (16, 16) and m2.features(x)[0].shape[-2:] == (32, 32)
    assert count_parameters(m4) == count_parameters(m2)
    m2.load_state_dict(m4.state_dict())  # a pool holds no weights: the same state fits both
    old = c2.to_dict()
    del old["feature_stride"]  # model files written before the option load with PIFu's 4
    assert PIFuConfig(**old).feature_stride == 4
    with pytest.raises(ValueError, match="feature_stride"):
        PIFu(PIFuConfig.small("C", feature_stride=3))


def test_global_code_reaches_every_query():
    """With global_channels, a change far from a query point changes its occupancy through the
    image-wide code even where the pixel-aligned features do not differ; old configs load without it."""
    torch.manual_seed(0)
    cfg = PIFuConfig.small("C", global_channels=8)
    assert cfg.mlp[0] == 64 + 1 + 8
    m = PIFu(cfg).eval()
    feats = m.features(torch.rand(1, 4, 64, 64))[-1]
    pts = torch.zeros(1, 5, 3)
    far = feats.clone()
    far[..., :4, :4] += 1.0  # a corner far from the query pixel (the centre)
    with torch.no_grad():
        assert not torch.allclose(m.query(feats, pts), m.query(far, pts))
    plain = PIFu(PIFuConfig.small("C")).eval()
    with torch.no_grad():
        assert torch.allclose(plain.query(feats, pts), plain.query(far, pts))
    old = PIFuConfig.small("C").to_dict()
    del old["global_channels"]  # model files written before the option
    assert PIFu(PIFuConfig(**old)).global_code is None
    with pytest.raises(ValueError, match="global_channels"):
        PIFu(PIFuConfig(**{**cfg.to_dict(), "mlp": [65, 256, 1]}))


def test_footprint_axes_give_the_long_axis_and_the_turn():
    from labkit.recon.train import footprint_axes

    g = 16
    c = np.arange(g) - (g - 1) / 2
    X, Y, Z = np.meshgrid(c, c, c, indexing="ij")

    def drop(theta_deg):  # an elliptic footprint, long axis at theta from the image's x axis
        t = np.radians(theta_deg)
        u, v = X * np.cos(t) + Y * np.sin(t), -X * np.sin(t) + Y * np.cos(t)
        return np.packbits(((u / 6) ** 2 + (v / 3) ** 2 <= 1) & (Z < 0))

    ax = footprint_axes(np.stack([drop(0), drop(90), drop(45), drop(-45), drop(30) * 0]), g)
    assert ax[0, 0] > 0.3 and abs(ax[0, 1]) < 1e-6 and ax[1, 0] < -0.3
    assert ax[2, 1] > 0.3 and ax[3, 1] < -0.3 and abs(ax[2, 0]) < 0.1  # +45 and -45: the turn's sign
    np.testing.assert_array_equal(ax[4], 0.0)  # an empty grid: no axis


def test_deeper_hourglass_has_coarser_innermost_maps():
    """hg_depth halves the hourglass's coarsest map per level: 128 px input, 64 px maps -> 16 px at
    PIFu's depth 2, 4 px at depth 4; both keep the 64 px output maps."""
    from labkit.recon.model import HourGlass

    for depth, coarsest in ((2, 16), (4, 4)):
        m = PIFu(PIFuConfig.small("C", hg_depth=depth)).eval()
        inner = m.filter.hgs[0][0]
        while isinstance(inner.low2, HourGlass):
            inner = inner.low2
        seen = []
        inner.low2.register_forward_hook(lambda mod, inp, out: seen.append(out.shape[-1]))
        with torch.no_grad():
            f = m.features(torch.rand(1, 4, 128, 128))
        assert seen == [coarsest] and f[-1].shape[-2:] == (64, 64)


def _flushing() -> bool:
    """Whether torch currently flushes denormals (torch has no getter for the flag)."""
    return float(torch.tensor([1e-39], dtype=torch.float32) * 1.0) == 0.0


@pytest.fixture
def keep_flush_denormal():
    """Restore torch's process-wide flush-denormal flag to what it was before the test."""
    before = _flushing()
    yield
    torch.set_flush_denormal(before)
    assert _flushing() == before


def test_denormals_are_flushed_inside_inference_only(keep_flush_denormal, monkeypatch):
    """Loading a model leaves the process's torch state alone; inference flushes denormals (a
    30x slowdown of the MLP otherwise) inside its own block and switches it back after."""
    from labkit.recon import device
    from labkit.recon.device import denormals_flushed

    monkeypatch.setattr(device, "_GLOBAL_FLUSH", False)  # a training test earlier in this process set it

    torch.set_flush_denormal(False)
    tiny = torch.tensor([1e-39], dtype=torch.float32)
    assert float(tiny * 1.0) != 0.0  # a denormal survives arithmetic by default
    infer.load_model(None, "E")
    assert float(tiny * 1.0) != 0.0  # loading changed nothing global
    with denormals_flushed():
        assert float(tiny * 1.0) == 0.0
    assert float(tiny * 1.0) != 0.0


def test_dataset_parts_are_disjoint_and_complete(tmp_path):
    """--part K/N: N builders of one folder write disjoint shards whose union is the dataset."""
    cfg = DatasetConfig(cases=[{"case": "flat", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=4, rotations=1,
                        size_px=32, points=64, grid=16, spp=4, aperture="overlap")
    before: set = set()
    for k in range(3):
        calls = []
        build_dataset(tmp_path, cfg, workers=1, part=(k, 3), progress=lambda d, n: calls.append((d, n)))
        now = {p.name for p in tmp_path.glob("shard_*.h5")}
        new = now - before
        assert new and all(int(name[6:11]) % 3 == k for name in new)  # shard_00004.h5 -> 4
        assert calls[-1] == (len(new), len(new))  # progress counts this part only
        man = json.loads((tmp_path / "manifest.json").read_text())
        assert ("finished" in man) == (k == 2)  # finished only once every shard exists
        before = now
    assert before == {s["file"] for s in man["shards"]}
    with pytest.raises(ValueError, match="part"):
        build_dataset(tmp_path, cfg, workers=1, part=(3, 3))


def test_glare_channels_are_grown_scaled_and_masked():
    from labkit.errors import CalibrationError
    from labkit.recon.preprocess import network_input

    yy, xx = np.mgrid[:32, :32]
    mask = (yy - 16) ** 2 + (xx - 16) ** 2 <= 100
    lights = np.zeros((32, 32, 3), np.float32)
    lights[..., 2] = 0.4
    lights[16, 16, 0] = 0.3  # one glare pixel in red, one at the mask's edge in green
    lights[16, 26, 1] = 0.3
    plain = network_input(lights, mask, "C", gain=1.0)
    assert (plain[0] > 0).sum() == 1 and plain[0].max() == pytest.approx(0.3)
    x = network_input(lights, mask, "C", gain=1.0, glare_gain=2.0, glare_dilate_px=2)
    assert (x[0] > 0).sum() == 13  # a disk of radius 2
    assert x[0].max() == pytest.approx(0.6)
    assert not (x[1] * ~mask).any() and 0 < (x[1] > 0).sum() < 13  # cut by the mask
    np.testing.assert_array_equal(x[2:], plain[2:])  # the shadowgraph and the mask are untouched
    with pytest.raises(CalibrationError, match="glare_dilate_px"):
        network_input(lights, mask, "C", gain=1.0, glare_dilate_px=1.5)
    with pytest.raises(CalibrationError, match="glare_gain"):
        network_input(lights, mask, "C", gain=1.0, glare_gain=0)


def test_input_options_travel_with_the_model(tiny_dataset, tmp_path):
    from labkit.recon.preprocess import input_options

    cfg = TrainConfig(variant="C", epochs=1, milestones=[], batch=4, points_per_sample=128, eval_samples=2,
                      threads=1, glare_gain=2.0, glare_dilate_px=1, hg_depth=3, global_channels=4, turn_weight=1.0)
    m = infer.load_model(train(tiny_dataset, tmp_path / "g", cfg, log=lambda m: None))
    assert input_options(m.meta["preprocess"]) == {"glare_gain": 2.0, "glare_dilate_px": 1}
    assert (m.net.cfg.hg_depth, m.net.cfg.global_channels, m.net.cfg.turn_head) == (3, 4, True)  # and load back
    # what the model was trained on is what its options give
    grown, _, _ = load_split(tiny_dataset, "val", "C", glare=input_options(m.meta["preprocess"]), limit=3)
    plain, _, _ = load_split(tiny_dataset, "val", "C", limit=3)
    assert (grown.inputs[:, :2] > 0).sum() > (plain.inputs[:, :2] > 0).sum()
    np.testing.assert_array_equal(grown.inputs[:, 2:], plain.inputs[:, 2:])
    with pytest.raises(ModelError, match="variant C only"):
        train(tiny_dataset, tmp_path / "e", TrainConfig(**{**cfg.__dict__, "variant": "E"}), log=lambda m: None)


def test_query_turned_mirrors_views_judged_the_other_way():
    """Canonical-turn models answer a view surely turned the other way with the depth mirror (y -> -y)
    of their canonical prediction, an undecided one with the blend of both turns weighted by the
    classifier's belief; without a classifier the query is PIFu's own."""
    torch.manual_seed(0)
    m = PIFu(PIFuConfig.small("C", canonical_turn=True)).eval()
    assert PIFu(PIFuConfig.small("C")).turn_logit(torch.rand(1, 4, 32, 32)) is None
    feats = m.features(torch.rand(2, 4, 32, 32))[-1]
    pts = torch.rand(2, 50, 3) * 2 - 1
    mirrored = pts * torch.tensor([1.0, -1.0, 1.0])
    with torch.no_grad():
        out = m.query_turned(feats, pts, torch.tensor([8.0, -9.0]))
        assert torch.allclose(out[0], m.query(feats, pts)[0])
        assert torch.allclose(out[1], m.query(feats, mirrored)[1])
        assert not torch.allclose(out[1], m.query(feats, pts)[1])
        both = m.query_turned(feats, pts, torch.tensor([0.0, 1.0]))
        a, b = m.query(feats, pts), m.query(feats, mirrored)
        assert torch.allclose(both[0], (a[0] + b[0]) / 2, atol=1e-6)  # undecided: front and back alike
        p = torch.sigmoid(torch.tensor(1.0))
        assert torch.allclose(both[1], p * a[1] + (1 - p) * b[1], atol=1e-6)
        assert torch.allclose(m.query_turned(feats, pts, None), m.query(feats, pts))


def test_canonical_turn_training_mirrors_the_turned_views(tmp_path):
    """On a grooved case seen at +-45 deg, the views turned the other way are trained mirrored, the
    turn classifier is part of the saved model, and inference reports its decision."""
    ds = tmp_path / "ds"
    build_dataset(ds, DatasetConfig(cases=[{"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 45.0}], time_steps=8,
                                    rotations=4, size_px=64, points=512, grid=32, spp=4,
                                    aperture="overlap"), workers=1)
    logs = []
    model_path = train(ds, tmp_path / "run", TrainConfig(epochs=1, milestones=[1], batch=4, points_per_sample=256,
                                                          eval_samples=2, threads=1, canonical_turn=True),
                       log=logs.append)
    line = next(m for m in logs if "canonical turn" in m)
    import re

    mirrored, total, labelled = (int(v) for v in re.search(r"(\d+) of (\d+) .* (\d+) labelled", line).groups())
    assert 0 < mirrored < total and labelled >= mirrored  # +45 and -45 deg views: some turned each way
    m = infer.load_model(model_path)
    assert m.net.cfg.canonical_turn and m.net.turn_classifier is not None
    x = np.zeros((4, 64, 64), np.float32)
    assert isinstance(infer.network_field(m, x).turn_logit, float)


def test_training_refuses_more_points_than_the_dataset_holds(tiny_dataset, tmp_path):
    with pytest.raises(ModelError, match="holds 512 occupancy samples"):
        train(tiny_dataset, tmp_path / "run", TrainConfig(epochs=1, points_per_sample=4096, threads=1), log=lambda m: None)


def _loaded(cfg: PIFuConfig, logit: float | None = None) -> infer.LoadedModel:
    """A LoadedModel around a random network; with `logit`, its turn classifier answers that logit."""
    torch.manual_seed(1)
    net = PIFu(cfg).eval()
    if logit is not None:
        last = net.turn_classifier.net[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(logit)
    return infer.LoadedModel(net, View(4.8, -0.3, 32), cfg.variant, {}, None, "", torch.device("cpu"))


@pytest.mark.parametrize("logit", [None, 0.7, 9.0, -9.0])
def test_network_field_is_query_turned(logit):
    """The network field (feature part of every MLP layer projected once per image, the turns
    sharing it, a node and its depth mirror evaluated once on a grid) gives PIFu.query_turned's
    occupancy, also with a global code, a depth scale and the out-of-image rule."""
    cfg = PIFuConfig.small("C", global_channels=8, canonical_turn=logit is not None)
    cfg.depth_scale, cfg.outside_zero = 1.28, True
    m = _loaded(cfg, logit)
    x = np.random.default_rng(0).random((4, 32, 32)).astype(np.float32)
    f = infer.network_field(m, x, chunk=300)
    pts = np.random.default_rng(1).uniform(-1.1, 1.1, (1000, 3)).astype(np.float32)
    with torch.no_grad():
        img = torch.from_numpy(x)[None]
        ref = m.net.query_turned(m.net.features(img)[-1], torch.from_numpy(pts)[None], m.net.turn_logit(img))[0]
    np.testing.assert_allclose(f(pts), ref.numpy(), atol=2e-6)
    n = 16
    idx = np.argwhere(np.random.default_rng(2).random((n + 1,) * 3) < 0.4)
    before = f.evaluations
    on_grid = f.grid(idx, n)
    asked = f.evaluations - before
    np.testing.assert_allclose(on_grid, f(infer._grid_coords(idx, n)), atol=2e-6)
    if logit == 0.7:  # both turns: each distinct node of the points and their depth mirrors, once
        mirrored = np.concatenate([idx, idx * (1, -1, 1) + (0, n, 0)])
        assert asked == len(np.unique(mirrored, axis=0)) < 2 * len(idx)
    else:
        assert asked == len(idx)


def test_carving_skips_the_network_outside_the_silhouette():
    """min(network, silhouette) is 0 where the silhouette is 0: those points are not queried."""
    asked = []

    def net(points):
        asked.append(len(points))
        return np.full(len(points), 0.8, np.float32)
    net.nonnegative = True
    sil = lambda p: np.where(p[:, 0] > 0, np.float32(0.6), np.float32(0.0))  # noqa: E731
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3)).astype(np.float32)
    out = infer.carve_field(net, sil)(pts)
    np.testing.assert_array_equal(out, np.where(pts[:, 0] > 0, 0.6, 0.0).astype(np.float32))
    assert asked == [int((pts[:, 0] > 0).sum())]
    signed = lambda p: np.full(len(p), -0.5, np.float32)  # noqa: E731  (not declared non-negative)
    assert (infer.carve_field(signed, sil)(pts) == -0.5).all()


def _smooth(sdf: np.ndarray, width: float = 0.01) -> np.ndarray:
    return (1 / (1 + np.exp(np.clip(sdf / width, -50, 50)))).astype(np.float32)


def _lamella_field(points: np.ndarray) -> np.ndarray:
    """A spreading drop: a cap on a thin sheet (0.035 thick, thinner than a 32-cell grid's 0.0625
    spacing) of radius 0.8, lying between the coarse grid's node layers, with a rim."""
    p = np.asarray(points, np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    cap = np.linalg.norm(p - (0.0, 0.0, -0.55), axis=1) - 0.3
    sheet = np.maximum(np.abs(p[:, 2] + 0.72) - 0.0175, r - 0.8)
    rim = np.hypot(r - 0.8, p[:, 2] + 0.70) - 0.04
    return _smooth(np.minimum(np.minimum(cap, sheet), rim))


@pytest.mark.parametrize("name", ["ellipsoid", "lamella"])
def test_coarse_to_fine_gives_the_dense_occupancy(name):
    """The narrow band with its closure reproduces the dense grid's occupancy (and volume) on a
    tilted ellipsoid and on a thin lamella that the coarse grid does not see, with far fewer queries."""
    if name == "ellipsoid":
        def f(points):
            p = np.asarray(points, np.float64) - (0.1, -0.05, -0.2)
            q = np.stack([p[:, 0] + 0.3 * p[:, 2], p[:, 1], p[:, 2]], 1) / (0.6, 0.45, 0.3)
            return _smooth((np.linalg.norm(q, axis=1) - 1) * 0.3)
    else:
        f = _lamella_field
    dense = infer.extract_dense(f, 128)
    nb = infer.extract_narrow_band(f, 128, coarse=32)
    a, b = dense.values > 0.5, nb.values > 0.5
    assert (a & b).sum() / (a | b).sum() > 0.999
    view = View(4.8, -0.3, 128)
    vd, vn = infer.mesh_from_field(dense, view).volume, infer.mesh_from_field(nb, view).volume
    assert vn == pytest.approx(vd, rel=1e-3)
    assert nb.queries * 8 < dense.queries


def _whole_grid_band(field, resolution, coarse, level=0.5):
    """The narrow band's refinement over the whole grid at every level (no boxes): the reference
    the boxed extraction must match node for node."""
    first = infer.extract_dense(field, coarse)
    vals, n = first.values, coarse
    known = np.ones(vals.shape, bool)
    while n < resolution:
        t = torch.from_numpy(vals)[None, None]
        fine = torch.nn.functional.interpolate(t, size=(2 * n + 1,) * 3, mode="trilinear",
                                               align_corners=True)[0, 0].numpy()
        nf = 2 * n
        kf = np.zeros(fine.shape, bool)
        kf[::2, ::2, ::2] = known
        inside = fine > level
        idx = np.argwhere(infer._crossing_corners(inside) & ~kf)
        while len(idx):
            at = tuple(idx.T)
            new = field(infer._grid_coords(idx, nf))
            now = new > level
            flipped = idx[now != inside[at]]
            fine[at], kf[at], inside[at] = new, True, now
            cells = (flipped[:, None, :] - infer._CORNERS[None]).reshape(-1, 3)
            cells = cells[((cells >= 0) & (cells < nf)).all(1)]
            corner = cells[:, None, :] + infer._CORNERS[None]
            ci = inside[corner[..., 0], corner[..., 1], corner[..., 2]]
            cand = corner[ci.any(1) & ~ci.all(1)].reshape(-1, 3)
            cand = cand[~kf[tuple(cand.T)]]
            idx = np.unique(cand, axis=0) if len(cand) else cand
        vals, n, known = fine, nf, kf
    return vals, known


def test_narrow_band_box_grows_along_a_sheet_and_matches_the_whole_grid(monkeypatch):
    """A thin sheet the coarse grid does not see reaches far beyond the box of the coarse nodes
    inside (the cap's): the band's closure traces it, the box grows, and every node's side, every
    evaluated value and the mesh are those of the refinement over the whole grid."""
    def f(points):
        p = np.asarray(points, np.float64)
        r = np.hypot(p[:, 0], p[:, 1])
        cap = np.linalg.norm(p - (0.0, 0.0, -0.55), axis=1) - 0.3
        sheet = np.maximum(np.abs(p[:, 2] + 0.72) - 0.0175, r - 0.8)
        return _smooth(np.minimum(cap, sheet))

    calls = []
    box = infer._Pyramid.box
    monkeypatch.setattr(infer._Pyramid, "box", lambda self, lv, lo, hi: calls.append(lv) or box(self, lv, lo, hi))
    nb = infer.extract_narrow_band(f, 128, coarse=32)
    ref, known = _whole_grid_band(f, 128, 32)
    assert calls.count(1) + calls.count(2) > 2  # a level's box was grown (each is built once otherwise)
    assert np.array_equal(nb.values > 0.5, ref > 0.5)
    np.testing.assert_array_equal(nb.box[known[nb.box_slices]], ref[nb.box_slices][known[nb.box_slices]])
    outside = np.ones(ref.shape, bool)
    outside[nb.box_slices] = False
    assert (ref > 0.5).any() and not (ref[outside] > 0.5).any()  # every node above the level is in the box
    view = View(4.8, -0.3, 128)
    whole = infer.mesh_from_field(infer.FieldResult(ref, 0, 128), view)
    m = infer.mesh_from_field(nb, view)
    assert len(m.faces) == len(whole.faces) and m.volume == pytest.approx(whole.volume, rel=1e-6)
    assert np.ptp(m.vertices[:, 0]) > 1.8  # the sheet, 1.6 of the 2 normalised units wide, is in the mesh
    empty = infer.extract_narrow_band(lambda p: np.zeros(len(p), np.float32), 64, coarse=16)
    assert empty.values.shape == (65, 65, 65) and not (empty.values > 0.5).any()
    assert len(infer.mesh_from_field(empty, view).faces) == 0


def test_marching_cubes_on_the_box_is_the_whole_grid():
    """The mesh from the box around the inside nodes equals the whole grid's, also where the
    shape touches the grid's faces (closed there by the layer of 0)."""
    from skimage import measure

    n = 48
    ax = np.linspace(-1, 1, n + 1, dtype=np.float32)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    v = np.clip(0.5 - (np.sqrt((X - 0.6) ** 2 + Y ** 2 + (2 * (Z + 0.9)) ** 2) - 0.5) * 10, 0, 1).astype(np.float32)
    res = infer.FieldResult(v, 0, n)
    view = View(4.8, -0.3, 128)
    m = infer.mesh_from_field(res, view)
    verts, faces, _, _ = measure.marching_cubes(np.pad(v, 1), level=0.5)
    whole = view.denormalise((verts - 1.0) / n * 2.0 - 1.0)
    assert m.is_watertight and len(m.faces) == len(faces)
    np.testing.assert_allclose(np.sort(m.vertices, 0), np.sort(whole, 0), atol=1e-5)
    assert len(infer.mesh_from_field(infer.FieldResult(np.zeros_like(v), 0, n), view).faces) == 0


def test_training_starts_from_a_model_files_weights(tiny_dataset, tmp_path):
    """--init: a run starts where a model file left off (its first-epoch loss is that model's, not a
    random network's), records the file's sha256, and refuses a file of another network."""
    from labkit.fileutil import file_sha256

    cfg = TrainConfig(variant="C", epochs=2, milestones=[], batch=4, points_per_sample=256, eval_samples=4,
                      threads=1, seed=1)
    first = train(tiny_dataset, tmp_path / "a", cfg, log=lambda m: None)
    lr0 = TrainConfig(**{**cfg.__dict__, "epochs": 1, "lr": 1e-12})  # no learning: the loss shows the start
    train(tiny_dataset, tmp_path / "scratch", lr0, log=lambda m: None)
    train(tiny_dataset, tmp_path / "init", TrainConfig(**{**lr0.__dict__, "init": str(first)}), log=lambda m: None)
    scratch = json.loads((tmp_path / "scratch" / "model.json").read_text())["history"][0]["loss"]
    init = json.loads((tmp_path / "init" / "model.json").read_text())["history"][0]["loss"]
    trained = json.loads((tmp_path / "a" / "model.json").read_text())["history"][-1]["loss"]
    assert init < scratch
    assert abs(init - trained) < abs(scratch - trained)
    saved = torch.load(tmp_path / "init" / "model.pt", map_location="cpu", weights_only=True)
    assert file_sha256(first) in json.dumps(saved, default=str)
    other = TrainConfig(**{**lr0.__dict__, "hg_depth": 1, "init": str(first)})
    with pytest.raises(ModelError, match="differs from this run's in"):
        train(tiny_dataset, tmp_path / "other", other, log=lambda m: None)
