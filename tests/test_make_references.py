"""reference_images/make_references.py merge: two renders of other seeds averaged by their samples."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from afhfit.fit.report import appearance_error

SCRIPT = Path(__file__).resolve().parents[1] / "reference_images" / "make_references.py"


@pytest.fixture(scope="module")
def make_references():
    spec = importlib.util.spec_from_file_location("make_references", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def clean_image(size=64):
    """A smooth RGBA 'hair' image: a lit disc on black, its coverage falling to 0 over its outer tenth."""
    y, x = np.mgrid[0:size, 0:size] / size
    inside = np.clip((0.4 - np.hypot(x - 0.5, y - 0.5)) / 0.1, 0.0, 1.0).astype(np.float32)
    rgb = np.stack([0.3 + 0.2 * x, 0.2 + 0.1 * y, 0.1 + 0.05 * x * y], -1) * inside[..., None]
    return np.concatenate([rgb, inside[..., None]], -1).astype(np.float32)


def write_renders(module, folder: Path, spp: int, seed: int, rng, overrides=None, shift=0):
    """A folder as `render` leaves it: per light an EXR whose noise has variance 1/spp per sample
    (relative, on the hair) and whose coverage is each pixel's share of spp hits, its hair moved
    ``shift`` pixels to the right, and settings.json."""
    folder.mkdir()
    settings = {"scene_name": "test", "bsdf": {"type": "hair", "eumelanin": 0.3}, "max_depth": 32, "width": 64,
                "height": 64, "groom": {"strands": 10, "digest": str(seed)}, "spp": spp, "seed": seed, "lights": {}}
    settings.update(overrides or {})
    for name in ("front", "back"):
        image = np.roll(clean_image(), shift, axis=1)
        noisy = image.copy()
        noisy[..., :3] *= 1.0 + rng.normal(0.0, 1.0 / np.sqrt(spp), image[..., :3].shape)
        noisy[..., 3] = rng.binomial(spp, image[..., 3]) / spp
        module.write_exr(folder / f"{name}.exr", noisy)
        settings["lights"][name] = {"split": "train", "seconds_wall": 10.0, "seconds_cpu": 20.0}
    (folder / "settings.json").write_text(json.dumps(settings))


def test_merged_renders_are_the_sample_weighted_mean_and_their_noise_is_measured(make_references, tmp_path):
    rng = np.random.default_rng(0)
    write_renders(make_references, tmp_path / "a", 100, 0, rng)
    write_renders(make_references, tmp_path / "b", 300, 1, rng)
    assert make_references.main(["merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m")]) == 0
    settings = json.loads((tmp_path / "m" / "settings.json").read_text())
    assert settings["spp"] == 400 and settings["seed"] == [0, 1]
    clean = clean_image()
    mask = clean[..., 3] > 0.5
    for name in ("front", "back"):
        a, b, merged = (make_references.read_rgba(tmp_path / f / f"{name}.exr") for f in ("a", "b", "m"))
        np.testing.assert_allclose(merged, (100 * a + 300 * b) / 400, rtol=2e-3, atol=1e-4)  # half floats
        noise = settings["lights"][name]["noise"]
        # the merged image's own error against the noise-free one, as the two renders' difference predicts it
        actual = appearance_error(merged[..., :3], clean[..., :3], mask)["appearance_rmse"]
        assert noise["appearance_rmse_merged"] == pytest.approx(actual, rel=0.2)
        assert noise["appearance_rmse_merged"] < noise["appearance_rmse_between"] / 2
        assert settings["lights"][name]["seconds_wall"] == 20.0
        assert noise["coverage_difference_over_noise"] == pytest.approx(1.0, abs=0.25)  # the same hair, its digest aside


@pytest.mark.parametrize("overrides, shift, named", [({"bsdf": {"type": "hair", "eumelanin": 0.8}}, 0, "bsdf"),
                                                     ({"seed": 0}, 0, "seed 0"), ({"seed": [0, 2]}, 0, "seed 0"),
                                                     ({"width": 32}, 0, "width"),
                                                     ({"groom": {"strands": 20}}, 0, "groom"), ({}, 1, "coverage")])
def test_renders_of_another_image_are_not_merged(make_references, tmp_path, capsys, overrides, shift, named):
    """Other parameters, the same samples, or hair a pixel away: one line naming the file, nothing written."""
    rng = np.random.default_rng(0)
    write_renders(make_references, tmp_path / "a", 100, 0, rng)
    write_renders(make_references, tmp_path / "b", 100, 1, rng, overrides, shift)
    assert make_references.main(["merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and named in error and str(tmp_path / "b") in error
    assert not (tmp_path / "m").exists()
