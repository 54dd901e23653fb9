"""The production shader (Kajiya-Kay with Goldman's directionality and a rim): its limits and
behaviour, extremes and gradients."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from afhfit.errors import InputError
from afhfit.shading import SHADERS, geometry, production, shader_for

DEG = math.pi / 180
OFF = {f"{x}_intensity": 0.0 for x in production.COMPONENTS}


def params(**values):
    return production.params_from_values(values, "test")


def in_float64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


radiance = eqx.filter_jit(lambda shader, p, g: shader.radiance(p, g))
single = eqx.filter_jit(lambda shader, p, g: shader.single_scattering(p, g))


def grid(n=7, hair_count=0.0):
    a = jnp.linspace(-85.0, 85.0, n) * DEG
    ti, tr, ph = jnp.meshgrid(a, a, jnp.linspace(-math.pi, math.pi, n), indexing="ij")
    return geometry(ti, tr, ph, hair_count)


def test_diffuse_alone_is_colour_times_intensity_times_cos_theta_i():
    p = params(**dict(OFF, diffuse_intensity=0.6, diffuse_color=[0.9, 0.5, 0.2], frontlit_gain=1.0, backlit_gain=1.0))
    g = grid()
    expected = np.asarray([0.54, 0.3, 0.12]) * np.cos(np.asarray(g.theta_i))[..., None]  # (..., 3)
    f = np.moveaxis(np.asarray(radiance(production.ProductionShader(), p, g)), 0, -1)
    np.testing.assert_allclose(f, expected, rtol=1e-5, atol=1e-7)


def test_goldman_gains_mix_front_and_back_light():
    p = params(**dict(OFF, diffuse_intensity=1.0, diffuse_color=[1, 1, 1], frontlit_gain=2.0, backlit_gain=0.5))
    phi = jnp.array([0.0, math.pi / 2, math.pi])
    f = single(production.ProductionShader(), p, geometry(0.0, 0.0, phi))[0]
    np.testing.assert_allclose(f, [2.0, 1.25, 0.5], rtol=1e-6)


@pytest.mark.parametrize("shift", [-10.0, 0.0, 7.5])
@pytest.mark.parametrize("lobe", ["specular", "secondary"])
def test_specular_peaks_at_the_shifted_mirror_cone(shift, lobe):
    values = dict(OFF, **{f"{lobe}_intensity": 0.8, f"{lobe}_shift": shift, f"{lobe}_exponent": 50.0,
                          f"{lobe}_color": [1.0, 0.5, 0.25]})
    p = params(**values)
    shader = production.ProductionShader()
    for theta_i in (-0.6, 0.0, 0.4):
        theta_r = jnp.linspace(-math.pi / 2, math.pi / 2, 20001)
        f = np.asarray(single(shader, p, geometry(theta_i, theta_r, 0.0)))  # (3, theta_r)
        peak = float(theta_r[int(np.argmax(f[0]))])
        assert peak == pytest.approx(2 * shift * DEG - theta_i, abs=1e-3)  # theta_r = -theta_i, moved by the shift
        np.testing.assert_allclose(f.max(axis=1), [0.8, 0.4, 0.2], rtol=1e-5)
        # Kajiya-Kay: cos^p of the angle to the cone
        offset = 0.1
        at = single(shader, p, geometry(theta_i, 2 * shift * DEG - theta_i + offset, 0.0))[0]
        assert float(at) == pytest.approx(0.8 * math.cos(offset) ** 50, rel=1e-4)


def test_specular_exponent_sets_the_width_and_no_light_beyond_the_cone():
    shader = production.ProductionShader()
    theta_r = jnp.linspace(-math.pi / 2, math.pi / 2, 4001)
    widths = []
    for exponent in (5.0, 50.0, 500.0):
        p = params(**dict(OFF, specular_intensity=1.0, specular_exponent=exponent, specular_shift=0.0))
        f = np.asarray(single(shader, p, geometry(0.0, theta_r, 0.0)))[0]
        widths.append(np.sum(f > 0.5))
        assert np.all(f >= 0)
    assert widths[0] > widths[1] > widths[2]
    # theta_i + theta_r more than 90 degrees from the cone: nothing, not a negative cosine power
    p = params(**dict(OFF, specular_intensity=1.0, specular_exponent=3.0, specular_shift=0.0))
    assert float(jnp.max(single(shader, p, geometry(1.2, 0.8, 0.0)))) == 0.0


def test_rim_only_in_back_light():
    p = params(**dict(OFF, rim_intensity=0.7, rim_color=[1.0, 0.8, 0.5], rim_exponent=4.0))
    shader = production.ProductionShader()
    phi = jnp.linspace(-math.pi, math.pi, 721)
    f = np.asarray(single(shader, p, geometry(0.3, -0.2, phi)))[0]
    assert f[360] == 0.0  # phi = 0: viewer on the light's side
    np.testing.assert_allclose(f[[0, -1]], 0.7, rtol=1e-5)  # straight through the fibre
    np.testing.assert_allclose(f, 0.7 * ((1 - np.cos(np.asarray(phi))) / 2) ** 4, rtol=1e-4, atol=1e-7)
    front = np.abs(np.asarray(phi)) < math.pi / 2
    assert f[front].max() < 0.7 * 0.5**4 + 1e-6 < f[~front].max()
    # independent of the inclinations, and unaffected by Goldman's gains
    g = geometry(jnp.array([-1.0, 0.0, 1.2]), jnp.array([0.5, -1.3, 0.0]), math.pi)
    np.testing.assert_allclose(single(shader, p, g)[0], 0.7, rtol=1e-5)
    np.testing.assert_array_equal(single(shader, params(**dict(OFF, rim_intensity=0.7, rim_color=[1.0, 0.8, 0.5], rim_exponent=4.0,
                                                            backlit_gain=5.0)), g), single(shader, p, g))


def test_hairs_in_the_way_shadow_it():
    shader = production.ProductionShader()
    p = params()
    lit = radiance(shader, p, grid(5, 0.0))
    np.testing.assert_allclose(radiance(shader, p, grid(5, 0.25)), 0.75 * lit, rtol=1e-6)
    np.testing.assert_array_equal(radiance(shader, p, grid(5, 3.0)), 0.0)


def test_defaults_look_blond():
    shader = production.ProductionShader()
    f = np.asarray(radiance(shader, params(), grid(9)))
    mean = f.reshape(3, -1).mean(axis=1)
    assert mean[0] > mean[1] > mean[2] > 0
    assert np.all(f >= 0)


def test_each_control_changes_only_its_own_component():
    """Jacobian structure: a control moves its own term; Goldman's gains every term but the rim."""
    p = params()
    g = geometry(jnp.array([0.2, -0.4, 0.1]), jnp.array([-0.1, 0.5, 0.0]), jnp.array([0.6, 2.8, -1.5]))
    jac = jax.jacfwd(lambda c: production.components(c, g))(p)
    for component, grads in jac.items():
        for name in production.ProductionParams.CONTROLS:
            owner = name.split("_")[0]
            owns = owner == component or (owner in ("frontlit", "backlit") and component != "rim")
            norm = float(jnp.max(jnp.abs(getattr(grads, name))))
            assert (norm > 0) == owns, (component, name)


