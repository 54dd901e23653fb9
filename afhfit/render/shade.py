"""The per-iteration part of rendering: shade the prepared fragments and sum them into images.

    image[l, pixel] = sum over fragments f in pixel of weight_f * E_l * L_r(f, l)
                      + background * (1 - alpha[pixel])

with L_r = shader.radiance(params, geometry) the outgoing radiance per unit irradiance and E_l the
light's RGB irradiance. Everything else was computed once by :func:`prepare_scene`. Over several
local devices the fragment axis is sharded (prepare_scene padded it with zero-weight fragments)
and the per-device partial images are summed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from .prepare import FRAGMENT_AXIS, PreparedScene


def shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels: int) -> jax.Array:
    """sum_f weight_f E_l L_r(f, l) per pixel: (n_pixels, L, 3)."""
    radiance = shader.radiance(params, geometry)  # (F, L, 3)
    contribution = radiance * (weight[:, None, None] * irradiance[None, :, :])
    return jax.ops.segment_sum(contribution, pixel, num_segments=n_pixels, indices_are_sorted=True)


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
            return jax.lax.psum(shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels), FRAGMENT_AXIS)

        summed = jax.shard_map(
            partial_sum, mesh=mesh, in_specs=(PartitionSpec(), shard, shard, shard, PartitionSpec()),
            out_specs=PartitionSpec(),
        )(params, prepared.pixel, prepared.weight, prepared.geometry, prepared.irradiance)
    else:
        summed = shaded_sum(shader, params, prepared.pixel, prepared.weight, prepared.geometry,
                            prepared.irradiance, n_pixels)
    images = jnp.transpose(summed, (1, 0, 2)).reshape(len(prepared.light_names), prepared.height, prepared.width, 3)
    if any(prepared.background):
        uncovered = (1.0 - prepared.alpha)[None, :, :, None]
        images = images + uncovered * jnp.asarray(prepared.background, jnp.float32)
    return images.astype(jnp.float32)
