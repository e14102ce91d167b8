"""The turn classifier refitted on its own (labkit.recon.turn, `labkit train-turn`): the occupancy
network is kept bit for bit, the classifier sees only the channels asked for, the run resumes,
and models it cannot refit are refused by name."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from labkit.cli import cli
from labkit.errors import ModelError
from labkit.recon import infer
from labkit.recon.train import TrainConfig, train
from labkit.recon.turn import TurnTrainConfig, channel_indices, mirror_order, train_turn
from labkit.synth.dataset import DatasetConfig, build_dataset


@pytest.fixture(scope="module")
def grooved(tmp_path_factory):
    """A grooved case at 45 deg (footprints elongated both ways) and a one-epoch canonical-turn C model."""
    root = tmp_path_factory.mktemp("turn")
    ds = root / "ds"
    build_dataset(ds, DatasetConfig(cases=[{"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 45.0}], time_steps=10,
                                    rotations=4, size_px=64, points=512, grid=32, spp=4,
                                    aperture="overlap"), workers=1)
    model = train(ds, root / "run", TrainConfig(epochs=1, milestones=[1], batch=4, points_per_sample=256,
                                                eval_samples=2, threads=1, canonical_turn=True), log=lambda m: None)
    return ds, model


def test_refit_keeps_the_network_and_reads_only_the_glare_channels(grooved, tmp_path):
    ds, base = grooved
    logs = []
    out = tmp_path / "C_glare.pt"
    rec = train_turn(base, ds, out, TurnTrainConfig(channels="glare", epochs=2, threads=1), log=logs.append)
    old, new = infer.load_model(base), infer.load_model(out)
    assert new.net.cfg.turn_channels == [0, 1, 3] and old.net.cfg.turn_channels is None
    so, sn = old.net.state_dict(), new.net.state_dict()
    body = [k for k in so if not k.startswith("turn_classifier.")]
    assert body and all(torch.equal(so[k], sn[k]) for k in body)  # the occupancy network untouched
    assert sn["turn_classifier.net.0.weight"].shape[1] == 3 and so["turn_classifier.net.0.weight"].shape[1] == 4
    x = torch.rand(2, 4, 64, 64)
    y = x.clone()
    y[:, 2] = torch.rand(2, 64, 64)  # another backlight image, same glare points and mask
    with torch.no_grad():
        assert torch.equal(new.net.turn_logit(x), new.net.turn_logit(y))
        assert not torch.equal(old.net.turn_logit(x), old.net.turn_logit(y))
    tt = new.meta["turn_training"]
    assert tt["channel_names"] == ["red", "green", "mask"] and tt["epochs"] == 2 == len(tt["history"]) and tt["flip"]
    assert 0.0 <= tt["val_accuracy"] <= 1.0 and tt["base_model_sha256"] == old.sha256
    assert rec["sha256"] == new.sha256
    assert any("labelled" in m for m in logs) and not out.with_name(out.name + ".turn-ckpt").exists()


class _Stop(Exception):
    pass


def _interrupted_after_first_epoch(base, ds, out):
    """A two-epoch refit stopped as its first epoch is logged (its checkpoint already written)."""
    def stop(m):
        if m.startswith("epoch 1/"):
            raise _Stop
    with pytest.raises(_Stop):
        train_turn(base, ds, out, TurnTrainConfig(epochs=2, threads=1), log=stop)


def test_refit_resumes_to_the_same_classifier(grooved, tmp_path):
    """Stopped after its first epoch and resumed, the run ends where an unbroken one does."""
    ds, base = grooved
    whole = tmp_path / "whole.pt"
    train_turn(base, ds, whole, TurnTrainConfig(epochs=2, threads=1), log=lambda m: None)
    part = tmp_path / "part.pt"
    _interrupted_after_first_epoch(base, ds, part)
    assert not part.exists() and part.with_name(part.name + ".turn-ckpt").exists()
    logs = []
    train_turn(base, ds, part, TurnTrainConfig(epochs=2, threads=1), log=logs.append, resume=True)
    assert any("resumed after epoch 1" in m for m in logs)
    a, b = infer.load_model(whole), infer.load_model(part)
    sa, sb = a.net.state_dict(), b.net.state_dict()
    assert all(torch.allclose(sa[k], sb[k], atol=1e-6) for k in sa if k.startswith("turn_classifier."))
    ha, hb = a.meta["turn_training"]["history"], b.meta["turn_training"]["history"]
    assert [h["val_accuracy"] for h in ha] == [h["val_accuracy"] for h in hb]
    assert a.meta["turn_training"]["best_epoch"] == b.meta["turn_training"]["best_epoch"]


def test_resume_refuses_a_checkpoint_of_another_run(grooved, tmp_path):
    ds, base = grooved
    out = tmp_path / "m.pt"
    _interrupted_after_first_epoch(base, ds, out)
    with pytest.raises(ModelError, match=r"made by another run \(differs in channels\)"):
        train_turn(base, ds, out, TurnTrainConfig(channels="glare", epochs=2, threads=1), log=lambda m: None, resume=True)
    out.with_name(out.name + ".turn-ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="cannot be read"):
        train_turn(base, ds, out, TurnTrainConfig(epochs=2, threads=1), log=lambda m: None, resume=True)


def test_refit_refuses_what_it_cannot_do(grooved, tiny_model, tmp_path):
    ds, base = grooved
    with pytest.raises(ModelError, match="not a canonical-turn model"):
        train_turn(tiny_model, ds, tmp_path / "x.pt", TurnTrainConfig(epochs=1, threads=1), log=lambda m: None)
    with pytest.raises(ModelError, match=r"variant C has input channels 0..3"):
        channel_indices("0,7", "C")
    with pytest.raises(ModelError, match="variant E takes one of"):
        channel_indices("glare", "E")
    assert channel_indices("glare", "C") == [0, 1, 3] and channel_indices(None, "C") == [0, 1, 2, 3]
    assert channel_indices("all", "E") == [0, 1] == channel_indices(None, "E")
    before = base.read_bytes()
    r = CliRunner().invoke(cli, ["train-turn", str(base), str(ds), "--out", str(base)])
    assert r.exit_code != 0 and "not over MODEL" in str(r.exception)
    with pytest.raises(ModelError, match="does not exist"):
        train_turn(base, ds, tmp_path / "no" / "m.pt", TurnTrainConfig(epochs=1, threads=1), log=lambda m: None)
    r = CliRunner().invoke(cli, ["train-turn", str(base), str(ds), "--out", str(tmp_path / "m.pt"), "--epochs", "0"])
    assert r.exit_code == 2 and "--epochs" in r.output
    assert base.read_bytes() == before  # MODEL left as it was


def test_model_files_without_turn_channels_still_load(grooved, tmp_path):
    """Files written before the classifier's channels could be chosen: the classifier sees every channel."""
    _, base = grooved
    obj = torch.load(base, map_location="cpu", weights_only=True)
    del obj["config"]["turn_channels"]
    old = tmp_path / "old.pt"
    torch.save(obj, old)
    m = infer.load_model(old)
    assert m.net.cfg.turn_channels is None and m.net.turn_classifier.net[0].weight.shape[1] == 4


