"""Shading the prepared fragments: analytic images, gradients, jit, background, device sharding."""

import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afhfit.groom.strands import Groom
from afhfit.render import prepare_scene, render_linear
from afhfit.scene import scene_from_dict
from afhfit.shading.base import AbstractShader, channels

SIZE = 48


class LambertShader(AbstractShader):
    """f = colour, attenuated by exp(-absorption * hair_count): radiance = f cos(theta_i) exp(...).

    Channels first, as every shader (afhfit/shading/base.py): (3, F, L).
    """

    name = "lambert-test"

    def single_scattering(self, params, geom):
        theta_i = jnp.asarray(geom.theta_i)
        return channels(params["colour"], theta_i) * jnp.ones_like(theta_i)

    def radiance(self, params, geom, table=None):  # no per-evaluation table (AbstractShader's None)
        shade = jnp.cos(geom.theta_i) * jnp.exp(-params["absorption"] * geom.hair_count)
        return self.single_scattering(params, geom) * shade


PARAMS = {"colour": jnp.array([0.9, 0.6, 0.3]), "absorption": jnp.array(0.4)}


def make_scene(lights, background=(0.0, 0.0, 0.0)):
    return scene_from_dict({
        "camera": {"origin": [0, 0, 5], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 30.0, "width": SIZE, "height": SIZE},
        "light": lights,
        "render": {"cache": False, "shadow_resolution": 32, "background": list(background)},
    })


def horizontal_fibres() -> Groom:
    """Three fibres along x, side by side in y, all at depth 5 (nothing in front of each other)."""
    points = np.array([[[-0.6, y, 0.0], [0.6, y, 0.0]] for y in (-0.2, 0.0, 0.2)], np.float32).reshape(-1, 3)
    return Groom(points, np.full(len(points), 0.02, np.float32), np.arange(0, len(points) + 1, 2))


def hanging_groom(n=150, seed=0) -> Groom:
    rng = np.random.default_rng(seed)
    roots = rng.uniform(-0.5, 0.5, (n, 3)) * [1, 0, 1] + [0, 0.5, 0]
    s = np.linspace(0, 1, 6)[None, :, None]
    points = roots[:, None] + s * [0, -1.0, 0] + s**2 * rng.normal(0, 0.15, (n, 1, 3))
    return Groom(points.reshape(-1, 3).astype(np.float32), np.full(n * 6, 0.01, np.float32), np.arange(0, n * 6 + 1, 6))


def hanging_scene(background=(0.0, 0.0, 0.0)):
    return make_scene([
        {"name": "key", "direction": [0.3, -0.4, -1.0], "irradiance": [2.0, 2.0, 2.0]},
        {"name": "rim", "direction": [-0.5, 0.1, 1.0], "irradiance": [1.0, 0.5, 0.25]},
    ], background)


