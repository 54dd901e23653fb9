"""Visibility of sub-pixel fibres: camera rays through the round fibres, merged into weighted fragments.

A path tracer's pixel (Mitsuba's box filter) is the mean, over the camera rays through it, of
what each ray meets first. afhfit casts those rays: (SAMPLES_PER_ANTIALIAS * antialias)^2 a pixel,
stratified and jittered (a seed per row of tiles: the same fragments every time, on any number of
threads), through the groom as Embree's round linear curves (shadow_rays.FibreScene: tubes with
spheres at the joints and ends, what Mitsuba's intersector meets), and merges the hits of one
strand in one pixel into a fragment:

    weight      = hits / rays per pixel,
    position    = mean of the hits' nearest points on the axis,
    segment     = the segment of the hit whose axis point is nearest that mean,
    tangent     = the normalised mean of their segments' unit axes,
    diameter    = the mean of the fibre's diameter there,
    seen_across = the share of the hits whose offset h across the width lies in part k,

with h = (p - q) . unit(t x omega_r) / r for a hit p on the surface, q its nearest axis point and
omega_r toward the camera (the research shader's h: +1 on the side of t x omega_r). A pixel's
alpha is the share of its rays that meet a fibre. Fragments lighter than ``min_weight`` are
dropped and accounted for in the stats.

Why rays and not a rasteriser. The code before 2026-12-21 rasterised each segment as the ribbon
of its silhouette with exact areas, composited a pixel's fibres front to back with 8 x 8 coverage
masks (an A-buffer), and sent one ray from the middle of each part of the width to the camera to
say which parts are seen. Against Mitsuba's direct light on the 100k-strand wig (rung 2), the
shadow rays otherwise the same: the back light read 0.930 (blond) / 0.945 (brown) and back_left
0.972 / 0.963, where camera rays at 16 x 16 a pixel gave 0.958 / 0.954 and 1.002 / 0.995, every
light of both sets within [0.95, 1.03]. In a trial with the rays' fragments, most of it (back
0.941 -> 0.970) was which part of the width is seen: a binary test at each part's middle does not
weigh a part by the share of it the camera sees. The rest is the round surfaces: fibres of a
clump cross into each other, and a flat band at the axis sees the wrong one there (Embree's flat
curves as camera rays put right and top_back at 1.048 / 1.043). Finer masks (16 x 16 a pixel)
left back at 0.931.

How many rays. The back light lights 2% of the visible hair, through gaps, so its direct light
moves with the jitter seed: at 8 x 8 a pixel by 2% from one seed to the next, at 12 x 12 and
16 x 16 by about 1% (back over two or three seeds: 12 x 12 0.952-0.965 blond, 0.949-0.964 brown;
16 x 16 0.945-0.970, 0.943-0.962), the other lights by 0.5% or less either way. 12 x 12 (the
default antialias 2) costs 4.4M rays on the wig (in the 46% of the tiles a fibre reaches), 16 x 16
7.7M, 5 s more of the cold precompute on two cores.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..groom.strands import Groom
from ..scene import Camera
from ..shading.base import WIDTH_PARTS
from .camera import NEAR_CLIP, focal_length, project, ray_directions
from .shadow_rays import FibreScene, nearest_on_axis
from .shadows import segment_starts

SAMPLES_PER_ANTIALIAS = 6  # camera rays per pixel and axis at antialias 1 (module docstring: how many)
TILE = 8  # pixels a side: rays go only to tiles a fibre may cover; a row of tiles is one thread's task
SEED = 20101  # of the jitter; with the first pixel of a row of tiles, one generator per row


@dataclass(frozen=True)
class Fragments:
    """Weighted fragments of a view and its coverage; arrays of length F unless noted."""

    pixel: np.ndarray  # int32, row * width + col, ascending
    weight: np.ndarray  # float32, the share of the pixel's camera rays that meet this strand first
    tangent: np.ndarray  # (F, 3) float32, unit, world, root to tip
    position: np.ndarray  # (F, 3) float32, world, on the fibre axis
    diameter: np.ndarray  # float32, scene units
    strand_id: np.ndarray  # int32
    segment: np.ndarray  # int32, the segment (its first point's index) nearest position among those the rays met
    alpha: np.ndarray  # (H, W) float32, coverage before dropping light fragments
    stats: dict
    seen_across: np.ndarray  # (WIDTH_PARTS, F) float32, the share of the seen width in each part (sum 1)


def visible_fragments(camera: Camera, groom: Groom, antialias: int, min_weight: float) -> Fragments:
    """The weighted fragments of ``groom`` seen by ``camera`` (module docstring).

    The stats: ``camera_rays``; ``fragments`` kept; ``dropped_fragments`` (lighter than
    ``min_weight``) with their total ``dropped_weight`` (pixels) and ``dropped_weight_fraction``
    of the coverage; ``covered_pixels``, ``fragments_per_covered_pixel``.
    """
    if not 1 <= antialias <= 8:
        raise InputError(f"antialias must be in 1..8, got {antialias}")
    fibres = FibreScene(groom, round_tubes=True)
    per_axis = SAMPLES_PER_ANTIALIAS * antialias
    tiles = hair_tiles(camera, groom)
    pixels = [tile_pixels(camera, row, tiles[row]) for row in range(len(tiles))]
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:  # Embree and numpy release the GIL
        merged = list(pool.map(lambda band: band_fragments(camera, fibres, band, per_axis), pixels))
    hits = {key: np.concatenate([band[key] for band in merged]) for key in merged[0]}
    alpha = np.zeros(camera.height * camera.width, np.float32)
    alpha[np.concatenate(pixels)] = hits.pop("covered")
    alpha = alpha.reshape(camera.height, camera.width)
    light = hits["weight"] < min_weight
    dropped = float(hits["weight"][light].sum(dtype=np.float64))
    total = float(alpha.sum(dtype=np.float64))
    kept = {key: value[~light] for key, value in hits.items()}
    kept["seen_across"] = np.ascontiguousarray(kept["seen_across"].T)
    covered_pixels = int(np.count_nonzero(alpha))
    stats = {
        "camera_rays": sum(len(band) for band in pixels) * per_axis * per_axis,
        "fragments": int(len(kept["weight"])),
        "dropped_fragments": int(np.count_nonzero(light)),
        "dropped_weight": dropped,
        "dropped_weight_fraction": dropped / total if total > 0 else 0.0,
        "covered_pixels": covered_pixels,
        "fragments_per_covered_pixel": len(kept["weight"]) / covered_pixels if covered_pixels else 0.0,
    }
    return Fragments(alpha=alpha, stats=stats, **kept)


def hair_tiles(camera: Camera, groom: Groom) -> np.ndarray:
    """(rows, cols) bool: the TILE x TILE pixel tiles that some fibre may cover, from each
    segment's film bounding box widened by its projected radius and a pixel (all tiles where a
    segment reaches behind the camera)."""
    rows, cols = -(-camera.height // TILE), -(-camera.width // TILE)
    first = segment_starts(groom)
    x, y, z = project(camera, groom.points)  # each point once, not once for each segment it ends
    x0, y0, z0, d0 = x[first], y[first], z[first], groom.diameters[first]
    x1, y1, z1, d1 = x[first + 1], y[first + 1], z[first + 1], groom.diameters[first + 1]
    if np.any(np.minimum(z0, z1) <= NEAR_CLIP):
        return np.ones((rows, cols), bool)
    margin = 0.5 * np.maximum(d0, d1) * focal_length(camera) / np.minimum(z0, z1) + 1.0
    lo_x = np.clip(np.floor((np.minimum(x0, x1) - margin) / TILE), 0, cols).astype(np.int64)
    hi_x = np.clip(np.floor((np.maximum(x0, x1) + margin) / TILE), -1, cols - 1).astype(np.int64)
    lo_y = np.clip(np.floor((np.minimum(y0, y1) - margin) / TILE), 0, rows).astype(np.int64)
    hi_y = np.clip(np.floor((np.maximum(y0, y1) + margin) / TILE), -1, rows - 1).astype(np.int64)
    # each box adds 1 to its tiles: +-1 at its corners, summed along both axes (empty boxes add 0)
    box = (hi_x >= lo_x) & (hi_y >= lo_y)
    lo_x, hi_x, lo_y, hi_y = lo_x[box], hi_x[box] + 1, lo_y[box], hi_y[box] + 1
    corners = np.concatenate([lo_y * (cols + 1) + lo_x, hi_y * (cols + 1) + hi_x, lo_y * (cols + 1) + hi_x, hi_y * (cols + 1) + lo_x])
    signs = np.repeat(np.array([1.0, 1.0, -1.0, -1.0]), len(lo_x))
    edges = np.bincount(corners, signs, (rows + 1) * (cols + 1)).reshape(rows + 1, cols + 1)
    return edges.cumsum(axis=0).cumsum(axis=1)[:rows, :cols] > 0.5


def tile_pixels(camera: Camera, tile_row: int, tiles: np.ndarray) -> np.ndarray:
    """The pixels (row * width + col, ascending) of the marked ``tiles`` of one row of tiles."""
    rows = np.arange(tile_row * TILE, min((tile_row + 1) * TILE, camera.height))
    cols = np.flatnonzero(np.repeat(tiles, TILE)[: camera.width])
    return (rows[:, None] * camera.width + cols[None, :]).ravel()


def band_fragments(camera: Camera, fibres: FibreScene, pixels: np.ndarray, per_axis: int) -> dict:
    """The fragments of ``pixels`` (ascending; ascending pixel, then strand; ``seen_across``
    (n, WIDTH_PARTS)) and their coverage ``covered`` (one value a pixel of ``pixels``), from
    per_axis^2 rays a pixel."""
    width, samples = camera.width, per_axis * per_axis
    pixel_index = np.repeat(np.arange(len(pixels)), samples)  # into pixels
    pixel = pixels[pixel_index]
    cell = np.tile(np.arange(samples), len(pixels))
    jitter = np.random.default_rng((SEED, int(pixels[0]) if len(pixels) else 0)).random((2, len(pixel)))
    x = pixel % width + (cell % per_axis + jitter[0]) / per_axis
    y = pixel // width + (cell // per_axis + jitter[1]) / per_axis
    direction = ray_directions(camera, x, y)
    origin = np.broadcast_to(np.asarray(camera.origin, np.float64), direction.shape)
    segment, distance = fibres.first_hits(origin, direction)
    hit = np.flatnonzero(segment >= 0)
    covered = np.bincount(pixel_index[hit], minlength=len(pixels)) / samples
    groom = fibres.groom
    segment, direction = segment[hit], direction[hit]
    surface = origin[hit] + distance[hit, None].astype(np.float64) * direction
    on_axis, along = nearest_on_axis(groom, surface, segment)
    axis = groom.points[segment + 1].astype(np.float64) - groom.points[segment]
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-30)
    diameter = (1 - along) * groom.diameters[segment] + along * groom.diameters[segment + 1]
    side = np.cross(axis, -direction)  # t x omega_r
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-30)
    h = np.einsum("ij,ij->i", surface - on_axis, side) / np.maximum(0.5 * diameter, 1e-30)
    part = np.clip(np.floor((h + 1.0) * 0.5 * WIDTH_PARTS), 0, WIDTH_PARTS - 1).astype(np.int64)
    strand = fibres.strand_of_point[segment]
    key = pixel_index[hit].astype(np.int64) * groom.n_strands + strand
    unique, first, group, count = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    n = len(unique)
    mean = lambda values: np.stack([np.bincount(group, values[:, k], n) for k in range(values.shape[1])], axis=1) / count[:, None]
    position = mean(on_axis)
    # the segment of the hit nearest the mean position: sorted by group, then distance
    nearest = np.lexsort((np.sum((on_axis - position[group]) ** 2, axis=1), group))[np.cumsum(count) - count]
    tangent = mean(axis)
    length = np.linalg.norm(tangent, axis=1, keepdims=True)
    # a strand folding back inside one pixel: keep a real tangent rather than a near-zero mean
    tangent = np.where(length > 1e-3, tangent / np.maximum(length, 1e-30), axis[first])
    in_part = np.bincount(group * WIDTH_PARTS + part, minlength=n * WIDTH_PARTS).reshape(n, WIDTH_PARTS)
    return {
        "pixel": pixels[unique // groom.n_strands].astype(np.int32),
        "weight": (count / samples).astype(np.float32),
        "tangent": tangent.astype(np.float32),
        "position": position.astype(np.float32),
        "diameter": (np.bincount(group, diameter, n) / count).astype(np.float32),
        "strand_id": (unique % groom.n_strands).astype(np.int32),
        "segment": segment[nearest].astype(np.int32),
        "seen_across": (in_part / count[:, None]).astype(np.float32),  # (n, parts) until merged
        "covered": covered,
    }
