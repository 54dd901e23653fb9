"""Shared test helpers: a small hand-built prepared scene, independent of the camera rays.

:func:`synthetic_prepared` fills an ``afhfit.render.PreparedScene`` with random but plausible
values: a disc of hair pixels with two fragments each, a spread of fibre inclinations, azimuths,
hair counts (in front and behind) and lit parts of the width per light. The renderer's own
``render_linear`` shades it.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from afhfit.render import PreparedScene
from afhfit.shading import geometry
from afhfit.shading.base import WIDTH_PARTS


def synthetic_prepared(size: int = 24, lights: int = 3, seed: int = 0, per_pixel: int = 2) -> PreparedScene:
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
    hairs_behind = np.stack([rng.exponential(10.0, count) for _ in range(lights)], 1)
    strand_random = np.repeat(rng.uniform(size=count)[:, None], lights, 1)
    theta_r = np.repeat(theta_r[:, None], lights, 1)
    # where fibres are in the way, some parts of the width still see the light (a shadow's edge)
    lit_across = np.where((hair_count == 0)[..., None], 1.0, rng.uniform(size=hair_count.shape + (WIDTH_PARTS,)) < 0.2)
    geom = geometry(*(jnp.asarray(a, jnp.float32) for a in (theta_i, theta_r, phi, hair_count, strand_random, hairs_behind, lit_across)))
    alpha = np.zeros(size * size, np.float32)
    np.add.at(alpha, pixel, weight)
    return PreparedScene(
        pixel=jnp.asarray(pixel),
        weight=jnp.asarray(weight, jnp.float32),
        geometry=geom,
        gathered=None,
        irradiance=jnp.full((lights, 3), 3.0, jnp.float32),
        alpha=jnp.asarray(alpha.reshape(size, size)),
        light_names=tuple(f"light{k}" for k in range(lights)),
        width=size,
        height=size,
        background=(0.0, 0.0, 0.0),
        stats_items=(),
    )
