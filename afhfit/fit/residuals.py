"""What the fit minimises: masked square-root radiance differences over an image pyramid of the
train lights.

Space. A residual is, per masked pixel and channel,

    r = 2 (sqrt(eps + render) - sqrt(eps + reference)) / sqrt(m),

m the mean masked reference value, which for small differences is
(render - reference) / sqrt(m (eps + reference)): the error relative to the geometric mean of
the pixel's brightness and the hair's. A primary highlight a hundred times brighter than the
hair's body weighs ten times more than the body, not ten thousand times (linear least squares),
so the fit matches the colour and the shape of the dim multiple-scattering body as well as the
highlights. The square root is nearly the display encoding (sRGB is about x^(1/2.2)) in which
report.py computes PSNR and SSIM, so the fit minimises roughly what a viewer compares; a log
space (relative errors everywhere) would make overshoots cheap, costing only their logarithm.
On the user-study references the two gave the same heldout error. eps (``[fit] epsilon`` times
m, 0.01) keeps the slope finite at black pixels, where a path-traced or photographed reference is
mostly noise.

Mask. Only pixels that are hair in both images count: the reference's matte or alpha >= 0.5
(or, for a reference with neither, luminance above ``[fit] mask_threshold`` times its 99th
percentile, in any train light) and the rendered coverage >= 0.5. A pixel where only one image
has hair says something about the groom, not about the shading.

Clipped highlights. A photograph's clipped pixel says only "at least this bright": the camera
recorded at most what was there. Its entries, and those of every coarse block holding one, are
lower bounds, compared one-sidedly: r = min(r, 0), zero wherever the render is at least as bright
(and no slope there). Leaving them out instead would bias the fit toward dim highlights, as the
brightest pixels of every highlight would be the ones missing.

Photographs. The render is compared as the camera records it, gain * render + (1 - coverage) *
background (data.photographed): an affine map with fixed coefficients (the coverage does not
depend on the shading controls), applied to each compared entry before the encoding.

Pixels. The fit compares a fixed random set of whole blocks (2^(levels-1) pixels square, mostly
hair), about ``[fit] pixels`` pixels per light, and renders only the fragments inside them, on a
film made of those blocks (BlockColumn): the cost of an iteration then hardly grows with the
image size, and a few thousand pixels per light determine a few dozen controls many times over.
The report scores every hair pixel.

Pyramid. Level k compares render and reference box-downsampled by 2^k (in linear radiance, then
encoded). Coarse levels see local averages, which agree even where the rendered groom is only
similar to the photographed one (other strands in other pixels, the same look), and they have a
wider basin of attraction; fine levels add the detail. The fit runs in stages from the coarsest
level alone to all levels together (solve.py); every level is in one residual vector with a
runtime weight per level, so the whole schedule is compiled once. Level k's residuals are
scaled by sqrt(N_finest / N_k), N the number of compared entries, so every level weighs as much
as the finest: the loss 0.5 |r|^2 is half the sum of squared residuals over the finest level's
entries, per level. (A sum, not a mean: Optimistix's Levenberg-Marquardt starts with a damping
of 1 in these units, which is then small beside J^T J except along the directions the images
hardly see, where it acts as a mild prior toward the start.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import render as rendering
from ..io.images import REC709_LUMINANCE
from .jacobian import FragmentChunks, fragment_chunks, image_jacobian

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


def coarse_mask(mask: np.ndarray, factor: int, clipped: np.ndarray | None = None) -> np.ndarray:
    """(..., H, W) -> (..., H/factor, W/factor) bool: blocks at least half masked and, where
    ``clipped`` is given, holding no clipped pixel (a block mean over a clipped highlight is only a
    lower bound: the report does not score it)."""
    blocks = box_downsample(np.asarray(mask, np.float32)[..., None], factor)[..., 0] >= 0.5
    if clipped is None:
        return blocks
    return blocks & ~touched_blocks(clipped, factor)


def touched_blocks(pixels: np.ndarray, factor: int) -> np.ndarray:
    """(..., H, W) -> (..., H/factor, W/factor) bool: blocks holding at least one of ``pixels``."""
    return box_downsample(np.asarray(pixels, np.float32)[..., None], factor)[..., 0] > 0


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


class Space(eqx.Module):
    """The residual space (module docstring): eps and the mean masked reference value m."""

    eps: jnp.ndarray
    mean: jnp.ndarray


def residual_space(references: np.ndarray, mask: np.ndarray, epsilon: float) -> Space:
    values = references[mask]
    mean = float(values.mean()) if values.size else 0.0
    mean = mean if mean > 0 else 1.0
    return Space(jnp.asarray(epsilon * mean, jnp.float32), jnp.asarray(mean, jnp.float32))


def encode(x, space: Space):
    """2 sqrt((eps + x) / m): residuals are differences of encoded values."""
    return 2.0 * jnp.sqrt((space.eps + x) / space.mean)


def encode_slope(x, space: Space):
    """d encode / dx = 1 / sqrt(m (eps + x))."""
    return jax.lax.rsqrt(space.mean * (space.eps + x))


class Level(eqx.Module):
    """One pyramid level: which entries of the downsampled (L, h, w, 3) render are compared, the
    encoded reference there, the photograph's affine map of the render there (data.photographed:
    compared = gain * render + offset; 1 and 0 for references over black) and which entries hold
    a clipped pixel (module docstring)."""

    factor: int = eqx.field(static=True)
    index: jnp.ndarray  # int32 (N,), flat indices into the downsampled render
    target: jnp.ndarray  # (N,), the downsampled reference there, encoded
    gain: jnp.ndarray  # (N,), the camera's gain of each entry's channel
    offset: jnp.ndarray  # (N,), the downsampled (1 - coverage) * background there
    lower_bound: jnp.ndarray  # bool (N,), the target is a lower bound (clipped highlights)


class Residuals(eqx.Module):
    """The data of the residuals: what the solver's ``args`` hold (arrays only, nothing traced twice)."""

    prepared: object  # afhfit.render.PreparedScene of the train lights
    chunks: tuple[FragmentChunks, ...]  # the same fragments (and gathered fibres) in chunks, for the Jacobian (jacobian.py)
    levels: tuple[Level, ...]
    space: Space


