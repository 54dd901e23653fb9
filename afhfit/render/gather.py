"""The multiple scattering a fragment receives from the fibres around it, gathered over directions.

Dual Scattering (shading/dual_scattering.py) estimates a point's multiple scattering from the
fibres between it and the light and behind it, as if a dense volume of parallel fibres surrounded
it. On a groom whose fibres hardly touch that premise fails: Mitsuba's multiple scattering there
is mostly the second order (light scattered once by a neighbour, then by the point: 45-62% of it
on the blond sparse wig, 77-83% on the brown one, by Mitsuba at max_depth 3 against 2), and Dual
Scattering gave 0.69-1.65x of that order and 0.32-1.16x of the rest.

With ``[render] gather_directions = K`` (0, the default: Dual Scattering at the fragment), the
fragment's multiple scattering is a final gather instead. Rays from the fragment's surface (where
the camera sees it, as the shadow rays start: shadow_rays.seen_surface) in K directions omega_k
over the sphere, each standing for a solid angle w_k (:func:`gather_directions`), find the fibre
each meets first (Embree, shadow_rays.cast_past_own_fibres); that fibre's own
radiance toward the fragment, under the light as its own shadow ray finds it and with its own
Dual Scattering (its counts looked up in the light's grid at the hit), is the light arriving from
omega_k, and the fragment scatters it toward the camera:

    L_multiple(f, l) = sum_k w_k S_f(omega_k, omega_r) cos(theta_k) L_l(hit_k, -omega_k).

The neighbours' single scattering makes the second order exact but for the K samples; their Dual
Scattering stands for the orders beyond. The integrand is two peaked lobes (the fragment's toward
the camera, the neighbour's toward the fragment): over uniform directions the top 1% of 16 a
fragment held 40% of the sum and the image's mean moved by 20% from one set of turns to the next,
so half the directions lie about the fibre's specular cone (:func:`gather_directions`), which
brings that to 1-3%.

Measured against Mitsuba on rung 1's sparse wig (benchmarks/bench_transport.py --rungs 1,
research shader at the references' material, K = 16, 2026-12-24): whole image 0.894-1.061 of
Mitsuba's, appearance error 0.020-0.049 (blond), 0.986-1.016 and 0.010-0.020 (brown), where Dual
Scattering at the point gives 0.780-1.183 (0.025-0.098) and 0.956-1.076 (0.013-0.043). The
second order alone (the neighbours' direct light; scratch, 2026-12-24, K = 32) is 0.89-1.05x
(blond) and 0.93-1.04x (brown) Mitsuba's max_depth 3 less 2 per light; the orders beyond, the
neighbours' Dual Scattering, 0.66-1.23x and 0.80-1.32x Mitsuba's full depth less max_depth 3
(15-33% of the blond wig's light, 2.5-5% of the brown's): what is left of the error. On the dense 100k wig (rung 3, --rungs 2,3 --gather 16): blond 0.939-1.114, appearance error
0.017-0.038, every light within 0.04 (Dual Scattering at the point: 0.913-1.093, 0.022-0.071;
low_right 0.071 -> 0.038), right and top_back 1.114 and 1.102 (1.093, 1.049); brown
0.950-1.043, 0.008-0.016 (0.972-1.048, 0.009-0.029). (A first trial with 32 uniform directions
had put blond top at 0.842: the noise above.) Its cost is why it is off by default: K rays a
fragment and a shadow ray per hit and light in the precompute (sparse wig 3.4 s at K = 16; the
100k wig 52-55 s more for eight lights, 4.2M hits), and per evaluation two shader evaluations a
fibre met (the fragment's single scattering toward it, the neighbour's radiance). A direction
that meets no fibre costs nothing: the fibres met are rows of their own (:class:`GatherRows`),
shaded and summed into their fragments' pixels apart from the fragments. On the sparse wig 48%
of the directions meet none; on the 100k wig 18%. Eight lights of the sparse wig (research
shader, blond, K = 16) render in 1.22-1.27 s against 1.74-2.18 s when every direction was a
slot of its fragment, one jvp in 3.0 s against 4.8 s; the 100k wig in 29-40 s against 43-51 s
(2026-12-24, alternating with the code before, same images to the digits printed); without the
gather the 100k wig renders in 2 s and the sparse wig in 0.4 s (brown), and a fit costs as many
times more. A fibre met in a light's shadow still has its single scattering computed (0 under
that light: 60% of the (fibre, light) pairs on the sparse wig, 88% on the 100k wig). Shading
the lit pairs alone, a row each, the rest of the light apart, was tried and not kept: the
sparse wig's render took 2.4-2.6 s against 1.0-1.2 s, its jvp 5.3-5.6 s against 2.5-2.8 s, for
a pair shares neither its fibre crossing, the costliest part of the research shader, with the
other lights, nor the fragment's single scattering toward it with its other lit pairs."""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import ndtr, ndtri

