"""The per-iteration part of rendering: shade the prepared fragments and sum them into images.

    image[l, pixel] = sum over fragments f in pixel of weight_f * E_l * L_r(f, l)
                      + background * (1 - alpha[pixel])

with L_r = shader.radiance(params, geometry) the outgoing radiance per unit irradiance and E_l the
light's RGB irradiance. Everything else was computed once by :func:`prepare_scene`. Over several
local devices the fragment axis is sharded (prepare_scene padded it with zero-weight fragments)
and the per-device partial images are summed.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from .prepare import FRAGMENT_AXIS, PreparedScene

CHUNK_PAIRS = 1 << 14  # (fragment, light) pairs shaded together


def shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels: int, sharded_over=None) -> jax.Array:
    """sum_f weight_f E_l L_r(f, l) per pixel, channels first as the shaders give it: (3, n_pixels, L).

    The fragments are shaded a chunk of about CHUNK_PAIRS (fragment, light) pairs at a time, in a
    scan whose body reverse mode recomputes rather than stores: a chunk's intermediates stay in
    the cache, where shading all fragments at once streams every one of them through memory.
    Chunks are sliced in place (no copy of the fragments); the remainder after the last whole
    chunk is shaded after the scan. The shader's per-evaluation table is computed once, outside.
    ``sharded_over``: the mesh axis the fragments are split over, inside shard_map (each
    device's sum differs).
    """
    count, lights = pixel.shape[0], irradiance.shape[0]
    size = max(min(CHUNK_PAIRS // lights, count), 1)  # fragments per chunk
    table = shader.multiple_scattering_table(params)
    emission = irradiance.T[:, None, :]  # (3, 1, L)

    @functools.partial(jax.checkpoint, static_argnums=(2,))
    def add_chunk(image, start, size):
        chunk = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, size), (pixel, weight, geometry))
        pixels, weights, chunk_geometry = chunk
        radiance = shader.radiance(params, chunk_geometry, table)  # (3, size, L)
        contribution = radiance * (weights[:, None] * emission)
        return image.at[:, pixels].add(contribution, indices_are_sorted=True)

    image = jnp.zeros((3, n_pixels, lights), jnp.float32)
    if sharded_over is not None:
        image = jax.lax.pcast(image, sharded_over, to="varying")
    whole = count // size
    starts = jnp.arange(whole, dtype=jnp.int32) * size
    image = jax.lax.scan(lambda image, start: (add_chunk(image, start, size), None), image, starts)[0]
    if count > whole * size:
        image = add_chunk(image, whole * size, count - whole * size)
    return image


def render_linear(shader, params, prepared: PreparedScene) -> jax.Array:
    """Linear RGB images (L, H, W, 3) float32 of the prepared lights; differentiable in ``params``.

    ``prepared`` comes from :func:`prepare_scene`, whose fragment axis is a multiple of the local
    device count (shard_map splits it evenly).
    """
    n_pixels = prepared.width * prepared.height
    devices = jax.local_devices()
    if len(devices) > 1:
        mesh = Mesh(devices, (FRAGMENT_AXIS,))
        shard = PartitionSpec(FRAGMENT_AXIS)

        def partial_sum(params, pixel, weight, geometry, irradiance):
            partial = shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels, FRAGMENT_AXIS)
            return jax.lax.psum(partial, FRAGMENT_AXIS)

        summed = jax.shard_map(
            partial_sum, mesh=mesh, in_specs=(PartitionSpec(), shard, shard, shard, PartitionSpec()),
            out_specs=PartitionSpec(),
        )(params, prepared.pixel, prepared.weight, prepared.geometry, prepared.irradiance)
    else:
        summed = shaded_sum(shader, params, prepared.pixel, prepared.weight, prepared.geometry,
                            prepared.irradiance, n_pixels)
    images = jnp.transpose(summed, (2, 1, 0)).reshape(len(prepared.light_names), prepared.height, prepared.width, 3)
    if any(prepared.background):
        uncovered = (1.0 - prepared.alpha)[None, :, :, None]
        images = images + uncovered * jnp.asarray(prepared.background, jnp.float32)
    return images.astype(jnp.float32)