def sample_blocks(mask: np.ndarray, block: int, pixels: int, seed: int) -> np.ndarray:
    """(H, W) bool: the pixels of a fixed random set of block x block blocks, each mostly hair
    (in some light), about ``pixels`` pixels in all; every such block if ``pixels`` is 0 or
    they hold fewer. Whole blocks, so that every pyramid level is exact inside the set."""
    height, width = mask.shape[1:]
    hair = box_downsample(mask.any(axis=0)[None, ..., None].astype(np.float32), block)[0, ..., 0] >= 0.5
    candidates = np.flatnonzero(hair)
    wanted = max(pixels // (block * block), 1)
    if pixels and candidates.size > wanted:
        candidates = np.sort(np.random.default_rng(seed).choice(candidates, wanted, replace=False))
    chosen = np.zeros(hair.size, bool)
    chosen[candidates] = True
    selection = np.zeros((height, width), bool)
    blocks = np.repeat(np.repeat(chosen.reshape(hair.shape), block, 0), block, 1)
    selection[: blocks.shape[0], : blocks.shape[1]] = blocks
    return selection


@dataclass(frozen=True)
class BlockColumn:
    """The fit's pixel blocks (sample_blocks) stacked into a film one block wide: (K B) x B pixels
    for K blocks of B x B.

    Box-downsampling that film by a factor dividing B downsamples within each block, exactly as on
    the whole image (the blocks are aligned to the coarsest level), and its size is that of the
    compared pixels, not of the image: the residuals and their Jacobian (L, pixels, 3, n) then cost
    what the blocks cost. (On the whole film, the dense image Jacobian took four fifths of an LM
    iteration at 512 x 512.)
    """

    blocks: np.ndarray  # (K,) flat indices of the chosen blocks in the image's grid of blocks
    block: int  # B
    grid: tuple[int, int]  # blocks down and across the image

    @classmethod
    def of(cls, selection: np.ndarray, block: int) -> "BlockColumn":
        """The blocks of ``selection`` (H, W), which is made of whole blocks."""
        down, across = selection.shape[0] // block, selection.shape[1] // block
        chosen = selection[: down * block, : across * block].reshape(down, block, across, block)[:, 0, :, 0]
        return cls(np.flatnonzero(chosen), block, (down, across))

    def images(self, images: np.ndarray) -> np.ndarray:
        """(..., H, W, C) -> (..., K B, B, C): the blocks, top to bottom."""
        (down, across), b = self.grid, self.block
        *lead, _, _, channels = images.shape
        tiles = images[..., : down * b, : across * b, :].reshape(*lead, down, b, across, b, channels)
        tiles = np.moveaxis(tiles, -4, -3).reshape(*lead, down * across, b, b, channels)[..., self.blocks, :, :, :]
        return tiles.reshape(*lead, self.blocks.size * b, b, channels)

    def planes(self, planes: np.ndarray) -> np.ndarray:
        """(..., H, W) -> (..., K B, B): :meth:`images` of single-channel arrays (masks, alpha)."""
        return self.images(planes[..., None])[..., 0]

    def scene(self, prepared):
        """``prepared`` on the column: only the fragments in the blocks (and the fibres they
        gather from), their pixels renumbered (and sorted again, as the renderer expects)."""
        (down, across), b = self.grid, self.block
        slot = np.full(down * across, -1)
        slot[self.blocks] = np.arange(self.blocks.size)

        def on_column(pixel):
            """(the kept rows, in their new pixel order; their new pixels)."""
            row, col = np.divmod(np.asarray(pixel), prepared.width)
            inside = (row < down * b) & (col < across * b)  # rows and columns beyond the last whole block: none
            stacked = np.where(inside, slot[np.where(inside, (row // b) * across + col // b, 0)], -1)
            pixel = (stacked * b + row % b) * b + col % b
            keep = np.flatnonzero(stacked >= 0)
            keep = keep[np.argsort(pixel[keep], kind="stable")]
            return keep, jnp.asarray(pixel[keep].astype(np.int32))

        kept = lambda tree, keep: jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[keep]), tree)  # noqa: E731
        keep, pixel = on_column(prepared.pixel)
        gathered = prepared.gathered
        if gathered is not None:
            rows, rows_pixel = on_column(gathered.pixel)
            gathered = dataclasses.replace(kept(gathered, rows), pixel=rows_pixel)
        alpha = self.planes(np.asarray(prepared.alpha))
        return dataclasses.replace(prepared, pixel=pixel, weight=kept(prepared.weight, keep), geometry=kept(prepared.geometry, keep),
                                   gathered=gathered, alpha=jnp.asarray(alpha), width=b, height=self.blocks.size * b)


def pyramid_level(references: np.ndarray, mask: np.ndarray, factor: int, space: Space,
                  gain: np.ndarray | None = None, offset: np.ndarray | None = None,
                  clipped: np.ndarray | None = None) -> Level:
    """Level ``factor``: coarse pixels whose blocks are mostly (>= half) hair, ``mask`` or
    ``clipped`` (L, H, W: hair pixels the camera clipped); entries of blocks holding a clipped
    pixel are lower bounds. ``gain`` (3,) and ``offset`` (L, H, W, 3) map the render as the camera
    records it (default 1 and 0)."""
    gain = np.ones(3, np.float32) if gain is None else gain
    offset = np.zeros(references.shape, np.float32) if offset is None else offset
    clipped = np.zeros(mask.shape, bool) if clipped is None else clipped
    coarse = box_downsample(references, factor)
    channels = coarse.shape
    index = np.flatnonzero(np.broadcast_to(coarse_mask(mask | clipped, factor)[..., None], channels)).astype(np.int32)
    lower_bound = np.broadcast_to(touched_blocks(clipped, factor)[..., None], channels).reshape(-1)[index]
    target = encode(jnp.asarray(coarse.reshape(-1)[index]), space)
    entry_gain = np.asarray(gain, np.float32)[index % 3]
    entry_offset = box_downsample(np.asarray(offset, np.float32), factor).reshape(-1)[index]
    return Level(factor, jnp.asarray(index), target, jnp.asarray(entry_gain), jnp.asarray(entry_offset),
                 jnp.asarray(lower_bound))


def residual_data(prepared, references: np.ndarray, mask: np.ndarray, levels: int, epsilon: float,
                  column: BlockColumn | None = None, *, gain: np.ndarray | None = None,
                  offset: np.ndarray | None = None, clipped: np.ndarray | None = None,
                  space: Space | None = None) -> Residuals:
    """Everything the residuals need, computed once per scene: levels 1, 2, 4, ... 2^(levels-1),
    coarsest first. ``references`` (L, H, W, 3) and ``mask`` (L, H, W) are the train lights';
    ``column`` (sample_blocks' blocks) restricts the compared pixels, and the rendered
    fragments, to a set of blocks, rendered as a column of them. A photograph's ``gain`` (3,),
    ``offset`` (L, H, W, 3) and clipped hair pixels ``clipped`` (L, H, W): data.photographed
    (default: hair over black, nothing clipped). ``space``: that of other references (default:
    these ones'), so that residuals against both are on one scale."""
    space = residual_space(references, mask, epsilon) if space is None else space
    if column is not None:
        prepared = column.scene(prepared)
        references, mask = column.images(references), column.planes(mask)
        offset = None if offset is None else column.images(offset)
        clipped = None if clipped is None else column.planes(clipped)
    factors = [2**k for k in reversed(range(levels))]
    built = tuple(pyramid_level(references, mask, f, space, gain, offset, clipped) for f in factors)
    return Residuals(prepared, fragment_chunks(prepared), built, space)


def level_values(images, level: Level):
    """The compared entries of one level: images box-downsampled, then gathered. ``images`` is
    (L, H, W, C) with C = 3 (images) or 3 n (their Jacobian, channel-major)."""
    down = box_downsample(images, level.factor)
    per_entry = down.shape[-1] // 3
    return down.reshape(-1, per_entry)[level.index]


def level_scale(data: Residuals, k: int) -> float:
    """sqrt(N_finest / N_k): each level weighs as much as the finest, whatever its resolution."""
    return float(np.sqrt(data.levels[-1].index.shape[0] / max(data.levels[k].index.shape[0], 1)))


def level_differences(images, data: Residuals, k: int):
    """Level k's compared values, gain * render + offset, and encode(them) - encode(reference),
    one-sided where the reference is a lower bound (module docstring)."""
    level = data.levels[k]
    values = level.gain * level_values(images, level)[:, 0] + level.offset
    difference = encode(values, data.space) - level.target
    return values, jnp.where(level.lower_bound, jnp.minimum(difference, 0.0), difference)


def pyramid_residuals(images, data: Residuals, weights):
    """All levels' residuals in one vector: level k's level_differences times level_scale and
    weights[k] (0 leaves it out)."""
    return jnp.concatenate([(weights[k] * level_scale(data, k)) * level_differences(images, data, k)[1]
                            for k in range(len(data.levels))])


def pyramid_jacobian(images, image_jacobian, data: Residuals, weights):
    """d(pyramid_residuals)/dy from the image Jacobian (L, H*W, 3, n): box-downsampling, the
    gather and the camera's map are linear, then the chain rule through encode (zero where a
    lower bound is met)."""
    lights, height, width = images.shape[:3]
    n = image_jacobian.shape[-1]
    as_image = image_jacobian.reshape(lights, height, width, 3 * n)
    parts = []
    for k, level in enumerate(data.levels):
        values, difference = level_differences(images, data, k)
        met = level.lower_bound & (difference >= 0.0)
        rows = level_values(as_image, level)  # (N, n)
        scale = (weights[k] * level_scale(data, k)) * level.gain * encode_slope(values, data.space)
        parts.append(rows * jnp.where(met, 0.0, scale)[:, None])
    return jnp.concatenate(parts)


def stage_weights(levels: int) -> list[np.ndarray]:
    """The coarse-to-fine schedule: stage s weighs levels 0..s (coarsest first) equally."""
    return [np.asarray([1.0 if k <= s else 0.0 for k in range(levels)], np.float32) for s in range(levels)]


@dataclass(frozen=True)
class ResidualFunctions:
    """r(y, args) for one shader and parametrisation, args = (Residuals, level weights).

    ``value`` has a custom JVP, J t, with J from the chunked image Jacobian, so that
    Gauss-Newton-type solvers (which linearise r and materialise J) never push n tangents
    through the whole render at once; ``plain`` is the same function for reverse mode (the
    gradient of 0.5 |r|^2 in one backward pass, for BFGS and Adam); ``with_jacobian`` gives
    (r, J) directly.
    """

    value: Callable
    plain: Callable
    with_jacobian: Callable


def residual_functions(shader, parametrisation) -> ResidualFunctions:
    def plain(y, args):
        data, weights = args
        images = rendering.render_linear(shader, parametrisation.params(y), data.prepared)
        return pyramid_residuals(images, data, weights)

    def with_jacobian(y, args):
        data, weights = args
        images = rendering.render_linear(shader, parametrisation.params(y), data.prepared)
        jacobian = image_jacobian(shader, parametrisation, y, data.chunks)
        return pyramid_residuals(images, data, weights), pyramid_jacobian(images, jacobian, data, weights)

    @jax.custom_jvp
    def value(y, args):
        return plain(y, args)

    @value.defjvp
    def value_jvp(primals, tangents):
        residual, jacobian = with_jacobian(*primals)
        return residual, jacobian @ tangents[0]

    return ResidualFunctions(value, plain, with_jacobian)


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
