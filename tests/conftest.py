"""Shared fixtures: paths to the real Photron exports copied into tests/data/photron (MIT, pyMRAW)."""

from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture
def photron_dir() -> Path:
    return DATA / "photron"
