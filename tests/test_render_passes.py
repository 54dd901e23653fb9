"""Render passes: each single-scattering lobe lit directly, their sum (direct) and the rest
(multiple), in one pass over the fragments; direct + multiple = the beauty render; the EXR of
``afhfit render --passes`` has the CONTRACT's channels."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest
from helpers import synthetic_prepared

import afhfit
from afhfit import cli
from afhfit.groom.mitsuba import write_mitsuba_curves
from afhfit.groom.strands import Groom
from afhfit.io.images import read_image
from afhfit.io.presets import default_preset, save_preset
from afhfit.render import render_linear, render_passes_linear
from afhfit.shading import geometry, shader_for

LOBES = {"afc": ["r", "tt", "trt", "glints"], "research": ["r", "tt", "trt", "residual"],
         "production": ["diffuse", "specular", "secondary", "rim"]}


@pytest.fixture(scope="module")
def prepared():
    return synthetic_prepared(size=20, lights=2, seed=3)


def passes_and_beauty(shader_name, params, prepared):
    shader = shader_for(shader_name, params)
    passes = {name: np.asarray(image) for name, image in render_passes_linear(shader, params, prepared).items()}
    return passes, np.asarray(render_linear(shader, params, prepared))


@pytest.mark.parametrize("shader_name", sorted(LOBES))
def test_direct_plus_multiple_is_the_beauty_image(shader_name, prepared):
    passes, beauty = passes_and_beauty(shader_name, default_preset(shader_name).params, prepared)
    assert list(passes) == ["direct", "multiple", *LOBES[shader_name]]
    for image in passes.values():
        assert image.shape == beauty.shape and image.dtype == np.float32
    np.testing.assert_allclose(passes["direct"] + passes["multiple"], beauty, rtol=1e-5, atol=1e-6 * beauty.max())
    np.testing.assert_allclose(sum(passes[name] for name in LOBES[shader_name]), passes["direct"], rtol=1e-6, atol=1e-7)
    assert all(passes[name].max() > 0 for name in LOBES[shader_name] if name != "rim")  # rim: back light only
    if shader_name == "production":  # no multiple scattering: exactly zero, not computed
        np.testing.assert_array_equal(passes["multiple"], 0.0)
    else:
        assert passes["multiple"].max() > 0


@pytest.mark.parametrize("shader_name", sorted(LOBES))
def test_the_lobes_sum_to_the_single_scattering(shader_name):
    """single_scattering_lobes against the shader's own single_scattering, on random angles."""
    rng = np.random.default_rng(0)
    angles = [jnp.asarray(rng.uniform(lo, hi, 500), jnp.float32) for lo, hi in ((-1.4, 1.4), (-1.4, 1.4), (-np.pi, np.pi))]
    geom = geometry(*angles, 0.0, jnp.asarray(rng.uniform(size=500), jnp.float32))
    params = default_preset(shader_name).params
    shader = shader_for(shader_name, params)
    lobes = shader.single_scattering_lobes(params, geom)
    assert list(lobes) == LOBES[shader_name]
    total = np.asarray(shader.single_scattering(params, geom))
    np.testing.assert_allclose(np.asarray(sum(lobes.values())), total, rtol=1e-5, atol=1e-6 * total.max())


def test_without_multiple_scattering_multiple_is_zero(prepared):
    params = dataclasses.replace(default_preset("afc").params, forward_intensity=jnp.asarray(0.0),
                                 back_intensity=jnp.asarray(0.0))
    assert not shader_for("afc", params).multiple
    passes, beauty = passes_and_beauty("afc", params, prepared)
    np.testing.assert_array_equal(passes["multiple"], 0.0)
    np.testing.assert_allclose(passes["direct"], beauty, rtol=1e-5, atol=1e-6 * beauty.max())


def test_a_lobe_switched_off_is_not_a_pass(prepared):
    params = dataclasses.replace(default_preset("afc").params,
                                 single=dataclasses.replace(default_preset("afc").params.single, tt_intensity=jnp.asarray(0.0)))
    passes, beauty = passes_and_beauty("afc", params, prepared)
    assert list(passes) == ["direct", "multiple", "r", "trt", "glints"]
    np.testing.assert_allclose(passes["direct"] + passes["multiple"], beauty, rtol=1e-5, atol=1e-6 * beauty.max())