# ---------------------------------------------------------------- extremes, precision, gradients

colours = st.lists(st.floats(0, 1), min_size=3, max_size=3)
controls = st.fixed_dictionaries({
    **{f"{x}_intensity": st.floats(0, 1000) for x in production.COMPONENTS},
    **{f"{x}_color": colours for x in production.COMPONENTS},
    "specular_shift": st.floats(-45, 45), "secondary_shift": st.floats(-45, 45),
    "specular_exponent": st.floats(1, 1000), "secondary_exponent": st.floats(1, 1000), "rim_exponent": st.floats(1, 1000),
    "frontlit_gain": st.floats(0, 100), "backlit_gain": st.floats(0, 100),
})
angles = st.floats(-89.9, 89.9).map(lambda d: d * DEG)


@eqx.filter_jit
def radiance_and_gradient(p, g):
    shader = production.ProductionShader()
    return jax.value_and_grad(lambda q: jnp.sum(shader.radiance(q, g)))(p)


@settings(max_examples=40, deadline=None)
@given(controls, angles, angles, st.floats(-math.pi, math.pi), st.floats(0, 1e4))
def test_values_and_gradients_finite_at_extremes(values, theta_i, theta_r, phi, n):
    value, grads = radiance_and_gradient(params(**values), geometry(theta_i, theta_r, phi, n))
    assert np.isfinite(value) and value >= 0
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


