"""Photographs as references (CONTRACT.md, "Photographs"): the [photo] table, mattes, the
backdrop, camera gains and clipped highlights, in the residuals, the scores and on bad input."""

import dataclasses
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest

import afhfit.render as rendering
from afhfit.cli import main
from afhfit.errors import InputError
from afhfit.fit import data as fit_data_module
from afhfit.fit import fit_data
from afhfit.fit.data import backdrop_colour, photo_summary, read_reference_set
from afhfit.fit.figures import CLIPPED_COLOUR, comparison_figure
from afhfit.fit.problem import render_images, split_residual_data
from afhfit.fit.report import split_scores
from afhfit.fit.residuals import pyramid_jacobian, pyramid_residuals, relative_rmse
from afhfit.fit.settings import FitSettings
from afhfit.io.images import clipped_pixels, read_image, srgb_to_linear, write_image
from afhfit.scene import load_scene
from afhfit.shading import afc, shader_for

from helpers import synthetic_prepared
from test_fit_recovery import TRUTH

SIZE = 16


# ---------------------------------------------------------------- the model in the residuals


def photo_split(params, gain, background, seed=0, size=24, lights=2, saturation=0.98, compare_clipped=False):
    """A split whose references are photographed renders: clip(gain * hair + (1 - alpha) *
    background, 0, 1), every hair pixel partly covered (the synthetic scene's coverage is
    0.5-1), the clipped pixels those at or above ``saturation``."""
    prepared = synthetic_prepared(size=size, lights=lights, seed=seed)
    hair = np.asarray(rendering.render_linear(shader_for("afc", params), params, prepared))
    alpha = np.asarray(prepared.alpha)
    background = np.broadcast_to(np.asarray(background, np.float32), (lights, 3))
    photos = np.clip(hair * np.asarray(gain) + (1 - alpha)[None, ..., None] * background[:, None, None, :], 0.0, 1.0)
    clipped = np.any(photos >= saturation, axis=-1)
    coverage = np.repeat(alpha[None], lights, 0)
    return fit_data_module.split_from_arrays(
        prepared.light_names, prepared, photos, coverage, None if compare_clipped else clipped,
        gain=np.asarray(gain, np.float32), background=background)


def residuals_at_truth(split):
    """The fit's residuals (both levels, every pixel) and the report's scores at the true controls."""
    truth = afc.params_from_values(TRUTH, "truth")
    images = render_images(shader_for("afc", truth), truth, split.prepared)
    data = split_residual_data(split, FitSettings(levels=2, pixels=0))
    residual = np.asarray(pyramid_residuals(images, data, jnp.ones(2)))
    return residual, split_scores("train", split, np.asarray(images))


def test_clipped_highlights_are_not_compared():
    gain = [4.0, 3.0, 2.5]  # bright enough that the highlights clip
    split = photo_split(afc.params_from_values(TRUTH, "truth"), gain, [0.05, 0.05, 0.05])
    assert 0.02 < split.clipped[split.mask | split.clipped].mean() < 0.5, "the test needs some clipped hair"
    residual, lights = residuals_at_truth(split)
    assert np.max(np.abs(residual)) < 1e-4  # the true controls fit exactly where the camera did not clip
    for light in lights:
        assert light["relative_rmse"] < 1e-5 and light["clipped_pixels"] > 0
    # the same photographs with the clipped pixels compared: "at least this bright" read as "this bright"
    compared, _ = residuals_at_truth(photo_split(afc.params_from_values(TRUTH, "truth"), gain, [0.05, 0.05, 0.05],
                                                 compare_clipped=True))
    assert np.max(np.abs(compared)) > 0.1


def test_clipped_pixels_are_lower_bounds():
    """A clipped pixel says "at least this bright": a render as bright or brighter there costs
    nothing, a darker one does, and the one-sided residual's slope is the written Jacobian's."""
    gain = [4.0, 3.0, 2.5]
    split = photo_split(afc.params_from_values(TRUTH, "truth"), gain, [0.05, 0.05, 0.05])
    data = split_residual_data(split, FitSettings(levels=2, pixels=0))
    bound = np.concatenate([np.asarray(level.lower_bound) for level in data.levels])
    assert bound.any() and not bound.all()
    truth = afc.params_from_values(TRUTH, "truth")
    images = np.asarray(render_images(shader_for("afc", truth), truth, split.prepared))
    for scale, bound_residual in ((1.5, "zero"), (0.5, "negative")):
        residual = np.asarray(pyramid_residuals(jnp.asarray(images * scale), data, jnp.ones(2)))
        assert np.all(residual[bound] <= 0.0)
        if bound_residual == "zero":
            assert np.all(residual[bound] == 0.0) and np.any(residual[~bound] > 0.1)
        else:
            assert np.mean(residual[bound] < -0.1) > 0.5
    # d/ds of the residuals of s * images: the written Jacobian is zero where a bound is met
    flat = jnp.asarray(images.reshape(images.shape[0], -1, 3, 1))
    for scale in (0.5, 1.5):
        written = np.asarray(pyramid_jacobian(jnp.asarray(images * scale), flat, data, jnp.ones(2)))[:, 0]
        autodiff = np.asarray(jax.jacfwd(lambda s: pyramid_residuals(jnp.asarray(images) * s, data, jnp.ones(2)))(scale))
        np.testing.assert_allclose(written, autodiff, rtol=1e-4, atol=1e-6)
        assert np.all(written[bound] == 0.0) == (scale > 1)