def test_the_background_goes_to_multiple(prepared):
    grey = dataclasses.replace(prepared, background=(0.1, 0.2, 0.3))
    passes, beauty = passes_and_beauty("production", default_preset("production").params, grey)
    np.testing.assert_allclose(passes["direct"] + passes["multiple"], beauty, rtol=1e-5, atol=1e-6)
    uncovered = 1.0 - np.asarray(grey.alpha)
    expected = np.broadcast_to(uncovered[..., None] * [0.1, 0.2, 0.3], passes["multiple"].shape)
    np.testing.assert_allclose(passes["multiple"], expected, rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------- the public API and the command line

SCENE = """
[camera]
origin = [0.0, 0.0, 5.0]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov = 30.0
width = 16
height = 12
[groom]
path = "groom.txt"
[render]
shadow_resolution = 32
[[light]]
name = "key"
direction = [0.3, -0.4, -1.0]
[[light]]
name = "rim"
direction = [0.0, 0.2, 1.0]
"""


@pytest.fixture
def scene_file(tmp_path, monkeypatch):
    monkeypatch.setenv("AFHFIT_CACHE", str(tmp_path / "cache"))
    rng = np.random.default_rng(0)
    n = 40
    roots = rng.uniform(-0.5, 0.5, (n, 3)) * [1, 0, 1] + [0, 0.5, 0]
    s = np.linspace(0, 1, 5)[None, :, None]
    points = (roots[:, None] + s * [0, -1.0, 0]).reshape(-1, 3).astype(np.float32)
    write_mitsuba_curves(Groom(points, np.full(len(points), 0.01, np.float32), np.arange(0, len(points) + 1, 5)),
                         tmp_path / "groom.txt")
    (tmp_path / "scene.toml").write_text(SCENE)
    save_preset(default_preset("afc"), tmp_path / "preset.json")
    return tmp_path / "scene.toml"


def test_render_passes_api_matches_render(scene_file):
    scene, preset = afhfit.load_scene(scene_file), default_preset("afc")
    passes, images = afhfit.render_passes(scene, preset), afhfit.render(scene, preset)
    assert set(passes) == set(images) == {"key", "rim"}
    for light, image in images.items():
        p = passes[light]
        assert list(p) == ["direct", "multiple", *LOBES["afc"], "A"]
        assert p["A"].shape == (12, 16) and p["direct"].shape == (12, 16, 3)
        np.testing.assert_array_equal(p["A"], image[..., 3])
        np.testing.assert_allclose(p["direct"] + p["multiple"], image[..., :3], rtol=1e-5, atol=1e-6 * image.max())


def test_cli_passes_writes_the_contract_channels_as_float(scene_file, capsys):
    out = scene_file.parent / "out"
    status = cli.main(["render", str(scene_file), "--preset", str(scene_file.parent / "preset.json"), "--out", str(out),
                       "--passes"])
    assert status == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["key.exr", "passes", "rim.exr"]
    assert sorted(p.name for p in (out / "passes").iterdir()) == ["key.exr", "rim.exr"]  # no temporary files
    beauty, alpha = read_image(out / "key.exr")

    image = oiio.ImageInput.open(str(out / "passes" / "key.exr"))
    spec = image.spec()
    pixels = np.asarray(image.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)).reshape(spec.height, spec.width, -1)
    image.close()
    names = list(spec.channelnames)
    expected = {f"{name}.{c}" for name in ["direct", "multiple", *LOBES["afc"]] for c in "RGB"} | {"A"}
    assert set(names) == expected and len(names) == len(expected)
    assert spec.format == oiio.FLOAT and all(f == oiio.FLOAT for f in spec.channelformats or [spec.format])

    def rgb(name):
        return pixels[..., [names.index(f"{name}.{c}") for c in "RGB"]]

    np.testing.assert_allclose(rgb("direct") + rgb("multiple"), beauty, rtol=1e-5, atol=1e-6 * beauty.max())
    np.testing.assert_allclose(sum(rgb(name) for name in LOBES["afc"]), rgb("direct"), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(pixels[..., names.index("A")], alpha)


def test_cli_without_passes_writes_no_passes(scene_file, capsys):
    out = scene_file.parent / "out"
    assert cli.main(["render", str(scene_file), "--preset", str(scene_file.parent / "preset.json"), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["key.exr", "rim.exr"]
