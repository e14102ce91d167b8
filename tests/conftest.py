"""Shared fixtures: paths to the real Photron exports copied into tests/data/photron (MIT, pyMRAW)."""

import signal
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


def pytest_configure(config):
    """Ctrl-C as a terminal delivers it. A shell that starts pytest in the background (`cmd &` in a
    script) ignores SIGINT, and the ignoring is inherited by every labkit process a test starts,
    so the tests of what Ctrl-C does would see nothing happen."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def photron_dir() -> Path:
    return DATA / "photron"


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 10-step PLA dataset at 64 px (2 views per step), built once per test run."""
    from labkit.synth.dataset import DatasetConfig, build_dataset

    out = tmp_path_factory.mktemp("ds")
    cfg = DatasetConfig(cases=[{"case": "PLA", "U0_m_s": 0.7, "alpha_deg": 0.0}], time_steps=10, rotations=2,
                        size_px=64, points=512, grid=32, spp=4, aperture="overlap")
    build_dataset(out, cfg, workers=1)
    return out


@pytest.fixture(scope="session")
def tiny_model(tiny_dataset, tmp_path_factory):
    """A PIFu trained for two epochs on the tiny dataset (not accurate; for plumbing tests)."""
    from labkit.recon.train import TrainConfig, train

    out = tmp_path_factory.mktemp("model")
    return train(tiny_dataset, out / "run", TrainConfig(epochs=2, milestones=[1], batch=4, points_per_sample=256,
                                                        eval_samples=2, threads=1), log=lambda m: None)