def test_the_backdrop_is_composited_at_the_hair_s_edges():
    background = [0.3, 0.25, 0.2]
    split = photo_split(afc.params_from_values(TRUTH, "truth"), [0.5, 0.45, 0.6], background, saturation=2.0)  # nothing clips
    residual, lights = residuals_at_truth(split)
    assert np.max(np.abs(residual)) < 1e-4
    assert all(light["relative_rmse"] < 1e-5 and light["appearance_rmse"] < 1e-5 for light in lights)
    # the backdrop ignored: partly covered pixels then differ by (1 - alpha) * background
    ignored, _ = residuals_at_truth(dataclasses.replace(split, background=None))
    assert np.max(np.abs(ignored)) > 0.1


def test_the_jacobian_carries_the_camera_gain():
    """residuals.pyramid_jacobian of a photographed split (gain, backdrop offset, clipped blocks)
    against forward-mode autodiff of pyramid_residuals, for images linear in y (the chain rule
    through the camera's map and the encoding is what is tested, not the renderer)."""
    truth = afc.params_from_values(TRUTH, "truth")
    split = photo_split(truth, [1.5, 1.2, 0.9], [0.3, 0.25, 0.2], size=16)
    assert split.clipped.any()
    lights, height, width, _ = split.references.shape
    rng = np.random.default_rng(0)
    base = jnp.asarray(split.references * 0.9 + 0.01, jnp.float32)
    slopes = jnp.asarray(rng.normal(0.0, 0.01, (lights, height * width, 3, 4)), jnp.float32)

    def images(y):
        return base + jnp.einsum("lpcn,n->lpc", slopes, y).reshape(base.shape)

    data, weights = split_residual_data(split, FitSettings(levels=2, pixels=0)), jnp.ones(2)
    y = jnp.asarray(rng.normal(size=4), jnp.float32)
    written = pyramid_jacobian(images(y), slopes, data, weights)
    autodiff = jax.jacfwd(lambda z: pyramid_residuals(images(z), data, weights))(y)
    np.testing.assert_allclose(np.asarray(written), np.asarray(autodiff), rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------- reading photographs


def write_uint8(path, pixels, quality=None):
    height, width, channels = pixels.shape
    spec = oiio.ImageSpec(width, height, channels, "uint8")
    spec.channelnames = ("R", "G", "B")[:channels] if channels == 3 else ("Y",)
    if quality is not None:
        spec.attribute("Compression", f"jpeg:{quality}")
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(np.ascontiguousarray(pixels))
    out.close()


def test_a_jpeg_is_read_as_srgb_and_its_clipped_pixels_found(tmp_path):
    pixels = np.full((8, 8, 3), 128, np.uint8)
    pixels[2:4, 2:4] = 255  # a 2x2 highlight at full scale (JPEG subsamples the colour 2x2)
    write_uint8(tmp_path / "a.jpg", pixels, quality=100)
    rgb, alpha = read_image(tmp_path / "a.jpg")
    assert alpha is None
    np.testing.assert_allclose(rgb[6, 6], srgb_to_linear(128 / 255), atol=0.01)
    clipped = clipped_pixels(tmp_path / "a.jpg", 0.98)
    assert clipped[2:4, 2:4].all() and clipped.sum() <= 8  # JPEG may spread it a little, not far


def test_the_backdrop_estimate_ignores_specks_and_the_hair():
    rng = np.random.default_rng(0)
    image = np.broadcast_to(np.array([0.2, 0.3, 0.4]), (40, 40, 3)) + rng.normal(0, 0.01, (40, 40, 3))
    coverage = np.zeros((40, 40))
    coverage[10:30, 10:30] = 1.0
    image = np.where(coverage[..., None] > 0, 0.9, image)
    image[2, 2] = image[37, 5] = 1.0  # specks: stray hairs outside the matte
    np.testing.assert_allclose(backdrop_colour(image, coverage, np.zeros((40, 40), bool)), [0.2, 0.3, 0.4], atol=0.003)


# ---------------------------------------------------------------- scene files


def write_photo_scene(folder, photo_lines, size=SIZE, matte_size=SIZE, matte_value=255):
    """A scene of two JPEG references over a grey backdrop, a matte and a [photo] table."""
    photo = np.full((size, size, 3), 90, np.uint8)
    photo[4:12, 4:12] = (200, 150, 100)
    photo[5, 5] = 255
    for name in ("front", "back"):
        write_uint8(folder / f"{name}.jpg", photo, quality=95)
    matte = np.zeros((matte_size, matte_size, 1), np.uint8)
    matte[4:12, 4:12] = matte_value
    write_uint8(folder / "matte.png", matte)
    text = ["[camera]", "origin = [0.0, 0.4, 9.0]", "target = [0.0, -0.55, 0.0]", "up = [0.0, 1.0, 0.0]",
            "fov = 30.0", f"width = {size}", f"height = {size}", "[groom]", 'path = "procedural:wig"', "strands = 200",
            "[photo]", *photo_lines]
    for name, split in (("front", "train"), ("back", "heldout")):
        text += ["[[light]]", f'name = "{name}"', "direction = [0.0, -0.3, -1.0]", f'reference = "{name}.jpg"',
                 f'split = "{split}"']
    (folder / "scene.toml").write_text("\n".join(text) + "\n")
    return folder / "scene.toml"


def test_photo_references_read_with_the_matte_backdrop_and_clipping(tmp_path):
    scene = load_scene(write_photo_scene(tmp_path, ['matte = "matte.png"', "exposure = 0.5",
                                                    "white_balance = [1.0, 1.1, 0.9]"]))
    refs = read_reference_set(scene, scene.lights, FitSettings())
    assert refs.mask_sources == ("matte", "matte")
    assert refs.coverage[0, 4:12, 4:12].min() == 1.0 and refs.coverage[0].sum() == 64
    np.testing.assert_allclose(refs.background[0], srgb_to_linear(90 / 255), atol=0.005)
    np.testing.assert_allclose(refs.gain, [0.5, 0.55, 0.45], rtol=1e-6)
    assert refs.clipped[0, 5, 5] and refs.clipped[0].sum() <= 4
    given = dataclasses.replace(scene, photo=dataclasses.replace(scene.photo, background=(0.1, 0.2, 0.3)))
    np.testing.assert_allclose(read_reference_set(given, given.lights, FitSettings()).background, [[0.1, 0.2, 0.3]] * 2)


def test_a_light_s_own_matte_wins_over_the_scene_s(tmp_path):
    path = write_photo_scene(tmp_path, ['matte = "matte.png"'])
    own = np.zeros((SIZE, SIZE, 1), np.uint8)
    own[0:3, 0:3] = 255
    write_uint8(tmp_path / "own.png", own)
    path.write_text(path.read_text().replace('reference = "back.jpg"', 'reference = "back.jpg"\nmatte = "own.png"'))
    scene = load_scene(path)
    refs = read_reference_set(scene, scene.lights, FitSettings())
    assert refs.coverage[0].sum() == 64 and refs.coverage[1].sum() == 9
    write_uint8(tmp_path / "own.png", np.zeros((SIZE, SIZE, 1), np.uint8))
    with pytest.raises(InputError, match=r"\[\[light\]\] 'back'.matte: matte .*own.png is empty"):
        read_reference_set(scene, scene.lights, FitSettings())


def test_without_matte_or_alpha_the_mask_is_guessed(tmp_path):
    scene = load_scene(write_photo_scene(tmp_path, ["exposure = 1.0"]))
    assert read_reference_set(scene, scene.lights, FitSettings()).mask_sources == ("threshold (guessed)",) * 2


@pytest.mark.parametrize(
    "lines, kwargs, message",
    [
        (['matte = "matte.png"'], {"matte_size": 8}, r"scene.toml: \[photo\].matte: matte .*matte.png is 8x8 pixels, but the camera is 16x16"),
        (['matte = "matte.png"'], {"matte_value": 0}, r"scene.toml: \[photo\].matte: matte .*matte.png is empty"),
        (["exposure = 0"], {}, r"scene.toml: \[photo\].exposure: must be positive, got 0"),
        (["exposure = -1.5"], {}, r"scene.toml: \[photo\].exposure: must be positive, got -1.5"),
        (["exposures = 1.0"], {}, r"scene.toml: \[photo\]: unknown key 'exposures'"),
        (["white_balance = [1.0, 0.0, 1.0]"], {}, r"scene.toml: \[photo\].white_balance: every gain must be positive"),
        (['matte = "nowhere.png"'], {}, r"scene.toml: \[photo\].matte: no such image file"),
        (['background = "grey"'], {}, r"scene.toml: \[photo\].background \(linear RGB or 'outside-matte'\): expected 3"),
        (["background = [0.1, -0.2, 0.1]"], {}, r"scene.toml: \[photo\].background: must not be negative"),
    ],
)
def test_bad_photo_input_is_one_line_exit_2_nothing_written(tmp_path, capsys, lines, kwargs, message):
    scene = write_photo_scene(tmp_path, lines, **kwargs)
    out = tmp_path / "out"
    assert main(["fit", str(scene), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    assert re.search(message, error), error
    assert not out.exists()


def test_bad_photo_input_in_python_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="saturation"):
        load_scene(write_photo_scene(tmp_path, ["saturation = 1.5"]))


def test_a_fit_to_photographs_finds_the_material_of_the_clean_images():
    """Photographed references (gains, backdrop, clipped highlights): the fitted preset renders
    the clean images (hair over black, no camera) of lights it did not see."""
    truth = afc.params_from_values(TRUTH, "truth")
    gain, background = [1.8, 1.5, 1.3], [0.2, 0.2, 0.25]
    train, heldout = (photo_split(truth, gain, background, seed=seed) for seed in (0, 1))
    assert train.clipped.any() and heldout.clipped.any()
    data = fit_data_module.FitData(train, heldout)
    settings = FitSettings(levels=1, max_steps=60, rtol=1e-5, atol=1e-8, heldout_every=0.0)
    result = fit_data(data, "afc", afc.params_from_values({}, "start"), settings, ("lm",), progress=None)
    clean = np.asarray(render_images(shader_for("afc", truth), truth, heldout.prepared))
    fitted = np.asarray(render_images(shader_for("afc", result.preset.params), result.preset.params, heldout.prepared))
    for k in range(len(heldout.light_names)):
        assert relative_rmse(fitted[k], clean[k], heldout.mask[k] | heldout.clipped[k]) < 5e-3


def test_references_with_alpha_keep_a_black_backdrop_under_photo(tmp_path):
    """[photo] gains on path-traced references (alpha over black): the default backdrop is black,
    the mask the alpha."""
    image = np.zeros((SIZE, SIZE, 4), np.float32)
    image[4:12, 4:12] = (0.3, 0.2, 0.1, 1.0)
    write_image(tmp_path / "front.exr", image)
    write_image(tmp_path / "back.exr", image)
    path = write_photo_scene(tmp_path, ["exposure = 2.0"])
    path.write_text(path.read_text().replace(".jpg", ".exr"))
    scene = load_scene(path)
    refs = read_reference_set(scene, scene.lights, FitSettings())
    assert refs.mask_sources == ("alpha", "alpha")
    np.testing.assert_array_equal(refs.background, np.zeros((2, 3)))
    assert photo_summary(scene.photo)["background"].startswith("outside-matte")


def test_the_comparison_figure_marks_the_clipped_pixels():
    reference = np.full((8, 8, 3), 0.2)
    clipped = np.zeros((8, 8), bool)
    clipped[2, 3] = True
    rows = [{"name": "front", "split": "train", "reference": reference, "render": reference * 1.1,
             "mask": ~clipped, "clipped": clipped, "exposure": 1.0}]
    figure = comparison_figure(rows)
    photo_axis, fit_axis, difference_axis = figure.axes[:3]
    assert photo_axis.get_title().endswith("photo") and "photographed" in fit_axis.get_title()
    for axis in (photo_axis, difference_axis):
        overlay = axis.images[-1].get_array()
        assert overlay.shape == (8, 8, 4) and tuple(overlay[2, 3]) == CLIPPED_COLOUR and overlay[..., 3].sum() == 1
    assert len(fit_axis.images) == 1  # the fit as the camera records it, nothing drawn over it


def test_the_bundled_photo_set_is_photo_like_and_read_as_it_was_made():
    """configs/photo.toml: JPEGs without alpha, one matte, clipped highlights, and the backdrop
    estimated from the pixels outside the matte equal to the one reference_images/photo was made
    with (settings.json)."""
    root = Path(__file__).resolve().parents[1]
    made = json.loads((root / "reference_images" / "photo" / "settings.json").read_text())
    scene = load_scene(root / "configs" / "photo.toml")
    assert [light.name for light in scene.lights] == [light.name for light in load_scene(root / "configs" / "brown.toml").lights]
    refs = read_reference_set(scene, scene.lights, FitSettings())
    assert set(refs.mask_sources) == {"matte"}
    np.testing.assert_allclose(refs.gain, made["exposure"] * np.asarray(made["white_balance"]), rtol=1e-6)
    np.testing.assert_allclose(refs.background, np.broadcast_to(made["background"], refs.background.shape), atol=0.003)
    hair = refs.coverage >= 0.5
    clipped = (refs.clipped & hair).sum(axis=(1, 2)) / hair.sum(axis=(1, 2))
    assert np.all(clipped > 0) and np.all(clipped < 0.05)