def test_gradients_finite_exactly_at_the_edges():
    """phi = 0 (rim base 0), the cone edge (cosine 0), exponents 1 and 1000."""
    g = geometry(jnp.array([0.0, 0.3, 0.0]), jnp.array([math.pi / 2, 0.0, 0.0]), jnp.array([0.0, 0.0, math.pi]))
    for exponent in (1.0, 1000.0):
        p = params(specular_shift=0.0, specular_exponent=exponent, secondary_exponent=exponent, rim_exponent=exponent)
        value, grads = radiance_and_gradient(p, g)
        assert np.isfinite(value)
        assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


def test_float32_agrees_with_float64():
    shader = production.ProductionShader()
    p = params()
    g = grid(7, 0.3)
    f32 = np.asarray(radiance(shader, p, g))
    with jax.enable_x64(True):
        f64 = np.asarray(radiance(shader, in_float64(p), jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), g)))
    np.testing.assert_allclose(f32, f64, rtol=1e-4, atol=1e-7 * f64.max())


def test_gradients_match_finite_differences():
    shader = production.ProductionShader()
    with jax.enable_x64(True):
        p = in_float64(params())
        g = geometry(*(jnp.asarray(x, jnp.float64) for x in
                       ([0.2, -0.5, 0.8], [-0.3, 0.2, -0.8], [0.4, 2.9, 1.0], [0.0, 0.3, 0.0])))
        loss = jax.jit(lambda q: jnp.sum(shader.radiance(q, g) * jnp.array([1.0, 0.7, 0.3])[:, None]))
        grads = jax.jit(jax.grad(loss))(p)
        leaves, treedef = jax.tree_util.tree_flatten(p)
        for k, (leaf, grad) in enumerate(zip(leaves, jax.tree_util.tree_leaves(grads))):
            for j in range(leaf.size):
                step = 1e-6 * max(1.0, abs(float(leaf.ravel()[j])))
                bump = lambda s: jax.tree_util.tree_unflatten(
                    treedef, [x if i != k else x.ravel().at[j].add(s).reshape(x.shape) for i, x in enumerate(leaves)])
                fd = (loss(bump(step)) - loss(bump(-step))) / (2 * step)
                assert float(grad.ravel()[j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-10), (k, j)


# ---------------------------------------------------------------- configuration and presets


def count_equations(shader, p, g):
    return len(jax.make_jaxpr(lambda q: shader.radiance(q, g))(p).jaxpr.eqns)


def test_components_fixed_off_leave_the_traced_graph():
    assert SHADERS["production"].shader_class is production.ProductionShader
    g = grid(3)
    full = params()
    no_rim = params(rim_intensity=0.0)
    no_spec = params(specular_intensity=0.0, secondary_intensity=0.0)
    assert shader_for("production", full).components == frozenset(production.COMPONENTS)
    assert shader_for("production", no_rim).components == frozenset({"diffuse", "specular", "secondary"})
    assert shader_for("production", no_rim, frozenset({"rim_intensity"})).components == frozenset(production.COMPONENTS)
    sizes = [count_equations(shader_for("production", p), p, g) for p in (full, no_rim, no_spec)]
    assert sizes[1] < sizes[0] and sizes[2] < sizes[1]
    for p in (no_rim, no_spec):  # leaving out a zero term changes nothing
        np.testing.assert_allclose(radiance(shader_for("production", p), p, g), radiance(production.ProductionShader(), p, g), rtol=1e-6)
    nothing = params(**OFF)
    np.testing.assert_array_equal(radiance(shader_for("production", nothing), nothing, g), 0.0)


def test_presets_round_trip_and_errors():
    values = production.values_from_params(params())
    assert values["specular_shift"] == pytest.approx(-5.0) and values["secondary_shift"] == pytest.approx(7.5)
    changed = dict(values, rim_color=[0.2, 0.4, 0.6], specular_shift=-3.0, backlit_gain=2.0)
    back = production.values_from_params(production.params_from_values(changed, "preset"))
    for key, value in changed.items():
        np.testing.assert_allclose(back[key], value, rtol=1e-6)
    with pytest.raises(InputError, match="unknown control 'r_color'"):
        production.params_from_values({"r_color": [1, 1, 1]}, "preset")
    with pytest.raises(InputError, match="'specular_exponent'"):
        production.params_from_values({"specular_exponent": 0.0}, "preset")
