"""What the fit minimises: masked log-radiance differences over an image pyramid of the train lights.

Space. A residual is, per masked pixel and channel,

    r = log(eps + render) - log(eps + reference),

which for small differences is (render - reference) / (eps + reference): a *relative* error where
the reference is brighter than eps and an absolute one below it. A primary highlight ten times
brighter than the hair's body then weighs like the body instead of a hundred times more (as it
would in linear least squares), so the fit matches the colour and the shape of the dim
multiple-scattering body as well as the highlights; eps keeps near-black pixels, where a path
traced or photographed reference is mostly noise, from dominating. eps is
``[fit] epsilon`` times the mean masked reference value of the train lights.

Mask. Only pixels that are hair in both images count: the reference's alpha >= 0.5 (or, for a
reference without alpha, luminance above ``[fit] mask_threshold`` times its 99th percentile, in
any train light) and the rendered coverage >= 0.5. A pixel where only one image has hair says
something about the groom, not about the shading.

Pyramid. Level k compares render and reference box-downsampled by 2^k (in linear radiance, then
the log). Coarse levels see local averages, which agree even where the rendered groom is only
similar to the photographed one (other strands in other pixels, the same look), and they have a
wider basin of attraction; fine levels add the detail. The fit runs in stages from the coarsest
level alone to all levels together (solve.py); every level is in one residual vector with a
runtime weight per level, so the whole schedule is compiled once. Each level's residuals are
divided by the square root of their count, so its share of the loss 0.5 |r|^2 is half its mean
squared log error, whatever its resolution.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import render as rendering

REC709_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
COVERED = 0.5  # a pixel is hair when at least this much of it is covered


def box_downsample(images, factor: int):
    """Mean over factor x factor blocks of (..., H, W, C) images (rows and columns beyond the
    last whole block dropped). Works on numpy and traced arrays alike."""
    if factor == 1:
        return images
    *lead, height, width, channels = images.shape
    h, w = height // factor, width // factor
    blocks = images[..., : h * factor, : w * factor, :].reshape(*lead, h, factor, w, factor, channels)
    return blocks.mean(axis=(-4, -2))


def reference_coverage(references: np.ndarray, alphas: list, threshold: float) -> np.ndarray:
    """(L, H, W) coverage of the reference images: their alpha, or where they have none, the
    union over those lights of luminance > threshold x that image's 99th percentile."""
    luminance = references @ REC709_LUMINANCE
    without_alpha = [k for k, a in enumerate(alphas) if a is None]
    union = np.zeros(references.shape[1:3], bool)
    for k in without_alpha:
        level = threshold * np.percentile(luminance[k], 99.0)
        union |= luminance[k] > max(level, 0.0)
    return np.stack([union.astype(np.float32) if a is None else np.asarray(a, np.float32) for a in alphas])


def hair_mask(coverage_reference: np.ndarray, coverage_render: np.ndarray) -> np.ndarray:
    """(L, H, W) bool: hair in the reference and in the render."""
    return (coverage_reference >= COVERED) & (np.asarray(coverage_render)[None] >= COVERED)


def log_epsilon(references: np.ndarray, mask: np.ndarray, epsilon: float) -> float:
    """eps of the residual space: ``epsilon`` times the mean masked reference value."""
    values = references[mask]
    mean = float(values.mean()) if values.size else 0.0
    return epsilon * mean if mean > 0 else epsilon


class Level(eqx.Module):
    """One pyramid level: which entries of the downsampled (L, h, w, 3) render are compared, and
    the log reference there."""

    factor: int = eqx.field(static=True)
    index: jnp.ndarray  # int32 (N,), flat indices into the downsampled render
    log_reference: jnp.ndarray  # (N,), log(eps + downsampled reference)


class Residuals(eqx.Module):
    """The data of the residuals: what the solver's ``args`` hold (arrays only, nothing traced twice)."""

    prepared: object  # afhfit.render.PreparedScene of the train lights
    levels: tuple[Level, ...]
    eps: jnp.ndarray


def pyramid_level(references: np.ndarray, mask: np.ndarray, factor: int, eps: float) -> Level:
    """Level ``factor``: coarse pixels whose blocks are mostly (>= half) masked."""
    coarse = box_downsample(references, factor)
    coarse_mask = box_downsample(mask[..., None].astype(np.float32), factor)[..., 0] >= 0.5
    channels_mask = np.broadcast_to(coarse_mask[..., None], coarse.shape)
    index = np.flatnonzero(channels_mask).astype(np.int32)
    log_reference = np.log(eps + coarse.reshape(-1)[index]).astype(np.float32)
    return Level(factor, jnp.asarray(index), jnp.asarray(log_reference))


def residual_data(prepared, references: np.ndarray, mask: np.ndarray, levels: int, epsilon: float) -> Residuals:
    """Everything the residuals need, computed once per scene: levels 1, 2, 4, ... 2^(levels-1),
    coarsest first. ``references`` (L, H, W, 3) and ``mask`` (L, H, W) are the train lights'."""
    eps = log_epsilon(references, mask, epsilon)
    factors = [2**k for k in reversed(range(levels))]
    built = tuple(pyramid_level(references, mask, f, eps) for f in factors)
    return Residuals(prepared, built, jnp.asarray(eps, jnp.float32))


def level_residuals(images, level: Level, eps):
    """(log(eps + render) - log(eps + reference)) / sqrt(N) at one level's compared entries."""
    values = box_downsample(images, level.factor).reshape(-1)[level.index]
    count = max(int(level.index.shape[0]), 1)
    return (jnp.log(eps + values) - level.log_reference) / np.sqrt(count)


def pyramid_residuals(images, data: Residuals, weights):
    """All levels' residuals in one vector, level k's times weights[k] (0 leaves it out)."""
    parts = [weights[k] * level_residuals(images, level, data.eps) for k, level in enumerate(data.levels)]
    return jnp.concatenate(parts)


def stage_weights(levels: int) -> list[np.ndarray]:
    """The coarse-to-fine schedule: stage s weighs levels 0..s (coarsest first) equally."""
    return [np.asarray([1.0 if k <= s else 0.0 for k in range(levels)], np.float32) for s in range(levels)]


def residual_function(shader, parametrisation):
    """r(y, (data, weights)): the residual vector at unconstrained parameters y."""

    def residuals(y, args):
        data, weights = args
        images = rendering.render_linear(shader, parametrisation.params(y), data.prepared)
        return pyramid_residuals(images, data, weights)

    return residuals


def brightness_ratio(images: np.ndarray, references: np.ndarray, mask: np.ndarray) -> float:
    """sum(reference) / sum(render) over the mask: the factor by which every brightness control
    is scaled for the initial guess (the image is linear in that common factor)."""
    rendered = float(np.asarray(images)[mask].sum())
    wanted = float(references[mask].sum())
    return wanted / rendered if rendered > 0 and wanted > 0 else 1.0


def relative_rmse(render: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> float:
    """sqrt(sum |render - reference|^2 / sum |reference|^2) over the masked pixels, linear RGB."""
    difference = np.asarray(render, np.float64)[mask] - np.asarray(reference, np.float64)[mask]
    norm = float(np.sum(np.asarray(reference, np.float64)[mask] ** 2))
    return float(np.sqrt(np.sum(difference**2) / norm)) if norm > 0 else float(np.sqrt(np.sum(difference**2)))
