"""The Jacobian of the rendered images with respect to y, computed over chunks of fragments.

Every pixel is a sum over its fragments, image = sum_f weight_f E_l L_r(f, l) (render/shade.py),
so the image Jacobian is the same sum of per-fragment Jacobians. Forward-mode autodiff of the
whole render (jax.jacfwd, or Optimistix's linearise-then-materialise) carries n tangents through
every (fragment, light) intermediate at once: at 256^2 (half a million fragments, 4 lights, 31
coordinates) that is tens of GB. Here the fragments, sorted by pixel, are cut into chunks of
CHUNK fragments; each chunk covers a window of consecutive pixels and is rendered by the
renderer's own ``render_linear`` as a one-row image of that window, differentiated with
jax.jacfwd (n tangents, vectorised), and added into the image Jacobian at the window's offset,
inside one lax.scan. Peak memory is one chunk's tangents plus the (L, H*W, 3, n) result.

The chunks' windows all have the same (static) width: the widest pixel span of any chunk.
Padding fragments have weight 0. Where the scene gathers its multiple scattering
(render/gather.py), the fibres its fragments' gather rays meet are rows of their own, in pixel
order too: they are cut into chunks of their own, and each set of chunks is summed in its own scan. The shader's table (Dual Scattering's, which depends on y alone)
and its Jacobian are computed once, not per chunk: each chunk sees the table's first-order
expansion about y, table(y) + d table/dy (y' - y), whose value and Jacobian at y' = y are exact.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import render as rendering

CHUNK = 16384  # fragments per chunk: n x CHUNK x L x 3 floats of tangents at a time


class FragmentChunks(eqx.Module):
    """A prepared scene's fragments, or the fibres they gather from, as (C, CHUNK) chunks, each
    with the first pixel of its window.

    ``template`` is the prepared scene of one chunk (its window as a 1 x window image, no
    background, and none of the other kind's rows); the scan puts each chunk's arrays into it.
    """

    offset: jnp.ndarray  # (C,) int32, first pixel of each chunk's window
    pixel: jnp.ndarray  # (C, CHUNK) int32, pixel within the window
    weight: jnp.ndarray  # (C, CHUNK)
    geometry: object  # ShadingGeometry (or gather.GatherRows), leaves (C, CHUNK, ...)
    template: object  # PreparedScene of one chunk
    pixels: int = eqx.field(static=True)  # H * W of the whole image
    gathered: bool = eqx.field(static=True)  # whether the rows are gathered fibres

    def scene(self, pixel, weight, geometry):
        """The template holding one chunk's arrays."""
        if self.gathered:
            rows = dataclasses.replace(geometry, pixel=pixel, weight=weight)
            return dataclasses.replace(self.template, gathered=rows)
        return dataclasses.replace(self.template, pixel=pixel, weight=weight, geometry=geometry)


def fragment_chunks(prepared, chunk: int = CHUNK) -> tuple[FragmentChunks, ...]:
    """Cut ``prepared``'s fragments, and the fibres they gather from where they do, into chunks,
    a :class:`FragmentChunks` for each kind; computed once per scene."""
    none = lambda rows: jax.tree_util.tree_map(lambda a: a[:0], rows)  # noqa: E731
    rows = prepared.gathered
    kinds = [rows_in_chunks(prepared.pixel, prepared.weight, prepared.geometry, False,
                            dataclasses.replace(prepared, gathered=None if rows is None else none(rows)), chunk)]
    if rows is not None:
        no_fragments = dataclasses.replace(prepared, pixel=prepared.pixel[:0], weight=prepared.weight[:0],
                                           geometry=none(prepared.geometry))
        kinds.append(rows_in_chunks(rows.pixel, rows.weight, rows, True, no_fragments, chunk))
    return tuple(kinds)


def rows_in_chunks(pixel, weight, geometry, gathered: bool, prepared, chunk: int) -> FragmentChunks:
    """One kind of rows (sorted by pixel here) in chunks: the fragments, or (``gathered``) the
    fibres they gather from. ``prepared`` holds the other kind's rows as the template needs
    them: none of them, or None."""
    pixel = np.asarray(pixel)
    order = np.argsort(pixel, kind="stable")
    count = pixel.size
    size = min(chunk, max(count, 1))
    chunks = -(-count // size)
    padded = chunks * size
    pixels = prepared.width * prepared.height

    def per_chunk(array, fill=None):
        """(F, ...) -> (chunks, size, ...) in pixel order, padded with ``fill`` (None: the last row)."""
        array = np.asarray(array)[order]
        extra = padded - count
        tail = np.repeat(array[-1:], extra, 0) if fill is None else np.full((extra,) + array.shape[1:], fill, array.dtype)
        return np.concatenate([array, tail]).reshape((chunks, size) + array.shape[1:])

    sorted_pixel = per_chunk(pixel)
    first, last = sorted_pixel[:, 0], sorted_pixel[:, -1]
    window = int(np.max(last - first)) + 1
    offset = np.minimum(first, pixels - window).astype(np.int32)
    local = (sorted_pixel - offset[:, None]).astype(np.int32)
    window_scene = dataclasses.replace(prepared, alpha=jnp.zeros((1, window), jnp.float32), width=window, height=1,
                                       background=(0.0, 0.0, 0.0))
    kind = FragmentChunks(jnp.asarray(offset), jnp.asarray(local), jnp.asarray(per_chunk(weight, 0.0)),
                          jax.tree_util.tree_map(lambda a: jnp.asarray(per_chunk(a)), geometry), window_scene, pixels, gathered)
    first_chunk = jax.tree_util.tree_map(lambda a: a[0], (kind.pixel, kind.weight, kind.geometry))
    return dataclasses.replace(kind, template=kind.scene(*first_chunk))


def image_jacobian(shader, parametrisation, y, chunks: tuple[FragmentChunks, ...]) -> jnp.ndarray:
    """d images / dy as (L, H*W, 3, n): the chunked sum described in the module docstring, over
    each kind of rows' chunks (fragment_chunks)."""
    n = y.shape[0]
    lights = chunks[0].template.irradiance.shape[0]

    table_of = lambda y: shader.multiple_scattering_table(parametrisation.params(y))  # noqa: E731
    table, table_slope = table_of(y), jax.jacfwd(table_of)(y)

    def summed(total, kind: FragmentChunks):
        window = kind.template.width

        def chunk_images(y_chunk, pixel, weight, geometry):
            expanded = jax.tree.map(lambda value, slope: value + slope @ (y_chunk - y), table, table_slope)
            return rendering.render_linear(shader, parametrisation.params(y_chunk), kind.scene(pixel, weight, geometry), expanded)[:, 0]

        def add_chunk(total, xs):
            offset, pixel, weight, geometry = xs
            local = jax.jacfwd(chunk_images)(y, pixel, weight, geometry)  # (L, window, 3, n)
            start = (0, offset, 0, 0)
            window_total = jax.lax.dynamic_slice(total, start, (lights, window, 3, n))
            return jax.lax.dynamic_update_slice(total, window_total + local, start), None

        return jax.lax.scan(add_chunk, total, (kind.offset, kind.pixel, kind.weight, kind.geometry))[0]

    total = jnp.zeros((lights, chunks[0].pixels, 3, n), jnp.float32)
    for kind in chunks:
        total = summed(total, kind)
    return total
