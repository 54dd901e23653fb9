"""Shared test helpers: a small hand-built prepared scene, independent of the rasteriser.

A :class:`SyntheticPrepared` has the fields of ``afhfit.render.PreparedScene`` (light_names,
width, height, pixel, weight, geometry, irradiance, alpha) filled with random but plausible
values: a disc of hair pixels with two fragments each, a spread of fibre inclinations, azimuths
and hair counts per light. ``synthetic_render_linear`` shades and composites it the way the
renderer does, image = sum over fragments of weight x radiance x irradiance.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from afhfit.shading import geometry


class SyntheticPrepared(eqx.Module):
    light_names: tuple[str, ...] = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    pixel: jnp.ndarray
    weight: jnp.ndarray
    geometry: object
    irradiance: jnp.ndarray
    alpha: jnp.ndarray


def synthetic_prepared(size: int = 24, lights: int = 3, seed: int = 0, per_pixel: int = 2) -> SyntheticPrepared:
    """A disc of hair (radius 0.4 x size) in a size x size image, lit by ``lights`` lights."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:size, 0:size]
    inside = (rows - size / 2 + 0.5) ** 2 + (cols - size / 2 + 0.5) ** 2 < (0.4 * size) ** 2
    hair_pixels = np.flatnonzero(inside)
    pixel = np.repeat(hair_pixels, per_pixel).astype(np.int32)
    weight = rng.uniform(0.5, 1.0, pixel.size) / per_pixel
    count = pixel.size
    theta_r = rng.uniform(-0.9, 0.9, count)
    theta_i = np.stack([np.clip(theta_r * 0.3 + rng.uniform(-1.2, 1.2, count), -1.5, 1.5) for _ in range(lights)], 1)
    phi = np.stack([rng.uniform(-np.pi, np.pi, count) for _ in range(lights)], 1)
    hair_count = np.stack([np.where(rng.uniform(size=count) < 0.3, 0.0, rng.exponential(3.0, count)) for _ in range(lights)], 1)
    strand_random = np.repeat(rng.uniform(size=count)[:, None], lights, 1)
    theta_r = np.repeat(theta_r[:, None], lights, 1)
    geom = geometry(*(jnp.asarray(a, jnp.float32) for a in (theta_i, theta_r, phi, hair_count, strand_random)))
    alpha = np.zeros(size * size, np.float32)
    np.add.at(alpha, pixel, weight)
    return SyntheticPrepared(
        light_names=tuple(f"light{k}" for k in range(lights)),
        width=size,
        height=size,
        pixel=jnp.asarray(pixel),
        weight=jnp.asarray(weight, jnp.float32),
        geometry=geom,
        irradiance=jnp.full((lights, 3), 3.0, jnp.float32),
        alpha=jnp.asarray(alpha.reshape(size, size)),
    )


def synthetic_render_linear(shader, params, prepared) -> jnp.ndarray:
    """(L, H, W, 3): sum over fragments of weight x radiance(fragment, light) x irradiance."""
    radiance = shader.radiance(params, prepared.geometry)  # (F, L, 3)
    shaded = prepared.weight[:, None, None] * radiance * prepared.irradiance[None]
    pixels = prepared.height * prepared.width
    images = jax.vmap(lambda s: jax.ops.segment_sum(s, prepared.pixel, num_segments=pixels), in_axes=1)(shaded)
    return images.reshape(len(prepared.light_names), prepared.height, prepared.width, 3)
