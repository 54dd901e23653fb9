"""Probe: the exact light transport of rung 4's slab as a volume, by Monte Carlo (not the renderer).

The slab of bench_transport.py's rung 4 (parallel vertical fibres at uniformly random places) is,
to a photon, a medium whose crossing rate along a direction d is sigma sqrt(1 - d_y^2) (sigma: the
fibres crossed per unit length across them) and whose collisions scatter by the h-averaged fibre
function S (afhfit's research shader, rung 0: Mitsuba's within 0.5%), per unit solid angle of the
new direction. Photons enter its face, walk, and at every collision send S T_camera toward a random
pixel of the camera (next-event estimation), tallied by the collision's order. The multiple
scattering (orders >= 2) is then the transport Dual Scattering approximates, without its
approximations but with the fibres' positions uncorrelated (no hot spot: the single scattering
under a light beside the camera comes out low, as a check).

S is tabulated on 1-degree cells of (theta_i, theta_r, phi) and taken constant in each: sampled
by its channel sum, each channel weighted by its share.

    python benchmarks/probe_slab_montecarlo.py --set userstudy --photons 400000
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_transport import ROOT, SLAB_THICKNESS, research_preset, slab_scene  # noqa: E402

CELLS_THETA, CELLS_PHI = 180, 360  # theta_r, phi cells of 1 degree
INCLINATIONS = 181  # theta_i from -90 to 90 degrees, 1 degree apart (nearest)


def fibre_table(preset) -> np.ndarray:
    """(INCLINATIONS, CELLS_THETA, CELLS_PHI, 3): S cos(theta_r) domega_r = S cos^2(theta_r) dtheta
    dphi, the energy into each cell of outgoing directions for light from each inclination.

    S is Mitsuba's (normalised over the light's directions, research.py); a fibre of width d lit
    by irradiance E intercepts E d cos(theta_i) and sends out L_r d cos(theta_r) domega_r with
    L_r = S cos(theta_i) E, so this is what a photon keeps (its sum over cells ~ the h-averaged A_p)."""
    import afhfit

    theta_r = (np.arange(CELLS_THETA) + 0.5) * math.pi / CELLS_THETA - math.pi / 2
    phi = (np.arange(CELLS_PHI) + 0.5) * 2 * math.pi / CELLS_PHI - math.pi
    cell = (math.pi / CELLS_THETA) * (2 * math.pi / CELLS_PHI)
    rows = []
    for theta_i in np.radians(np.linspace(-90, 90, INCLINATIONS)).clip(-1.5699, 1.5699):
        s = np.asarray(afhfit.scattering(preset, np.float32(theta_i), theta_r[:, None], phi[None, :]), np.float64)
        rows.append(s * (np.cos(theta_r)[:, None, None] ** 2 * cell))
    return np.stack(rows).astype(np.float32)


def angles(d):
    """(theta, phi) of unit directions d (..., 3) about the fibres' axis: -y, root to tip (slab_groom
    runs its points down), so theta > 0 toward the tips; phi's sign is immaterial (the h-averaged S
    is even in phi)."""
    return np.arcsin(np.clip(-d[..., 1], -1, 1)), np.arctan2(d[..., 0], d[..., 2])


def cell_of(theta_i, theta_r, phi):
    i = np.clip(np.rint(np.degrees(theta_i) + 90).astype(np.int64), 0, INCLINATIONS - 1)
    t = np.clip(((theta_r + math.pi / 2) / math.pi * CELLS_THETA).astype(np.int64), 0, CELLS_THETA - 1)
    p = np.mod(((phi + math.pi) / (2 * math.pi) * CELLS_PHI).astype(np.int64), CELLS_PHI)
    return i, t, p


def transport(table, light_direction, irradiance, camera_directions, sigma, depth, photons, rng, orders=400):
    """Mean image radiance (3,) per scattering order, by the walk described in the module docstring."""
    flat = table.reshape(INCLINATIONS, -1, 3)
    total = flat.sum(-1)  # channel sums, sampled by
    albedo = total.sum(-1)  # (INCLINATIONS,)
    cdf = np.cumsum(total, axis=1) / np.maximum(albedo[:, None], 1e-30)
    cells = cdf.shape[1]
    stacked = (cdf + np.arange(INCLINATIONS)[:, None]).ravel()  # each row's CDF offset by its index: one sorted array
    d = np.tile(light_direction, (photons, 1))
    z = np.zeros(photons)
    weight = np.ones((photons, 3))
    turned = np.zeros(photons, np.int64)  # the photon's scatterings so far into the back half (|phi| < pi/2)
    tallies = np.zeros((orders, 3, 3))  # order, min(turned, 2), channel
    for order in range(orders):
        rate = sigma * np.sqrt(np.maximum(1 - d[:, 1] ** 2, 1e-12))
        z = z + d[:, 2] * rng.exponential(size=len(z)) / rate
        inside = (z < 0) & (z > -depth)
        d, z, weight, turned = d[inside], z[inside], weight[inside], turned[inside]
        if not len(z):
            break
        theta_i, phi_i = angles(-d)
        # next event toward a random pixel
        c = camera_directions[rng.integers(len(camera_directions), size=len(z))]
        theta_c, phi_c = angles(c)
        i, t, p = cell_of(theta_i, theta_c, np.mod(phi_c - phi_i + math.pi, 2 * math.pi) - math.pi)
        # a collision density c = sigma(d) L shows the camera sigma(c) int K L domega with K = S cos(theta_i):
        # per collision S cos(theta_c), the crossing rates' cosines cancelling K's
        s_camera = table[i, t, p] / (np.cos(theta_c) * (math.pi / CELLS_THETA) * (2 * math.pi / CELLS_PHI))[:, None]
        to_camera = np.exp(-sigma * np.cos(theta_c) * -z / c[:, 2])
        seen = weight * s_camera * (to_camera / c[:, 2])[:, None]
        for k in range(3):
            tallies[order, k] = np.sum(seen[np.minimum(turned, 2) == k], axis=0)
        # scatter
        row = i
        flat_cell = np.searchsorted(stacked, row + rng.uniform(size=len(z))) - row * cells
        flat_cell = np.clip(flat_cell, 0, cells - 1)
        shares = flat[row, flat_cell] / np.maximum(total[row, flat_cell], 1e-30)[:, None]
        weight = weight * shares * albedo[row][:, None]
        t, p = np.divmod(flat_cell, CELLS_PHI)
        theta_o = (t + rng.uniform(size=len(t))) * math.pi / CELLS_THETA - math.pi / 2
        phi = (p + rng.uniform(size=len(t))) * 2 * math.pi / CELLS_PHI - math.pi
        turned = turned + (np.abs(phi) < math.pi / 2)
        phi_o = phi_i + phi
        d = np.stack([np.cos(theta_o) * np.sin(phi_o), -np.sin(theta_o), np.cos(theta_o) * np.cos(phi_o)], -1)
        # Russian roulette on the weight
        strength = weight.max(1)
        survive = np.minimum(strength / 0.05, 1.0)
        keep = rng.uniform(size=len(strength)) < survive
        d, z, weight, turned = d[keep], z[keep], weight[keep] / survive[keep][:, None], turned[keep]
    return tallies * (abs(light_direction[2]) * irradiance) / photons


def main(argv=None) -> int:
    from afhfit.render.camera import ray_directions

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="userstudy")
    parser.add_argument("--photons", type=int, default=200000)
    parser.add_argument("--density", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--table", type=Path, help="a .npy file to keep the tabulated S in (made if missing)")
    args = parser.parse_args(argv)
    bsdf = json.loads((ROOT / "reference_images" / args.set / "settings.json").read_text())["bsdf"]
    start = time.perf_counter()
    if args.table and args.table.exists():
        table = np.load(args.table)
    else:
        table = fibre_table(research_preset(bsdf))
        if args.table:
            np.save(args.table, table)
    print(f"table {time.perf_counter() - start:.1f} s, albedo at theta_i 0: {table[90].sum((0, 1))}")
    scene, _ = slab_scene(96, args.density)
    camera = scene.camera
    y, x = np.mgrid[0:camera.height, 0:camera.width] + 0.5
    toward_camera = -ray_directions(camera, x.ravel(), y.ravel())
    rng = np.random.default_rng(args.seed)
    rows = {}
    for light in scene.lights:
        start = time.perf_counter()
        tallies = transport(table, np.asarray(light.direction, np.float64), np.asarray(light.irradiance, np.float64),
                            toward_camera, args.density, SLAB_THICKNESS, args.photons, rng)
        single, multiple = tallies[0].sum(0), tallies[1:].sum((0, 1))
        by_turns = tallies[1:].sum(0).mean(-1)
        rows[light.name] = {"single": single.mean(), "multiple": multiple.mean(), "second": tallies[1].sum(0).mean(),
                            "forward_only": by_turns[0], "turned_once": by_turns[1], "turned_more": by_turns[2],
                            "seconds": time.perf_counter() - start}
        print(f"{light.name:11s} single {single.mean():.5f} multiple {multiple.mean():.5f} "
              f"(order 2 {tallies[1].sum(0).mean():.5f}; never turned {by_turns[0]:.5f}, once {by_turns[1]:.5f}, "
              f"more {by_turns[2]:.5f}) {time.perf_counter() - start:.1f} s")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
