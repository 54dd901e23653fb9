"""The gathered multiple scattering (afhfit/render/gather.py, ``[render] gather_directions``)."""

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afhfit.errors import InputError
from afhfit.fit.jacobian import fragment_chunks, image_jacobian
from afhfit.fit.residuals import BlockColumn
from afhfit.groom.strands import Groom
from afhfit.fit.params import parametrisation
from afhfit.io.presets import default_preset
from afhfit.reference import BLOND_HAIR
from afhfit.reference.fibre import research_controls
from afhfit.render import lights_of, prepare_scene, render_linear, render_passes_linear
from afhfit.render.gather import GatherRows, gather_directions
from afhfit.scene import scene_from_dict
from afhfit.shading import shader_for
from afhfit.shading.research import params_from_values


def random_fibres(count, rng):
    t = rng.normal(size=(count, 3))
    return t / np.linalg.norm(t, axis=1, keepdims=True), rng.uniform(-1.4, 1.4, count)


@pytest.mark.parametrize("count", [8, 16, 33])
def test_directions_integrate_the_sphere(count):
    """sum_k w_k f(omega_k) estimates int f d omega: for f = 1 (4 pi) and for a lobe on the
    fibre's specular cone (the cone samples' purpose), against a quadrature in theta; and no
    weight exceeds 4 pi over the number of uniform directions (the balance heuristic's bound)."""
    rng = np.random.default_rng(1)
    tangent, theta_r = random_fibres(4000, rng)
    directions, weight = gather_directions(tangent, theta_r, count)
    assert directions.shape == (4000, count, 3) and weight.shape == (4000, count)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-9)
    assert np.max(weight) <= 4 * math.pi / (count - count // 2) * (1 + 1e-9)
    assert abs(np.mean(weight.sum(axis=1)) / (4 * math.pi) - 1) < 0.01

    theta = np.arcsin(np.clip(np.einsum("fki,fi->fk", directions, tangent), -1, 1))
    width = 0.12
    lobe = np.exp(-0.5 * ((theta + theta_r[:, None]) / width) ** 2)
    grid = np.linspace(-math.pi / 2, math.pi / 2, 20001)
    exact = np.array([2 * math.pi * np.trapezoid(np.exp(-0.5 * ((grid + r) / width) ** 2) * np.cos(grid), grid) for r in theta_r])
    assert abs(np.sum(weight * lobe) / np.sum(exact) - 1) < 0.02


def test_directions_are_fixed():
    """The same fragments get the same directions every time (a fit sees one smooth function)."""
    tangent, theta_r = random_fibres(50, np.random.default_rng(2))
    first, second = gather_directions(tangent, theta_r, 12), gather_directions(tangent, theta_r, 12)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


def two_fibre_scene(gather: int, apart: float = 0.05, lights=None):
    """Two straight vertical fibres side by side across the view, lit from the camera's side."""
    lights = lights or [{"name": "front", "direction": [0.3, -0.2, -1.0], "irradiance": [2.0, 2.0, 2.0]},
                        {"name": "side", "direction": [-1.0, 0.0, -0.2], "irradiance": [1.0, 1.5, 2.0]}]
    scene = scene_from_dict({
        "camera": {"origin": [0.0, 0.0, 2.0], "target": [0.0, 0.0, 0.0], "up": [0, 1, 0], "fov": 10.0, "width": 24, "height": 24},
        "groom": {"path": "procedural:wig"},
        "light": lights,
        "render": {"cache": False, "gather_directions": gather},
    })
    y = np.linspace(-0.3, 0.3, 13)
    points = np.concatenate([np.stack([np.full_like(y, x), y, np.zeros_like(y)], 1) for x in (-apart / 2, apart / 2)])
    groom = Groom(points.astype(np.float32), np.full(len(points), 0.012, np.float32), np.array([0, 13, 26]))
    return scene, groom


def blond_research():
    params = params_from_values(research_controls(BLOND_HAIR), "test")
    return shader_for("research", params), params


@pytest.fixture(scope="module")
def two_fibres():
    return {gather: prepare_scene(*two_fibre_scene(gather)) for gather in (0, 24)}


def test_gathered_fragments_shade_their_own_direct_light_as_before(two_fibres):
    shader, params = blond_research()
    assert isinstance(two_fibres[24].gathered, GatherRows) and two_fibres[0].gathered is None
    without, gathered = (render_passes_linear(shader, params, two_fibres[g]) for g in (0, 24))
    np.testing.assert_allclose(gathered["direct"], without["direct"], rtol=1e-5, atol=1e-7)
    assert float(jnp.sum(gathered["multiple"])) > 0
    np.testing.assert_allclose(gathered["direct"] + gathered["multiple"], render_linear(shader, params, two_fibres[24]),
                               rtol=1e-4, atol=1e-6)


def test_a_light_of_a_gathered_scene_renders_alone_as_with_the_others(two_fibres):
    shader, params = blond_research()
    both = render_linear(shader, params, two_fibres[24])
    side = render_linear(shader, params, lights_of(two_fibres[24], ["side"]))
    np.testing.assert_allclose(side[0], both[1], rtol=1e-5, atol=1e-7)


def test_a_gathered_scene_on_a_block_column_renders_its_blocks_as_the_whole_image_shows_them(two_fibres):
    """The fit renders a column of pixel blocks (fit/residuals.BlockColumn): the gathered fibres
    go with their fragments, renumbered as they are."""
    shader, params = blond_research()
    prepared = two_fibres[24]
    selection = np.zeros((24, 24), bool)
    selection[8:16, 8:12] = selection[4:8, 12:16] = True  # blocks across the two fibres, out of raster order
    column = BlockColumn.of(selection, 4)
    whole = np.asarray(render_passes_linear(shader, params, prepared)["multiple"])
    on_column = np.asarray(render_passes_linear(shader, params, column.scene(prepared))["multiple"])
    expected = column.images(whole)
    assert expected.max() > 0
    np.testing.assert_allclose(on_column, expected, rtol=1e-5, atol=1e-7 * expected.max())


def test_a_shader_without_multiple_scattering_renders_as_without_the_gather(two_fibres):
    """The production shader has no multiple scattering to gather: its images are the same."""
    preset = default_preset("production")
    shader = shader_for("production", preset.params)
    without, gathered = (render_linear(shader, preset.params, two_fibres[g]) for g in (0, 24))
    np.testing.assert_array_equal(np.asarray(gathered), np.asarray(without))


SHARDED_RUN = """
import sys, numpy as np, jax, importlib.util
spec = importlib.util.spec_from_file_location("gather_test", sys.argv[1])
test = importlib.util.module_from_spec(spec); spec.loader.exec_module(test)
from afhfit.render import prepare_scene, render_passes_linear
assert len(jax.local_devices()) == 2
prepared = prepare_scene(*test.two_fibre_scene(24))
assert len(prepared.gathered.weight.sharding.device_set) == 2 and prepared.gathered.weight.shape[0] % 2 == 0
shader, params = test.blond_research()
passes = jax.jit(render_passes_linear, static_argnums=0)(shader, params, prepared)
np.save(sys.argv[2], np.stack([np.asarray(passes["direct"]), np.asarray(passes["multiple"])]))
"""


def test_two_devices_gather_the_same_light(tmp_path, two_fibres):
    """The gathered fibres are sharded over the devices as the fragments are: the same passes."""
    output = tmp_path / "sharded.npy"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", SHARDED_RUN, str(Path(__file__)), str(output)], env=env, check=True,
                   capture_output=True, timeout=300)
    shader, params = blond_research()
    single = render_passes_linear(shader, params, two_fibres[24])
    sharded = np.load(output)
    for k, name in enumerate(("direct", "multiple")):
        expected = np.asarray(single[name])
        assert np.abs(sharded[k] - expected).max() <= 1e-6 * np.abs(expected).max(), name