def test_lambert_image_is_coverage_times_irradiance_times_cosine():
    a = np.radians(40.0)
    scene = make_scene([
        {"name": "front", "direction": [0, 0, -1], "irradiance": [2.0, 1.0, 0.5]},
        {"name": "slanted", "direction": [-np.sin(a), 0, -np.cos(a)], "irradiance": [1.0, 1.0, 1.0]},
    ])
    prepared = prepare_scene(scene, horizontal_fibres())
    unshadowed = {**PARAMS, "absorption": jnp.array(0.0)}  # the shadows have their own tests
    images = np.asarray(render_linear(LambertShader(), unshadowed, prepared))
    alpha = np.asarray(prepared.alpha)[..., None]
    colour = np.asarray(PARAMS["colour"])
    assert images.shape == (2, SIZE, SIZE, 3) and images.dtype == np.float32
    # the fibres run along x: theta_i = 0 for the front light, |theta_i| = 40 degrees for the other
    np.testing.assert_allclose(images[0], alpha * colour * [2.0, 1.0, 0.5], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(images[1], alpha * colour * np.cos(a), rtol=1e-5, atol=1e-7)
    assert np.all(images[:, alpha[..., 0] == 0] == 0)  # no hair, no light


def test_image_sums_weighted_fragment_radiance():
    prepared = prepare_scene(hanging_scene(), hanging_groom())
    images = np.asarray(render_linear(LambertShader(), PARAMS, prepared))
    g = prepared.geometry
    shade = np.cos(g.theta_i) * np.exp(-0.4 * np.asarray(g.hair_count))  # (F, L)
    expected = np.zeros((2, SIZE * SIZE, 3))
    for light in range(2):
        contribution = np.asarray(prepared.weight)[:, None] * shade[:, light, None] * np.asarray(PARAMS["colour"])
        np.add.at(expected[light], np.asarray(prepared.pixel), contribution * np.asarray(prepared.irradiance[light]))
    np.testing.assert_allclose(images.reshape(2, -1, 3), expected, rtol=1e-5, atol=1e-6)
    assert np.asarray(g.hair_count).max() > 0.5  # the shadows take part


def test_gradient_matches_finite_differences():
    prepared = prepare_scene(hanging_scene(), hanging_groom())
    probe = jnp.asarray(np.random.default_rng(0).uniform(size=(2, SIZE, SIZE, 3)), jnp.float32)

    def loss(absorption, colour):
        params = {"colour": colour, "absorption": absorption}
        return jnp.sum(probe * render_linear(LambertShader(), params, prepared))

    absorption, colour = jnp.array(0.4), PARAMS["colour"]
    grad_a, grad_c = jax.grad(loss, argnums=(0, 1))(absorption, colour)
    eps = 1e-2
    finite = (loss(absorption + eps, colour) - loss(absorption - eps, colour)) / (2 * eps)
    assert float(grad_a) == pytest.approx(float(finite), rel=1e-3)
    assert float(grad_a) < 0  # more absorption, darker
    tangent = jnp.array([1.0, -2.0, 0.5])
    _, directional = jax.jvp(lambda c: loss(absorption, c), (colour,), (tangent,))
    assert float(directional) == pytest.approx(float(jnp.dot(grad_c, tangent)), rel=1e-4)


def test_jit_with_the_shader_static_or_as_a_pytree():
    prepared = prepare_scene(hanging_scene(), hanging_groom())
    eager = render_linear(LambertShader(), PARAMS, prepared)
    static = jax.jit(render_linear, static_argnums=0)(LambertShader(), PARAMS, prepared)
    pytree = eqx.filter_jit(render_linear)(LambertShader(), PARAMS, prepared)
    np.testing.assert_allclose(static, eager, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(pytree, eager, rtol=1e-6, atol=1e-7)


def test_background_shows_where_the_hair_does_not_cover():
    background = (0.1, 0.2, 0.3)
    plain = prepare_scene(hanging_scene(), hanging_groom())
    with_background = prepare_scene(hanging_scene(background), hanging_groom())
    difference = np.asarray(render_linear(LambertShader(), PARAMS, with_background) - render_linear(LambertShader(), PARAMS, plain))
    expected = (1 - np.asarray(plain.alpha))[None, ..., None] * np.array(background)
    np.testing.assert_allclose(difference, np.broadcast_to(expected, difference.shape), atol=1e-6)


SHARDED_RUN = """
import sys, numpy as np, jax, importlib.util
spec = importlib.util.spec_from_file_location("shade_test", sys.argv[1])
test = importlib.util.module_from_spec(spec); spec.loader.exec_module(test)
from afhfit.render import prepare_scene, render_linear
assert len(jax.local_devices()) == 2
prepared = prepare_scene(test.hanging_scene(), test.hanging_groom())
assert len(prepared.weight.sharding.device_set) == 2 and prepared.weight.shape[0] % 2 == 0
image = jax.jit(render_linear, static_argnums=0)(test.LambertShader(), test.PARAMS, prepared)
np.save(sys.argv[2], np.asarray(image))
"""


def test_two_devices_render_the_same_image(tmp_path):
    output = tmp_path / "sharded.npy"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", SHARDED_RUN, str(Path(__file__)), str(output)], env=env, check=True,
                   capture_output=True, timeout=300)
    prepared = prepare_scene(hanging_scene(), hanging_groom())
    single = np.asarray(render_linear(LambertShader(), PARAMS, prepared))
    sharded = np.load(output)
    assert np.abs(sharded - single).max() <= 1e-6 * max(1.0, np.abs(single).max())


def test_shading_in_chunks_renders_and_differentiates_as_in_one_go(monkeypatch):
    """The fragments are shaded in chunks (shade.CHUNK_PAIRS): many small chunks give the same
    images, gradients and tangents as one chunk of everything, with the real shader (its
    Dual Scattering table is computed once, outside the chunks)."""
    from afhfit.render import shade
    from afhfit.shading import afc

    prepared = prepare_scene(hanging_scene(), hanging_groom())
    shader, params = afc.AFCShader(), afc.params_from_values({"back_width": 3.0}, "test")
    probe = jnp.asarray(np.random.default_rng(1).uniform(size=(2, SIZE, SIZE, 3)), jnp.float32)

    def results():
        loss = lambda p: jnp.sum(probe * render_linear(shader, p, prepared))
        tangent = jax.tree.map(jnp.ones_like, params)
        # traced anew for each CHUNK_PAIRS; compiled, as the fit runs it (op by op it took minutes)
        both = eqx.filter_jit(lambda p, t: (render_linear(shader, p, prepared), jax.grad(loss)(p), jax.jvp(loss, (p,), (t,))[1]))
        return both(params, tangent)

    one_go = results()
    monkeypatch.setattr(shade, "CHUNK_PAIRS", 64)
    assert prepared.weight.shape[0] * 2 // 64 >= 8  # really many chunks
    chunked = results()
    for a, b in zip(jax.tree.leaves(one_go), jax.tree.leaves(chunked)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-5, atol=1e-7)
