"""labkit.recon.families: the model families registered by name, and a new family plugged in
from outside (here, from this test) reaching preprocessing, the turn classifier's channel sets,
the network's input width and the CLI without touching those modules."""

import click
import numpy as np
import pytest

from labkit.errors import ModelError
from labkit.recon import families, preprocess, turn
from labkit.recon.model import PIFuConfig


def test_the_bundled_families_by_code_and_name():
    assert families.get("C") is families.get("glare-points") is families.get("GLARE-POINTS")
    assert families.get("e").name == "silhouette" and not families.get("E").needs_colour
    assert families.default_for(True) == "C" and families.default_for(False) == "E"
    with pytest.raises(ModelError, match=r"model family 'X' is not one labkit knows \(known: glare-points \(C\), "
                                         r"silhouette \(E\)"):
        families.get("X")
    assert preprocess.channel_names("C") == ["red", "green", "blue", "mask"]
    assert preprocess.channel_names("E", "silhouette") == ["mask"]


def test_a_family_from_outside_reaches_every_consumer():
    fam = families.register(families.Family(
        code="B", name="backlight-only", reads="the masked backlight alone", needs_colour=False,
        channel_names=lambda meta: ["blue"], build_input=lambda norm, m, meta: [norm[..., 2]],
        channel_sets={"light": [0]}))
    try:
        lights = np.zeros((8, 8, 3), np.float32)
        lights[..., 2] = 0.5
        mask = np.zeros((8, 8), bool)
        mask[2:6, 2:6] = True
        x = preprocess.network_input(lights, mask, "backlight-only", gain=1.0)
        assert x.shape == (1, 8, 8) and x[0, 3, 3] == pytest.approx(0.5) and x[0, 0, 0] == 0
        assert PIFuConfig.small("B").in_channels == 1
        assert turn.channel_indices("light", "B") == [0]
        from labkit.commands.params import ModelFamily

        assert ModelFamily().convert("backlight-only", None, None) == "B"
        with pytest.raises(click.BadParameter, match="not one labkit knows"):
            ModelFamily().convert("nope", None, None)
    finally:
        families._FAMILIES.pop("B")


def test_a_colour_family_on_a_mono_recording_names_the_mono_ones(tmp_path):
    from labkit.io import photron
    from labkit.recon.infer import load_model
    from labkit.recon.pipeline import reconstruct_recording

    mono = photron.write(tmp_path / "mono" / "m", np.full((3, 32, 40), 900, np.uint16), fps=7500)
    with pytest.raises(ModelError, match=r"a glare-points \(C\) model reads colour frames.*one-plane Mono recording; "
                                         r"use a model that reads mono frames: silhouette \(E\) \(--variant E\)"):
        reconstruct_recording(mono, load_model(None, "C"), 0.02)
