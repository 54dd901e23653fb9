"""The per-iteration part of rendering: shade the prepared fragments and sum them into images.

    image[l, pixel] = sum over fragments f in pixel of weight_f * E_l * L_r(f, l)
                      + background * (1 - alpha[pixel])

with L_r = shader.radiance(params, geometry) the outgoing radiance per unit irradiance and E_l the
light's RGB irradiance. Everything else was computed once by :func:`prepare_scene`. Over several
local devices the fragment axis is sharded (prepare_scene padded it with zero-weight fragments)
and the per-device partial images are summed. render_passes_linear sums, in the same pass over
the fragments, each single-scattering lobe lit directly and the multiple scattering apart.
Where the scene gathers its multiple scattering (``[render] gather_directions``, gather.py), a
fragment's radiance is its directly lit single scattering plus what it gathers, summed over the
fibres its gather rays meet, a row each (:func:`shaded_sum`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from .gather import GatherRows, gathered_multiple
from .prepare import FRAGMENT_AXIS, PreparedScene

CHUNK_PAIRS = 1 << 14  # (fragment, light) pairs shaded together


def shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels: int, sharded_over=None,
               table=None, gathered: GatherRows | None = None) -> jax.Array:
    """sum_f weight_f E_l L_r(f, l) per pixel, channels first as the shaders give it: (3, n_pixels, L).

    The shader's per-evaluation table is computed once, outside the chunks (:func:`chunked_sum`),
    unless given. ``sharded_over``: the mesh axis the fragments are split over, inside shard_map
    (each device's sum differs). Where ``gathered`` holds the fibres the fragments gather from
    (:func:`gathers`), a fragment's radiance is its directly lit single scattering plus what its
    rows gather, summed over the rows apart.
    """
    table = shader.multiple_scattering_table(params) if table is None else table
    if gathered is None:
        shade = lambda chunk_geometry: shader.radiance(params, chunk_geometry, table)  # noqa: E731
        return chunked_sum(shade, 3, pixel, weight, geometry, irradiance, n_pixels, sharded_over)
    direct = chunked_sum(lambda g: shader.direct_single(params, g), 3, pixel, weight, geometry, irradiance, n_pixels, sharded_over)
    return direct + gathered_sum(shader, params, gathered, irradiance, n_pixels, sharded_over, table)


def gathered_sum(shader, params, gathered: GatherRows, irradiance, n_pixels: int, sharded_over=None, table=None) -> jax.Array:
    """The multiple scattering the fragments gather (gather.gathered_multiple), summed per pixel
    over the rows of ``gathered``: (3, n_pixels, L)."""
    shade = lambda rows: gathered_multiple(shader, params, rows, table)  # noqa: E731
    return chunked_sum(shade, 3, gathered.pixel, gathered.weight, gathered, irradiance, n_pixels, sharded_over)


def chunked_sum(shade, rows: int, pixel, weight, geometry, irradiance, n_pixels: int, sharded_over=None) -> jax.Array:
    """sum_f weight_f E_l shade(f, l) per pixel: (rows, n_pixels, L), for ``shade`` giving
    (rows, size, L) on a chunk of the geometry (rows: 3 colour channels per image it gives).

    The fragments are shaded a chunk of about CHUNK_PAIRS (fragment, light) pairs at a time, in a
    scan whose body reverse mode recomputes rather than stores: a chunk's intermediates stay in
    the cache, where shading all fragments at once streams every one of them through memory.
    Chunks are sliced in place (no copy of the fragments); the remainder after the last whole
    chunk is shaded after the scan.
    """
    count, lights = pixel.shape[0], irradiance.shape[0]
    size = max(min(CHUNK_PAIRS // lights, count), 1)  # fragments per chunk
    emission = jnp.tile(irradiance.T, (rows // 3, 1))[:, None, :]  # (rows, 1, L): each image's RGB

    @functools.partial(jax.checkpoint, static_argnums=(2,))
    def add_chunk(image, start, size):
        chunk = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, size), (pixel, weight, geometry))
        pixels, weights, chunk_geometry = chunk
        contribution = shade(chunk_geometry) * (weights[:, None] * emission)  # (rows, size, L)
        return image.at[:, pixels].add(contribution, indices_are_sorted=True)

    image = jnp.zeros((rows, n_pixels, lights), jnp.float32)
    if sharded_over is not None:
        image = jax.lax.pcast(image, sharded_over, to="varying")
    if count == 0:  # a chunk of the fit's Jacobian that holds only the other kind of rows
        return image
    whole = count // size
    starts = jnp.arange(whole, dtype=jnp.int32) * size
    image = jax.lax.scan(lambda image, start: (add_chunk(image, start, size), None), image, starts)[0]
    if count > whole * size:
        image = add_chunk(image, whole * size, count - whole * size)
    return image


def summed_over_devices(partial_sum, params, prepared: PreparedScene) -> jax.Array:
    """``partial_sum(params, pixel, weight, geometry, gathered, irradiance, sharded_over)`` of the
    prepared fragments (and the fibres they gather from, where they do), over the local devices:
    shard_map splits the fragment axis and the gathered fibres' (prepare_scene made each a
    multiple of the device count) and the per-device sums are added."""
    devices = jax.local_devices()
    arrays = (prepared.pixel, prepared.weight, prepared.geometry, prepared.gathered, prepared.irradiance)
    if len(devices) == 1:
        return partial_sum(params, *arrays, None)
    mesh = Mesh(devices, (FRAGMENT_AXIS,))
    shard = PartitionSpec(FRAGMENT_AXIS)

    def on_device(params, pixel, weight, geometry, gathered, irradiance):
        return jax.lax.psum(partial_sum(params, pixel, weight, geometry, gathered, irradiance, FRAGMENT_AXIS), FRAGMENT_AXIS)

    return jax.shard_map(
        on_device, mesh=mesh, in_specs=(PartitionSpec(), shard, shard, shard, shard, PartitionSpec()),
        out_specs=PartitionSpec(),
    )(params, *arrays)


def as_images(summed: jax.Array, prepared: PreparedScene) -> jax.Array:
    """(rows, n_pixels, L) channels first -> (rows / 3, L, H, W, 3): one RGB image per light and row triple."""
    rows, lights = summed.shape[0], len(prepared.light_names)
    images = jnp.transpose(summed.reshape(rows // 3, 3, -1, lights), (0, 3, 2, 1))
    return images.reshape(rows // 3, lights, prepared.height, prepared.width, 3)


def with_background(images: jax.Array, prepared: PreparedScene) -> jax.Array:
    """``images`` (..., H, W, 3) + background * (1 - alpha), where the background is not black."""
    if not any(prepared.background):
        return images
    uncovered = (1.0 - prepared.alpha)[..., None]
    return images + uncovered * jnp.asarray(prepared.background, jnp.float32)


def render_linear(shader, params, prepared: PreparedScene, table=None) -> jax.Array:
    """Linear RGB images (L, H, W, 3) float32 of the prepared lights; differentiable in ``params``.

    ``prepared`` comes from :func:`prepare_scene`, whose fragment axis is a multiple of the local
    device count (shard_map splits it evenly). ``table``: the shader's
    ``multiple_scattering_table(params)`` where the caller has it (default: computed here).
    """
    n_pixels = prepared.width * prepared.height

    gathered = gathers(shader, params, prepared)

    def partial_sum(params_and_table, pixel, weight, geometry, rows, irradiance, sharded_over):
        params, table = params_and_table
        return shaded_sum(shader, params, pixel, weight, geometry, irradiance, n_pixels, sharded_over, table,
                          rows if gathered else None)

    images = as_images(summed_over_devices(partial_sum, (params, table), prepared), prepared)[0]
    return with_background(images, prepared).astype(jnp.float32)


def has_multiple_scattering(shader, params, prepared: PreparedScene) -> bool:
    """Whether ``shader`` has multiple scattering (its ``multiple_radiance`` is not None; traced
    on one fragment, never computed)."""
    one = jax.tree.map(lambda a: a[:1], prepared.geometry)
    return jax.eval_shape(lambda g: shader.multiple_radiance(params, g), one) is not None


def gathers(shader, params, prepared: PreparedScene) -> bool:
    """Whether ``prepared`` gathers its multiple scattering (gather.py) and ``shader`` has any to
    gather (a shader without, the production one, keeps its radiance as it is)."""
    return prepared.gathered is not None and has_multiple_scattering(shader, params, prepared)


def pass_layout(shader, params, prepared: PreparedScene) -> tuple[tuple[str, ...], bool]:
    """(the single-scattering lobes of ``shader``, in its order; whether it has multiple
    scattering), from the shapes of its ``direct_lobes`` (traced on one fragment, never
    computed) and :func:`has_multiple_scattering`."""
    one = jax.tree.map(lambda a: a[:1], prepared.geometry)
    lobes = []  # filled while tracing: a dict that comes back through eval_shape has its keys sorted
    jax.eval_shape(lambda g: lobes.extend(shader.direct_lobes(params, g)), one)
    return tuple(lobes), has_multiple_scattering(shader, params, prepared)


def render_passes_linear(shader, params, prepared: PreparedScene) -> dict[str, jax.Array]:
    """The render split into passes, {name: (L, H, W, 3) float32}, in one pass over the fragments:

        <lobe>    each single-scattering lobe lit directly (shader.direct_lobes)
        direct    their sum: the single scattering lit directly by the light
        multiple  the rest (shader.multiple_radiance, or what the fragments gather, summed over
                  the gathered fibres apart; zero, not computed, where the shader has none),
                  and the background where it is not black

    so that direct + multiple is :func:`render_linear`'s image.
    """
    n_pixels = prepared.width * prepared.height
    lobes, has_multiple = pass_layout(shader, params, prepared)
    gathered = has_multiple and prepared.gathered is not None  # gathers(), without probing the shader again
    at_fragments = has_multiple and not gathered  # the multiple scattering shaded with the fragments' lobes
    rows = 3 * (len(lobes) + at_fragments)

    def partial_sum(params, pixel, weight, geometry, gathered_rows, irradiance, sharded_over):
        table = shader.multiple_scattering_table(params) if has_multiple else None

        def shade(g):
            direct = shader.direct_lobes(params, g)
            parts = [direct[name] for name in lobes]
            return jnp.concatenate(parts + [shader.multiple_radiance(params, g, table)] * at_fragments, axis=0)

        sums = [chunked_sum(shade, rows, pixel, weight, geometry, irradiance, n_pixels, sharded_over)] if rows else []
        if gathered:
            sums.append(gathered_sum(shader, params, gathered_rows, irradiance, n_pixels, sharded_over, table))
        return jnp.concatenate(sums, axis=0)

    empty = jnp.zeros((len(prepared.light_names), prepared.height, prepared.width, 3), jnp.float32)
    images = as_images(summed_over_devices(partial_sum, params, prepared), prepared) if lobes or has_multiple else None
    passes = {name: images[k] for k, name in enumerate(lobes)}
    direct = sum(passes.values(), empty)
    multiple = images[len(lobes)] if has_multiple else empty
    out = {"direct": direct, "multiple": with_background(multiple, prepared), **passes}
    return {name: image.astype(jnp.float32) for name, image in out.items()}