def test_one_fibre_alone_gathers_nothing():
    """No fibre around: every gather ray leaves the groom, so no multiple scattering at all
    (Dual Scattering, too, has none to give: no fibre in front or behind)."""
    scene, groom = two_fibre_scene(16)
    alone = Groom(groom.points[:13], groom.diameters[:13], groom.offsets[:2])
    prepared = prepare_scene(scene, alone)
    assert prepared.stats["gathered_fibres"] == 0
    shader, params = blond_research()
    assert float(jnp.max(jnp.abs(render_passes_linear(shader, params, prepared)["multiple"]))) == 0.0


def test_a_nearer_neighbour_sends_more_light():
    """The gathered light falls with the neighbour's distance (it subtends less of the sphere),
    as the second order's geometry says; the direct light does not change."""
    shader, params = blond_research()
    multiple = []
    for apart in (0.03, 0.12):
        passes = render_passes_linear(shader, params, prepare_scene(*two_fibre_scene(32, apart)))
        multiple.append(float(jnp.sum(passes["multiple"])))
    assert multiple[0] > 1.5 * multiple[1] > 0


@pytest.mark.parametrize("kind, free", [("research", {"ior", "absorption", "longitudinal_roughness", "azimuthal_roughness"}),
                                        ("afc", {"tt_azimuthal_width", "forward_intensity", "back_width", "r_shift"})])
