"""The per-iteration part of rendering: shade the prepared fragments and sum them into images.

    image[l, pixel] = sum over fragments f in pixel of weight_f * E_l * L_r(f, l)
                      + background * (1 - alpha[pixel])

with L_r = shader.radiance(params, geometry) the outgoing radiance per unit irradiance and E_l the
light's RGB irradiance. Everything else was computed once by :func:`prepare_scene`. Over several
local devices the fragment axis is sharded (prepare_scene padded it with zero-weight fragments)
and the per-device partial images are summed.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from .prepare import FRAGMENT_AXIS, PreparedScene

CHUNK_PAIRS = 1 << 15  # (fragment, light) pairs shaded together (a power of two: fragment counts are padded to one)


def shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels: int, sharded_over=None) -> jax.Array:
    """sum_f weight_f E_l L_r(f, l) per pixel, channels first as the shaders give it: (3, n_pixels, L).

    The fragments are shaded a chunk of about CHUNK_PAIRS (fragment, light) pairs at a time, in a
    scan whose body reverse mode recomputes rather than stores: a chunk's intermediates stay in
    the cache, where shading all fragments at once streams every one of them through memory.
    The shader's per-evaluation table is computed once, outside the scan. ``sharded_over``: the
    mesh axis the fragments are split over, inside shard_map (each device's sum differs).
    """
    lights = irradiance.shape[0]
    target = max(CHUNK_PAIRS // lights, 1)
    size = math.gcd(pixel.shape[0], target)  # fragments per chunk
    if size < target // 16:  # a fragment count that is no padded size class: in one go
        size = pixel.shape[0]
    table = shader.multiple_scattering_table(params)
    emission = irradiance.T[:, None, :]  # (3, 1, L)

    def add_chunk(image, chunk):
        pixel, weight, geometry = chunk
        radiance = shader.radiance(params, geometry, table)  # (3, size, L)
        contribution = radiance * (weight[:, None] * emission)
        return image.at[:, pixel].add(contribution, indices_are_sorted=True), None

    chunks = jax.tree.map(lambda a: a.reshape((-1, size) + a.shape[1:]), (pixel, weight, geometry))
    image = jnp.zeros((3, n_pixels, lights), jnp.float32)
    if sharded_over is not None:
        image = jax.lax.pcast(image, sharded_over, to="varying")
    return jax.lax.scan(jax.checkpoint(add_chunk), image, chunks)[0]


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
