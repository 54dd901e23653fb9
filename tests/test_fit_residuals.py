"""The fit's residuals on a column of pixel blocks agree with the same residuals on the whole image."""

import jax
import jax.numpy as jnp
import numpy as np

import afhfit.render as rendering
from afhfit.fit.jacobian import fragment_chunks
from afhfit.fit.params import parametrisation
from afhfit.fit.residuals import (
    BlockColumn,
    Residuals,
    pyramid_level,
    residual_data,
    residual_functions,
    residual_space,
    sample_blocks,
)
from afhfit.shading import afc, shader_for

from helpers import synthetic_prepared

LEVELS, BLOCK = 3, 4


def test_block_column_holds_the_blocks_top_to_bottom():
    image = np.arange(2 * 12 * 8 * 1).reshape(2, 12, 8, 1)
    selection = np.zeros((12, 8), bool)
    selection[4:8, 0:4] = selection[0:4, 4:8] = True  # blocks (1, 0) and (0, 1)
    column = BlockColumn.of(selection, BLOCK)
    stacked = column.images(image)
    assert stacked.shape == (2, 8, 4, 1)
    np.testing.assert_array_equal(stacked[:, :4], image[:, 0:4, 4:8])  # block 1 of the raster order first
    np.testing.assert_array_equal(stacked[:, 4:], image[:, 4:8, 0:4])