def test_gathered_render_finite_with_gradients_in_float32(two_fibres, kind, free):
    """Values and gradients finite in float32, and the fit's chunked Jacobian (fit/jacobian.py:
    the fragments and the gathered fibres in chunks of their own, several of each here) equal to
    forward-mode autodiff of the whole render."""
    start = default_preset(kind).params
    shader = shader_for(kind, start)
    par = parametrisation(start, frozenset(free), shader)
    y = jnp.asarray(par.coordinates(start))
    prepared = two_fibres[24]
    images = render_linear(shader, par.params(y), prepared)
    assert images.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(images)))
    whole = jax.jacfwd(lambda y: render_linear(shader, par.params(y), prepared))(y)
    assert bool(jnp.all(jnp.isfinite(whole)))
    chunks = fragment_chunks(prepared, chunk=8)
    assert len(chunks) == 2 and all(kind.offset.shape[0] >= 4 for kind in chunks)
    chunked = jax.jit(lambda y: image_jacobian(shader, par, y, chunks))(y)
    expected = np.asarray(whole).reshape(chunked.shape)
    scale = np.abs(expected).max(axis=(0, 1, 2))
    assert np.all(scale > 0)
    np.testing.assert_allclose(np.asarray(chunked) / scale, expected / scale, atol=2e-5, err_msg=kind)


def test_gathered_precompute_from_the_cache_is_the_same(tmp_path, monkeypatch):
    """A cached gather gives the same geometry; a damaged entry is reported and recomputed."""
    monkeypatch.setenv("AFHFIT_CACHE", str(tmp_path))
    scene, groom = two_fibre_scene(12)
    scene = dataclasses.replace(scene, render=dataclasses.replace(scene.render, cache=True))
    fresh = prepare_scene(scene, groom)
    entries = sorted((tmp_path / "render").glob("gather*.npz"))
    assert len(entries) == 1 + len(scene.lights)  # the hits, and each light's rows at them
    entries[0].write_bytes(entries[0].read_bytes()[:100])  # cut short
    again = prepare_scene(scene, groom)
    for a, b in zip(jax.tree.leaves((fresh.geometry, fresh.gathered)), jax.tree.leaves((again.geometry, again.gathered))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    cached = prepare_scene(scene, groom)
    for a, b in zip(jax.tree.leaves((fresh.geometry, fresh.gathered)), jax.tree.leaves((cached.geometry, cached.gathered))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("value", [-1, 4096, 2.5, "many"])
def test_bad_gather_directions_are_refused_in_one_line(value):
    with pytest.raises(InputError) as error:
        scene_from_dict({
            "camera": {"origin": [0, 0, 2], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 10.0, "width": 8, "height": 8},
            "groom": {"path": "procedural:wig"},
            "light": [{"name": "front", "direction": [0, 0, -1], "irradiance": [1, 1, 1]}],
            "render": {"gather_directions": value},
        })
    assert "gather_directions" in str(error.value) and "\n" not in str(error.value)