from ..groom.strands import Groom, strand_random
from ..shading.base import ShadingGeometry, geometry
from .geometry import angles
from .shadow_rays import FibreScene, cast_past_own_fibres, first_blockers, inclination_per_turn2, ray_starts, seen_surface
from .shadows import ShadowGrid, light_frame, look_up_counts

GATHER_SEED = 0  # the directions are fixed: the same samples every time, so a fit sees a smooth function
GATHER_ROWS = 4  # one light's rows per hit: the grid's counts in front and behind, lit, inclination_per_turn2
CONE_SPREAD = 0.35  # radians: the cone samples' spread in theta about -theta_r (longitudinal lobes of 0.1-0.3 rad)
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # azimuth step of the cone samples


def gather_directions(tangent: np.ndarray, theta_r: np.ndarray, count: int, seed: int = GATHER_SEED) -> tuple[np.ndarray, np.ndarray]:
    """``count`` directions per fragment over the sphere, (F, count, 3) unit, and the solid angle
    each stands for, (F, count): 1 / (count p(omega)), p the density they are drawn from.

    Half are uniform (a Fibonacci spiral about the fibre, equal areas, its strata shifted and
    spun at random per fragment); half lie about the fibre's specular cone, theta = -theta_r
    (the inclination from which the fragment
    scatters light toward the camera most: every lobe of a fibre peaks near it), theta normal
    about it (CONE_SPREAD, truncated to [-pi/2, pi/2]) and the azimuth uniform, stratified in
    both. Each is weighed by the mixture of the two densities (the balance heuristic), so no
    weight exceeds 4 pi over the number of uniform directions, wherever the cone sends few. Measured on the sparse
    wig (research shader, blond, front light, 16 uniform directions): the hits' top 1% in the
    fragment's own scattering held 17% of its sum, and those largest products lay 0.11 rad from
    the cone (0.63 for all hits)."""
    rng = np.random.default_rng(seed)
    frames = fibre_frames(tangent, rng)
    uniform_count = count - count // 2
    cone_count = count // 2
    i = np.arange(uniform_count) + rng.uniform(size=(len(tangent), 1))  # strata of z shifted per fragment: unbiased
    z = 1.0 - 2.0 * i / uniform_count
    ring = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    angle = math.pi * (1.0 + math.sqrt(5.0)) * i
    uniform = np.stack([ring * np.cos(angle), ring * np.sin(angle), z], axis=-1)  # in the fibre's frame (z along t), spun per fragment
    uniform = np.einsum("fkj,fij->fki", uniform, frames)
    lower, upper = (ndtr((edge + theta_r) / CONE_SPREAD) for edge in (-math.pi / 2, math.pi / 2))
    strata = (np.arange(cone_count) + rng.uniform(size=(len(tangent), cone_count))) / max(cone_count, 1)
    theta = -theta_r[:, None] + CONE_SPREAD * ndtri(np.clip(lower[:, None] + (upper - lower)[:, None] * strata, 1e-12, 1.0 - 1e-12))
    theta = np.clip(theta, -math.pi / 2, math.pi / 2)
    azimuth = 2.0 * math.pi * ((np.arange(cone_count) * GOLDEN + rng.uniform(size=(len(tangent), 1))) % 1.0)
    local = np.stack([np.cos(theta) * np.cos(azimuth), np.cos(theta) * np.sin(azimuth), np.sin(theta)], axis=-1)
    cone = np.einsum("fkj,fij->fki", local, frames)
    directions = np.concatenate([uniform, cone], axis=1)
    sin_theta = np.einsum("fki,fi->fk", directions, tangent)
    density = (uniform_count * (1.0 / (4.0 * math.pi)) + cone_count * _cone_density(sin_theta, theta_r, lower, upper)) / count
    return directions, 1.0 / (count * density)


