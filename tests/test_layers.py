"""The package's import layers (pyproject.toml [tool.importlinter]), checked with import-linter."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint(config: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.fail("lint-imports is not installed (pip install -e '.[test]')")
    return subprocess.run([exe, "--config", str(config), "--no-cache"], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_contracts_are_kept():
    r = _lint(ROOT / "pyproject.toml")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "4 kept, 0 broken" in r.stdout


def test_a_broken_contract_is_caught(tmp_path):
    """The same linter on a contract labkit breaks on purpose (the campaign code uses the analysis
    layer), so the check above can fail."""
    cfg = tmp_path / "broken.toml"
    cfg.write_text('[tool.importlinter]\nroot_package = "labkit"\n\n[[tool.importlinter.contracts]]\n'
                   'name = "campaign without analysis"\ntype = "forbidden"\nsource_modules = ["labkit.campaign"]\n'
                   'forbidden_modules = ["labkit.analysis"]\n')
    r = _lint(cfg)
    assert r.returncode != 0 and "BROKEN" in r.stdout, r.stdout[-2000:]


def test_a_reader_importing_another_is_caught(tmp_path):
    """The independence contract of the recording readers fails where one imports another."""
    cfg = tmp_path / "readers.toml"
    cfg.write_text('[tool.importlinter]\nroot_package = "labkit"\n\n[[tool.importlinter.contracts]]\n'
                   'name = "readers and the session store"\ntype = "independence"\n'
                   'modules = ["labkit.io.images", "labkit.io.imagefile"]\n')
    r = _lint(cfg)
    assert r.returncode != 0 and "1 broken" in r.stdout