def test_mirroring_a_drop_left_right_reverses_its_turn_label():
    """The label the mirrored training views get: an elongated footprint mirrored in x flips e sin 2 theta."""
    from labkit.recon.turn import turn_labels

    g = 16
    c = np.arange(g) - (g - 1) / 2
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    u, v = (x + y) / np.sqrt(2), (x - y) / np.sqrt(2)  # long axis at 45 deg in the x-y (footprint) plane
    occ = (u / 7) ** 2 + (v / 3) ** 2 + (z / 6) ** 2 <= 1
    packed = np.packbits(np.stack([occ, occ[::-1]]).reshape(2, -1), axis=1)
    label, labelled = turn_labels(packed, g, 0.02)
    assert labelled.all() and label[0] != label[1]


def test_mirrored_views_swap_the_lateral_leds():
    """Mirrored left-right, the red LED's glare points are where the green LED's would be."""
    assert mirror_order([0, 1, 3], "C") == [1, 0, 2]
    assert mirror_order([0, 1, 2, 3], "C") == [1, 0, 2, 3]
    assert mirror_order([0, 3], "C") is None  # red without green: no valid mirror
    assert mirror_order([0, 1], "E") == [0, 1]


def test_training_from_a_refitted_model_keeps_its_turn_classifier(grooved, tmp_path):
    """`labkit train --init` of a model whose classifier reads the glare channels builds the same
    classifier and starts from its weights, so the turn is decided from the first epoch on."""
    ds, base = grooved
    refit = tmp_path / "C_glare.pt"
    train_turn(base, ds, refit, TurnTrainConfig(channels="glare", epochs=2, threads=1), log=lambda m: None)
    logs = []
    cfg = TrainConfig(epochs=1, milestones=[], batch=4, points_per_sample=256, eval_samples=2, threads=1,
                      canonical_turn=True, lr=1e-12, init=str(refit))
    tuned = infer.load_model(train(ds, tmp_path / "tuned", cfg, log=logs.append))
    assert tuned.net.cfg.turn_channels == [0, 1, 3]
    assert not any("starts from scratch" in m for m in logs)
    so, sn = infer.load_model(refit).net.state_dict(), tuned.net.state_dict()
    cls = [k for k in so if k.startswith("turn_classifier.")]
    assert cls and all(torch.allclose(so[k], sn[k], atol=1e-6) for k in cls)