def fibre_frames(tangent: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(F, 3, 3): per fragment the columns (u, v, t), t its unit tangent and (u, v) its normal
    plane (shadows.light_frame), turned by a random angle about t."""
    u, v, t = np.moveaxis(light_frame(tangent), -2, 0)
    spin = rng.uniform(0.0, 2.0 * math.pi, size=(len(t), 1))
    u, v = np.cos(spin) * u + np.sin(spin) * v, -np.sin(spin) * u + np.cos(spin) * v
    return np.stack([u, v, t], axis=-1)


def _cone_density(sin_theta, theta_r, lower, upper):
    """The cone samples' density per solid angle at directions of inclination asin(sin_theta):
    the truncated normal's density in theta over the 2 pi cos(theta) of solid angle per unit theta."""
    theta = np.arcsin(np.clip(sin_theta, -1.0, 1.0))
    x = (theta + theta_r[:, None]) / CONE_SPREAD
    g = np.exp(-0.5 * x * x) / (math.sqrt(2.0 * math.pi) * CONE_SPREAD * (upper - lower)[:, None])
    return g / (2.0 * math.pi * np.maximum(np.cos(theta), 1e-6))


@dataclass(frozen=True)
class GatherHits:
    """The S fibres met by the fragments' gather rays, in the fragments' order: ``fragment`` (S,)
    whose ray met it; ``direction`` (S, 3) the ray's unit direction; ``solid_angle`` (S,)
    what it stands for (gather_directions); ``segment`` (S,) the fibre met (its first point's
    index); ``axis`` (S, 3) its axis point nearest the ray; ``surface`` (S, 3) float32 the point
    of its surface facing the fragment, where its own shadow rays start; ``tangent`` (S, 3) its
    unit axis; ``strand`` (S,) its strand."""

    fragment: np.ndarray
    direction: np.ndarray
    solid_angle: np.ndarray
    segment: np.ndarray
    axis: np.ndarray
    surface: np.ndarray
    tangent: np.ndarray
    strand: np.ndarray

    FIELDS = ("fragment", "direction", "solid_angle", "segment", "axis", "surface", "tangent", "strand")


def gather_hits(fibres: FibreScene, origin: np.ndarray, own_segment: np.ndarray, tangent: np.ndarray, theta_r: np.ndarray,
                directions: int) -> GatherHits:
    """The fibres the ``directions`` gather rays of each fragment (:func:`gather_directions`, from
    its unit ``tangent`` (F, 3) and camera inclination ``theta_r`` (F,)) meet: from its ``origin``
    (F, 3) (shadow_rays.seen_surface), stepping over its own fibre (``own_segment`` (F,)) as a
    shadow ray does."""
    groom = fibres.groom
    rays, solid_angle = gather_directions(tangent, theta_r, directions)

    def slot(k):  # Embree releases the GIL: the slots' rays are cast on every core
        segment = cast_past_own_fibres(fibres, origin, rays[:, k], own_segment)
        met = np.flatnonzero(segment >= 0)
        return met, rays[met, k], solid_angle[met, k], segment[met]

    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        parts = list(pool.map(slot, range(directions)))
    fragment, direction, weight, segment = (np.concatenate(x) for x in zip(*parts))
    order = np.argsort(fragment, kind="stable")
    fragment, direction, weight, segment = (a[order] for a in (fragment, direction, weight, segment))
    axis, hit_tangent = nearest_on_axis_to_ray(groom, origin[fragment], direction, segment)
    surface = seen_surface(axis, hit_tangent, groom.diameters[segment], -direction)
    return GatherHits(fragment, direction, weight.astype(np.float32), segment, axis.astype(np.float32), surface,
                      hit_tangent.astype(np.float32), fibres.strand_of_point[segment].astype(np.int32))


def nearest_on_axis_to_ray(groom: Groom, origin: np.ndarray, direction: np.ndarray, segment: np.ndarray):
    """The point of each ``segment``'s axis nearest the ray origin + s direction (the lines'
    closest approach, clamped to the segment), and the segment's unit axis; (N, 3) each."""
    p0 = groom.points[segment].astype(np.float64)
    axis = groom.points[segment + 1] - p0
    offset = origin - p0
    along_ray, length2 = np.einsum("ij,ij->i", axis, direction), np.einsum("ij,ij->i", axis, axis)
    ray_offset, axis_offset = np.einsum("ij,ij->i", offset, direction), np.einsum("ij,ij->i", axis, offset)
    u = np.clip((axis_offset - along_ray * ray_offset) / np.maximum(length2 - along_ray**2, 1e-30), 0.0, 1.0)
    return p0 + u[:, None] * axis, axis / np.sqrt(np.maximum(length2, 1e-30))[:, None]


def neighbour_rows(fibres: FibreScene, grid: ShadowGrid, hits: GatherHits, light_direction: np.ndarray) -> np.ndarray:
    """(GATHER_ROWS, S) float32 for one light: at each hit, the fibres in front of it and behind
    it in the light's grid, whether its shadow ray toward the light leaves the groom (1) or not
    (0), and its inclination_per_turn2 (shadow_rays.py): what its own shading needs."""
    groom = fibres.groom
    diameter = groom.diameters[hits.segment]
    in_front, behind = look_up_counts(grid, grid.layout.grid_coordinates(hits.axis).T, hits.tangent, diameter)
    blockers = first_blockers(fibres, light_direction, ray_starts(groom, hits.surface, hits.segment))
    turn = inclination_per_turn2(groom, hits.tangent, -np.asarray(light_direction, np.float64), blockers[None],
                                 np.ones((len(blockers), 1), np.float32))
    return np.stack([in_front, behind, (blockers < 0).astype(np.float32), turn]).astype(np.float32)


class GatherRows(eqx.Module):
    """The S fibres the fragments' gather rays meet, a row each in the fragments' pixel order:
    what :func:`gathered_multiple` shades (a direction that meets no fibre is no row: nothing
    is computed for it).

    ``pixel`` and ``weight`` (S,) are those of the fragment that gathers; ``receiver`` (S, 1):
    that fragment lit from the ray's direction omega_k (theta_i its inclination, theta_r the
    fragment's own); ``sender`` (S, L): the fibre met, lit by each light and seen from the
    fragment (theta_r toward -omega_k, (S, 1) as its strand's glint angle), with one part of the
    width (lit_across (S, L, 1)); ``solid_angle`` (S, 1): w_k."""

    pixel: jax.Array
    weight: jax.Array
    receiver: ShadingGeometry
    sender: ShadingGeometry
    solid_angle: jax.Array


def gather_rows(fragment: ShadingGeometry, pixel: np.ndarray, weight: np.ndarray, tangent: np.ndarray, to_camera: np.ndarray,
                to_lights: np.ndarray, hits: GatherHits, rows: np.ndarray) -> GatherRows:
    """The :class:`GatherRows` of F fragments (their ``pixel``, sorted, and ``weight`` (F,), unit
    ``tangent`` and ``to_camera`` (F, 3), their ``fragment`` geometry) under L lights toward
    ``to_lights`` (L, 3), from their ``hits`` and each light's :func:`neighbour_rows` ``rows``
    (L, GATHER_ROWS, S); numpy arrays."""
    f, direction = hits.fragment, np.asarray(hits.direction, np.float32)  # the fragments are in pixel order: so are their rows
    as_array = lambda a: jnp.asarray(np.asarray(a, np.float32))  # noqa: E731
    theta_i, _, phi = angles(jnp.asarray(tangent[f], jnp.float32), jnp.asarray(direction), jnp.asarray(to_camera[f], jnp.float32))
    none = np.zeros((len(f), 1), np.float32)  # what the fragment's single scattering does not use
    receiver = geometry(theta_i[:, None], as_array(np.asarray(fragment.theta_r)[f]), phi[:, None], hair_count=none,
                        strand_random=as_array(np.asarray(fragment.strand_random)[f]), hairs_behind=none,
                        lit_across=(none + 1.0)[..., None], inclination_per_turn2=none)
    toward = jnp.asarray(to_lights, jnp.float32)
    theta_i, theta_r, phi = angles(jnp.asarray(hits.tangent)[:, None], toward[None], -jnp.asarray(direction)[:, None])  # (S, L)
    in_front, behind, lit, turn = (as_array(rows[:, j].T) for j in range(GATHER_ROWS))
    sender = geometry(theta_i, theta_r[:, :1], phi, in_front, strand_random=as_array(strand_random(hits.strand)[:, None]),
                      hairs_behind=behind, lit_across=lit[..., None], inclination_per_turn2=turn)  # toward the fragment: one theta_r for all lights
    as_numpy = lambda g: jax.tree.map(np.asarray, g)  # noqa: E731
    return GatherRows(np.asarray(pixel)[f].astype(np.int32), np.asarray(weight)[f].astype(np.float32), as_numpy(receiver),
                      as_numpy(sender), np.asarray(hits.solid_angle, np.float32)[:, None])


def gathered_multiple(shader, params, rows: GatherRows, table=None):
    """Each row's term of L_multiple (module docstring), channels first (3, S, L): the neighbour's
    radiance (its single and multiple scattering, shader.radiance) scattered by the fragment
    toward the camera, w_k S_f(omega_k, omega_r) cos(theta_k) L_l(hit_k, -omega_k)."""
    receiver = shader.single_scattering(params, rows.receiver) * rows.receiver.cos_theta_i  # (3, S, 1)
    arriving = shader.radiance(params, rows.sender, table)  # (3, S, L)
    return receiver * arriving * rows.solid_angle
