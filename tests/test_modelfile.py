"""Model files checked before use: seeded mutations of the bundled E model, special files, the CLI.

Every mutation is written with torch.save into tmp_path and must be refused by
labkit.recon.modelfile.validate_model_file (and so by load_model and train-turn) with a one-line
ModelError naming what is wrong.
"""

import copy
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from labkit.errors import ModelError
from labkit.recon import infer
from labkit.recon.modelfile import FORMAT_VERSION, REQUIRED_FIELDS, validate_model_file

ROOT = Path(__file__).resolve().parents[1]
BUNDLED_E = ROOT / "labkit" / "recon" / "models" / "pifu_small_E.pt"


@pytest.fixture(scope="module")
def bundled():
    """The bundled E model's contents (tensors and plain data); tests mutate deep copies."""
    return torch.load(BUNDLED_E, map_location="cpu", weights_only=True)


def _save(obj, path: Path) -> Path:
    torch.save(obj, path)
    return path


def _refused(path: Path, *needles: str, **kw) -> str:
    with pytest.raises(ModelError) as info:
        validate_model_file(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert str(path) in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


def _float_tensor(obj, seed: int) -> tuple[str, int]:
    """A seeded choice of one floating state-dict tensor and one flat index in it."""
    rng = np.random.default_rng(seed)
    keys = sorted(k for k, t in obj["state_dict"].items() if t.is_floating_point() and t.numel() > 1)
    k = keys[int(rng.integers(len(keys)))]
    return k, int(rng.integers(obj["state_dict"][k].numel()))


def test_the_bundled_models_pass_and_their_hash_is_of_the_bytes_read():
    import hashlib

    for v in ("C", "E"):
        p = infer.BUNDLED / f"pifu_small_{v}.pt"
        mf = validate_model_file(p)
        assert mf.variant == v and mf.config.variant == v and mf.view.size_px == 128
        assert mf.sha256 == hashlib.sha256(p.read_bytes()).hexdigest()
        assert "state_dict" not in mf.meta and "preprocess" in mf.meta
    m = infer.load_model(None, "E")
    assert m.sha256 == mf.sha256 and m.meta["variant"] == "E"


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("bad, word", [(float("nan"), "NaN"), (float("inf"), "infinite"), (float("-inf"), "infinite")])
def test_a_non_finite_weight_is_refused_and_named(bundled, tmp_path, seed, bad, word):
    obj = copy.deepcopy(bundled)
    k, i = _float_tensor(obj, seed)
    obj["state_dict"][k].view(-1)[i] = bad
    p = _save(obj, tmp_path / "bad.pt")
    _refused(p, repr(k), f"1 {word}")
    # load_model refuses it at load, before any reconstruction could end in "No surface found"
    with pytest.raises(ModelError, match=word):
        infer.load_model(p)


@pytest.mark.parametrize("field", REQUIRED_FIELDS)
def test_a_missing_required_field_is_named(bundled, tmp_path, field):
    obj = copy.deepcopy(bundled)
    del obj[field]
    _refused(_save(obj, tmp_path / "m.pt"), f"no {field!r} field")


def test_a_missing_or_extra_tensor_is_named(bundled, tmp_path):
    obj = copy.deepcopy(bundled)
    k, _ = _float_tensor(obj, 5)
    del obj["state_dict"][k]
    _refused(_save(obj, tmp_path / "a.pt"), f"no tensor {k!r}")
    obj = copy.deepcopy(bundled)
    obj["state_dict"]["extra.weight"] = torch.zeros(3)
    _refused(_save(obj, tmp_path / "b.pt"), "'extra.weight'", "does not have")


def test_a_newer_format_version_is_refused_saying_which(bundled, tmp_path):
    obj = copy.deepcopy(bundled)
    obj["format_version"] = 99
    _refused(_save(obj, tmp_path / "m.pt"), "format_version 99", f"({FORMAT_VERSION})")
    for v in ("1", 0, True, 1.5):
        obj["format_version"] = v
        _refused(_save(obj, tmp_path / "m.pt"), "format_version is")


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_tensor_of_the_wrong_shape_is_named_with_both_shapes(bundled, tmp_path, seed):
    obj = copy.deepcopy(bundled)
    k, _ = _float_tensor(obj, seed)
    t = obj["state_dict"][k]
    obj["state_dict"][k] = torch.zeros((t.shape[0] + 1,) + tuple(t.shape[1:]))
    _refused(_save(obj, tmp_path / "m.pt"), repr(k), str(tuple(t.shape)), "config builds")


@pytest.mark.parametrize("mutate, needle", [
    (lambda o: o.__setitem__("variant", "X"), "variant is 'X'"),
    (lambda o: o.__setitem__("variant", "C"), "its config says 'E'"),
    (lambda o: o["view"].__setitem__("fov_mm", float("nan")), "view fov_mm"),
    (lambda o: o["view"].__setitem__("size_px", 0), "view size_px"),
    (lambda o: o["config"].__setitem__("bogus", 1), "unknown fields ['bogus']"),
    (lambda o: o["config"].__setitem__("stacks", 10 ** 9), "config field 'stacks'"),
    (lambda o: o["config"].__setitem__("mlp", "wide"), "config field 'mlp'"),
    (lambda o: o["config"].__setitem__("in_channels", 2), "in_channels is 2"),
    (lambda o: o["preprocess"].__setitem__("e_input", "x-ray"), "e_input is 'x-ray'"),
    (lambda o: o["preprocess"].__setitem__("crosstalk", [[1, 0, 0], [0, 1, 0], [0, 0, float("inf")]]), "crosstalk"),
    (lambda o: o["preprocess"].__setitem__("crosstalk", [[1, 1, 0], [1, 1, 0], [0, 0, 1]]), "singular"),
    (lambda o: o["preprocess"].pop("crosstalk"), "no 'crosstalk'"),
    (lambda o: o.__setitem__("state_dict", []), "state_dict is not"),
])
def test_ill_formed_fields_are_named(bundled, tmp_path, mutate, needle):
    obj = copy.deepcopy(bundled)
    mutate(obj)
    _refused(_save(obj, tmp_path / "m.pt"), needle)


def test_a_truncated_file_or_random_bytes_are_refused(tmp_path):
    raw = BUNDLED_E.read_bytes()
    rng = np.random.default_rng(28)
    for n in [0, 10, *rng.integers(1, len(raw) - 1, 6)]:
        p = tmp_path / f"cut{n}.pt"
        p.write_bytes(raw[:int(n)])
        _refused(p, "not a complete torch archive")
    p = tmp_path / "noise.pt"
    p.write_bytes(rng.bytes(100_000))
    _refused(p, "not a complete torch archive")


def test_a_flipped_bit_is_refused_unless_it_changed_nothing(tmp_path):
    """torch.load does not check the archive's CRC-32s; the validation does, so a flipped bit in the
    weights (which would load and reconstruct wrong shapes silently) is refused like one elsewhere.
    A flip in a field nothing reads (a local header's unused date) may load: with the same weights."""
    raw = BUNDLED_E.read_bytes()
    ref = validate_model_file(BUNDLED_E).data
    rng = np.random.default_rng(7)
    refused = 0
    for i in range(40):
        b = bytearray(raw)
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        p = tmp_path / f"flip{i}.pt"
        p.write_bytes(bytes(b))
        try:
            mf = validate_model_file(p)
        except ModelError as exc:
            assert "\n" not in str(exc) and str(p) in str(exc)
            refused += 1
        else:
            assert mf.meta == {k: v for k, v in ref.items() if k != "state_dict"}
            assert all(torch.equal(t, ref["state_dict"][k]) for k, t in mf.data["state_dict"].items())
    assert refused >= 36  # most bytes of the file are weights, covered by a CRC


def test_an_oversized_file_is_refused_unread(tmp_path):
    _refused(BUNDLED_E, "more than the 1000", limit_bytes=1000)


def test_a_fifo_is_refused_at_once_without_opening_it(tmp_path):
    fifo = tmp_path / "model.pt"
    os.mkfifo(fifo)

    def hung(signum, frame):
        raise TimeoutError("validate_model_file blocked on a FIFO")

    old = signal.signal(signal.SIGALRM, hung)
    signal.setitimer(signal.ITIMER_REAL, 5.0)
    t0 = time.monotonic()
    try:
        _refused(fifo, "not a regular file")
        with pytest.raises(ModelError, match="not a regular file"):
            infer.load_model(fifo)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert time.monotonic() - t0 < 1.0


def test_a_folder_is_refused(tmp_path):
    d = tmp_path / "model.pt"
    d.mkdir()
    _refused(d, "is a folder")


def test_train_turn_checks_the_model_before_reading_any_data(bundled, tmp_path):
    from labkit.recon.turn import train_turn

    obj = copy.deepcopy(bundled)
    k, i = _float_tensor(obj, 3)
    obj["state_dict"][k].view(-1)[i] = float("nan")
    bad = _save(obj, tmp_path / "nan.pt")
    with pytest.raises(ModelError, match=f"{k!r} holds 1 NaN"):
        train_turn(bad, tmp_path / "no_dataset", tmp_path / "new.pt", log=lambda m: None)
    obj = copy.deepcopy(bundled)
    del obj["dataset_config"]
    bad = _save(obj, tmp_path / "nodc.pt")
    with pytest.raises(ModelError, match="no dataset_config record"):
        train_turn(bad, tmp_path / "no_dataset", tmp_path / "new.pt", log=lambda m: None)
    # the same file is fine for inference, which does not read the training records
    assert validate_model_file(bad).variant == "E"


# ------------------------------------------------------------------ the CLI
@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """A four-frame simulated export (the cheapest recording `reconstruct` accepts)."""
    from labkit.synth.camera import CameraSettings, record_impact
    from labkit.synth.impact import sequence_for

    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=4, pre_trigger_frames=2)
    return record_impact(tmp_path_factory.mktemp("mf_exp") / "drop", sequence_for("flat"), st, seed=1)


def _cli(*args, cwd, timeout=120):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "labkit.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_reconstruct_refuses_a_bad_model_in_one_line(bundled, export, tmp_path):
    obj = copy.deepcopy(bundled)
    k, i = _float_tensor(obj, 11)
    obj["state_dict"][k].view(-1)[i] = float("nan")
    bad = _save(obj, tmp_path / "nan.pt")
    fifo = tmp_path / "fifo.pt"
    os.mkfifo(fifo)
    for model, needle in ((bad, f"{k!r} holds 1 NaN"), (fifo, "not a regular file")):
        r = _cli("reconstruct", export, "--model", model, "--resolution", "32", "--mm-per-px", "0.04",
                 "--out", tmp_path / "out", cwd=tmp_path, timeout=60)
        # the progress bar's one render (drawn before the model loads, on a non-terminal) aside
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("reconstruct ")]
        assert r.returncode == 1, r.stderr
        assert len(lines) == 1 and needle in lines[0] and str(model) in lines[0], r.stderr
        assert "Traceback" not in r.stderr + r.stdout
        assert not list((tmp_path / "out").rglob("*.ply"))  # no frame was reconstructed

