"""What variant E sees: the silhouette alone (the paper's DFS2023E) or, for older files, the backlight too.

Also the glare-point blanking that the ablation and mirror experiments share.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labkit.errors import CalibrationError, ModelError
from labkit.recon import infer
from labkit.recon.data import load_split
from labkit.recon.preprocess import blank_glare_points, channel_names, input_options, network_input
from labkit.recon.train import TrainConfig, train
from labkit.recon.turn import channel_indices


def _frame():
    rng = np.random.default_rng(3)
    lights = rng.uniform(0.0, 1.0, (16, 16, 3)).astype(np.float32)
    mask = np.zeros((16, 16), bool)
    mask[4:12, 5:11] = True
    return lights, mask


def test_silhouette_input_is_the_mask_alone():
    lights, mask = _frame()
    x = network_input(lights, mask, "E", gain=1.0, e_input="silhouette")
    assert x.shape == (1, 16, 16)
    np.testing.assert_array_equal(x[0], mask.astype(np.float32))
    # the backlight seen through the drop changes nothing a silhouette E sees
    other = network_input(lights[::-1].copy(), mask, "E", gain=1.0, e_input="silhouette")
    np.testing.assert_array_equal(x, other)
    legacy = network_input(lights, mask, "E", gain=1.0)  # files that do not say: the backlight too
    assert legacy.shape == (2, 16, 16)
    np.testing.assert_allclose(legacy[0], lights[..., 2] * mask)
    assert channel_names("E", "silhouette") == ["mask"] and channel_names("E") == ["blue", "mask"]
    assert channel_indices(None, "E", "silhouette") == [0] and channel_indices(None, "E") == [0, 1]
    with pytest.raises(ModelError, match="channels 0..0 \\(mask\\)"):
        channel_indices("0,1", "E", "silhouette")
    with pytest.raises(CalibrationError, match="e_input 'shadow'"):
        network_input(lights, mask, "E", gain=1.0, e_input="shadow")


def test_blanking_glare_points():
    lights, mask = _frame()
    x = network_input(lights, mask, "C", gain=1.0)
    lateral = blank_glare_points(x.copy(), "lateral")
    assert not lateral[:2].any() and (lateral[2:] == x[2:]).all()
    sil = blank_glare_points(torch.from_numpy(x.copy())[None], "all")  # torch batches too
    assert not sil[0, :3].any() and torch.equal(sil[0, 3], torch.from_numpy(mask.astype(np.float32)))
    with pytest.raises(ValueError, match="blank 'blue'"):
        blank_glare_points(x, "blue")


def test_e_trains_on_the_silhouette_by_default_and_says_so(tiny_dataset, tmp_path):
    cfg = TrainConfig(variant="E", epochs=1, milestones=[1], batch=4, points_per_sample=128, eval_samples=2,
                      threads=1, canonical_turn=True)
    m = infer.load_model(train(tiny_dataset, tmp_path / "e", cfg, log=lambda s: None))
    assert m.meta["preprocess"]["e_input"] == "silhouette"
    assert m.net.cfg.in_channels == 1 and m.net.turn_classifier is not None
    data, _, _ = load_split(tiny_dataset, "val", "E", glare=input_options(m.meta["preprocess"]), limit=2)
    assert data.inputs.shape[1] == 1
    x = torch.from_numpy(data.inputs[:1].astype(np.float32))
    assert m.net.features(x)[-1].shape[0] == 1  # the network takes what the preprocessing makes
    with pytest.raises(ModelError, match="e_input 'blue'"):
        train(tiny_dataset, tmp_path / "bad", TrainConfig(**{**cfg.__dict__, "e_input": "blue"}), log=lambda s: None)


def test_an_e_file_without_e_input_is_a_backlight_e(tiny_dataset, tmp_path):
    cfg = TrainConfig(variant="E", epochs=1, milestones=[1], batch=4, points_per_sample=128, eval_samples=2,
                      threads=1, e_input="backlight")
    path = train(tiny_dataset, tmp_path / "e", cfg, log=lambda s: None)
    obj = torch.load(path, weights_only=True)
    assert obj["preprocess"].pop("e_input") == "backlight"
    torch.save(obj, tmp_path / "old.pt")  # as files written before e_input existed
    m = infer.load_model(tmp_path / "old.pt")
    assert input_options(m.meta["preprocess"]) == {} and m.net.cfg.in_channels == 2
    data, _, _ = load_split(tiny_dataset, "val", "E", glare=input_options(m.meta["preprocess"]), limit=1)
    assert data.inputs.shape[1] == 2
