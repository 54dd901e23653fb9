"""Hair counts toward a light: analytic cases and brute-force ray counting on a small groom."""

import numpy as np
import pytest

from afhfit.groom.strands import Groom
from afhfit.render.shadows import grid_layout, hair_counts, light_frame

LIGHT = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])


def strands(points: np.ndarray, diameter: float) -> Groom:
    """A groom from (S, n, 3) points, n per strand."""
    s, n, _ = points.shape
    return Groom(points.reshape(-1, 3).astype(np.float32), np.full(s * n, diameter, np.float32),
                 np.arange(0, s * n + 1, n))


def points_on(groom: Groom, count: int, rng):
    """Random points on the groom's segments: positions, unit tangents, strand ids."""
    p0, p1, _, _, strand = groom.segments()
    k = rng.integers(0, len(p0), count)
    t = rng.uniform(0.05, 0.95, (count, 1))
    axis = (p1[k] - p0[k]).astype(np.float64)
    return p0[k] + t * axis, axis / np.linalg.norm(axis, axis=1, keepdims=True), strand[k]


def wavy_groom(n_strands=1200, n_points=6, diameter=0.006, seed=0) -> Groom:
    """Gently curved strands hanging down through a unit box."""
    rng = np.random.default_rng(seed)
    roots = rng.uniform(-0.5, 0.5, (n_strands, 3)) * [1, 0, 1] + [0, 0.5, 0]
    down = np.array([0, -1.0, 0]) + rng.normal(0, 0.3, (n_strands, 3))
    down /= np.linalg.norm(down, axis=1, keepdims=True)
    bend = rng.normal(0, 0.2, (n_strands, 3))
    s = np.linspace(0, 1, n_points)[None, :, None]
    return strands(roots[:, None] + s * down[:, None] + s**2 * bend[:, None], diameter)


def brute_force_counts(groom: Groom, points, own, footprint: float, rays: int, rng, behind=False) -> np.ndarray:
    """Mean number of other strands crossed by ``rays`` rays toward the light (``behind``: away
    from it), started at points
    spread uniformly over a ``footprint``-wide square across the light around each point.

    A ray parallel to the light is a point in light space (u, v); it crosses a fibre where its
    distance to the fibre's projected axis is within the radius, at a depth before the start.
    """
    frame = light_frame(LIGHT)
    p0, p1, d0, d1, strand = groom.segments()
    a, b, q = p0 @ frame.T, p1 @ frame.T, np.asarray(points) @ frame.T
    ab = b[:, :2] - a[:, :2]
    length2 = np.maximum(np.sum(ab**2, axis=1), 1e-20)
    n_points_per_strand = np.diff(groom.offsets)[0] - 1
    counts = np.zeros(len(q))
    for f in range(len(q)):
        origins = q[f, :2] + rng.uniform(-0.5, 0.5, (rays, 2)) * footprint
        s = np.clip(np.einsum("rgk,gk->rg", origins[:, None, :] - a[None, :, :2], ab) / length2, 0, 1)
        closest = a[None, :, :2] + s[..., None] * ab[None]
        distance = np.linalg.norm(origins[:, None, :] - closest, axis=2)
        depth = a[None, :, 2] + s * (b[None, :, 2] - a[None, :, 2])
        side = (depth > q[f, 2]) if behind else (depth < q[f, 2])
        hit = (distance <= 0.5 * (d0 + s * (d1 - d0))) & side & (strand != own[f])[None]
        counts[f] = hit.reshape(rays, -1, n_points_per_strand).any(axis=2).sum(axis=1).mean()
    return counts


def test_a_lone_fibre_does_not_shadow_itself():
    # what is left of the own fibre comes from depositing it in pieces half a cell long: it
    # scales with diameter / cell, about 0.25 here as in the wig
    rng = np.random.default_rng(3)
    for direction in rng.normal(size=(8, 3)):  # straight fibres at various angles to the light
        axis = direction / np.linalg.norm(direction)
        groom = strands(np.linspace(-0.5, 0.5, 9)[None, :, None] * axis, 0.004)
        position, tangent, _ = points_on(groom, 100, rng)
        for counts in hair_counts(groom, LIGHT, 64, position, tangent, np.full(100, 0.004)):  # in front, behind
            assert counts.mean() < 0.02 and counts.max() < 0.15, (counts.mean(), counts.max())


def test_a_sheet_of_fibres_hides_its_coverage_fraction():
    # parallel fibres 0.01 apart with diameter 0.004 in the plane z = 0: a ray crosses 0.4 of one
    light = np.array([0.0, 0.0, -1.0])
    x = np.arange(-0.5, 0.5, 0.01)
    sheet = np.stack([np.stack([np.full(2, xi), [-0.5, 0.5], np.zeros(2)], axis=1) for xi in x])
    behind = np.stack([np.array([[-0.3, -0.3, -0.2], [0.3, 0.3, -0.2]])])  # a fibre behind the sheet
    groom = strands(np.concatenate([sheet, behind]), 0.004)
    t = np.linspace(0.2, 0.8, 30)[:, None]
    position = np.array([-0.3, -0.3, -0.2]) + t * np.array([0.6, 0.6, 0.0])
    tangent = np.broadcast_to(np.array([1.0, 1.0, 0.0]) / np.sqrt(2), position.shape)
    counts, behind = hair_counts(groom, light, 32, position, tangent, np.full(30, 0.004))
    assert behind.max() < 0.05  # nothing beyond the last fibre
    # a cell holds 3 or 4 of the fibres (3.15 on average): single lookups alias, their mean does not
    assert counts.mean() == pytest.approx(0.4, rel=0.05)
    assert np.all((counts > 0.3) & (counts < 0.55))


@pytest.mark.parametrize("behind", [False, True])
def test_counts_match_brute_force_ray_counting(behind):
    rng = np.random.default_rng(1)
    groom = wavy_groom()
    resolution = 64
    position, tangent, own = points_on(groom, 60, rng)
    counts = hair_counts(groom, LIGHT, resolution, position, tangent, np.full(60, 0.006))[int(behind)]
    # the grid estimates the mean over a cell-wide bundle of rays, so that is what is counted
    cell = grid_layout(groom, LIGHT, resolution).cell
    truth = brute_force_counts(groom, position, own, footprint=cell, rays=128, rng=rng, behind=behind)
    relative_error = np.abs(counts - truth).sum() / truth.sum()
    assert truth.mean() > 2.0  # deep enough to mean something
    assert relative_error <= 0.10, relative_error