def test_residuals_on_the_block_column_match_the_whole_image():
    """Residuals and J^T J, J^T r (which do not depend on the order of the residuals) against the
    whole image restricted to the same blocks, as the fit computed them before the column."""
    prepared = synthetic_prepared(size=32, lights=2)
    start = afc.params_from_values({}, "test")
    truth = afc.params_from_values({"r_shift": -8.0, "tt_intensity": 0.9, "back_intensity": 1.4}, "test")
    shader = shader_for("afc", start, frozenset({"r_shift", "tt_intensity", "back_intensity"}))
    references = np.asarray(rendering.render_linear(shader, truth, prepared))
    mask = np.repeat((np.asarray(prepared.alpha) > 0.5)[None], 2, 0)
    selection = sample_blocks(mask, BLOCK, 160, seed=1)
    assert 0 < selection.sum() < mask[0].sum()

    on_column = residual_data(prepared, references, mask, LEVELS, 0.01, BlockColumn.of(selection, BLOCK))
    space = residual_space(references, mask, 0.01)
    whole = Residuals(prepared, fragment_chunks(prepared),
                      tuple(pyramid_level(references, mask & selection[None], 2**k, space) for k in reversed(range(LEVELS))),
                      space)
    assert on_column.prepared.height * on_column.prepared.width == selection.sum()

    par = parametrisation(start, frozenset({"r_shift", "tt_intensity", "back_intensity"}), shader)
    functions = residual_functions(shader, par)
    y = jnp.asarray(par.coordinates(start))
    weights = jnp.ones(LEVELS)
    r_column, j_column = jax.jit(functions.with_jacobian)(y, (on_column, weights))
    r_whole, j_whole = jax.jit(functions.with_jacobian)(y, (whole, weights))
    assert r_column.shape == r_whole.shape
    np.testing.assert_allclose(np.sort(r_column), np.sort(r_whole), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(j_column.T @ j_column, j_whole.T @ j_whole, rtol=1e-4)
    np.testing.assert_allclose(j_column.T @ r_column, j_whole.T @ r_whole, rtol=1e-4, atol=1e-4)


def test_a_gauss_newton_step_recovers_a_small_shift_and_splits_over_the_lights():
    """What benchmarks/bench_fit_bias.py relies on: from the start, dy = -J^+ r finds the controls
    that rendered the references (to first order), and the residuals against references that
    differ from the start's render in one light only, on the first references' scale (``space``),
    are that light's share: the shifts of the lights' pieces add up to the whole's."""
    prepared = synthetic_prepared(size=32, lights=2)
    free = frozenset({"r_width", "tt_intensity"})
    start = afc.params_from_values({}, "test")  # r_width 5 deg, tt_intensity 0.6
    truth = afc.params_from_values({"r_width": 5.2, "tt_intensity": 0.62}, "test")
    shader = shader_for("afc", start, free)
    references = np.asarray(rendering.render_linear(shader, truth, prepared))
    own = np.asarray(rendering.render_linear(shader, start, prepared))
    mask = np.repeat((np.asarray(prepared.alpha) > 0.5)[None], 2, 0)
    par = parametrisation(start, free, shader)
    functions = residual_functions(shader, par)
    y, weights = jnp.asarray(par.coordinates(start)), jnp.ones(LEVELS)
    whole = residual_data(prepared, references, mask, LEVELS, 0.01)
    residual, jacobian = functions.with_jacobian(y, (whole, weights))
    to_y = -np.linalg.pinv(np.asarray(jacobian, np.float64))
    step = to_y @ np.asarray(residual, np.float64)
    found = np.asarray(par.preset_values(y + step))
    expected = np.asarray(par.preset_values(jnp.asarray(par.coordinates(truth))))
    moved = expected - np.asarray(par.preset_values(y))
    np.testing.assert_allclose(found - expected, 0.0, atol=0.05 * np.abs(moved).max())

    pieces = []
    for k in range(2):
        reference = own.copy()
        reference[k] = references[k]
        data = residual_data(prepared, reference, mask, LEVELS, 0.01, space=whole.space)
        pieces.append(to_y @ np.asarray(functions.plain(y, (data, weights)), np.float64))
    assert np.all(np.abs(pieces[0]) > 1e-3 * np.abs(step)) or np.all(np.abs(pieces[1]) > 1e-3 * np.abs(step))
    np.testing.assert_allclose(pieces[0] + pieces[1], step, rtol=1e-4, atol=1e-6)
    own_space = residual_data(prepared, reference, mask, LEVELS, 0.01)  # the last piece on its own scale: not additive
    assert not np.allclose(own_space.space.mean, whole.space.mean, rtol=1e-4)


def test_the_chunked_image_jacobian_is_the_whole_renders():
    """fit/jacobian.image_jacobian (many small chunks, the Dual Scattering table expanded about y
    once) against jax.jacfwd of the whole render, for both shaders with a table, on fragments
    whose blockers cross them (the table's turned spread then reaches the images)."""
    import dataclasses

    from afhfit.fit.jacobian import image_jacobian
    from afhfit.io.presets import default_preset

    prepared = synthetic_prepared(size=16, lights=2)
    crossing = np.random.default_rng(3).uniform(size=prepared.geometry.hair_count.shape)
    prepared = dataclasses.replace(prepared, geometry=dataclasses.replace(
        prepared.geometry, inclination_per_turn2=jnp.asarray(crossing, jnp.float32)))
    for kind, free in (("research", {"ior", "absorption", "longitudinal_roughness", "azimuthal_roughness"}),
                       ("afc", {"tt_azimuthal_width", "forward_intensity", "back_width", "r_shift"})):
        start = default_preset(kind).params
        shader = shader_for(kind, start)
        par = parametrisation(start, frozenset(free), shader)
        y = jnp.asarray(par.coordinates(start))
        whole = jax.jacfwd(lambda y: rendering.render_linear(shader, par.params(y), prepared))(y)
        chunks = fragment_chunks(prepared, chunk=32)
        assert len(chunks) == 1 and chunks[0].offset.shape[0] >= 8
        chunked = jax.jit(lambda y: image_jacobian(shader, par, y, chunks))(y)
        expected = np.asarray(whole).reshape(chunked.shape)
        scale = np.abs(expected).max(axis=(0, 1, 2))  # per coordinate
        assert np.all(scale > 0)
        np.testing.assert_allclose(np.asarray(chunked) / scale, expected / scale, atol=2e-5, err_msg=kind)
