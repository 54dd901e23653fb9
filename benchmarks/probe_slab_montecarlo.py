"""Probe: rung 4's slab as a volume, its light transport by Monte Carlo (not part of the renderer).

The slab of bench_transport.py's rung 4 (parallel vertical fibres at uniformly random places) is,
to a photon, a medium whose crossing rate along a unit direction d is sigma sqrt(1 - d_y^2)
(sigma: the fibres crossed per unit length across them) and whose collisions scatter by the
h-averaged fibre function S of afhfit's research shader (rung 0: Mitsuba's within 0.5%).
Photons enter the slab's face, walk, and at every collision send their share toward a random
pixel of the camera (next-event estimation), tallied by the collision's order, by its depth (the
hairs toward the light, bench_transport's bins) and by whether the photon was ever scattered into
the back half (|phi| < pi/2) before. Orders >= 2 are the multiple scattering Dual Scattering
approximates, here without its approximations; the fibres' positions are uncorrelated (no hot
spot), so the single scattering under a light beside the camera comes out low, as a check.

Measure (a fibre of width d lit by irradiance E intercepts E d cos(theta_i) and sends out
L_r d cos(theta_r) domega_r with L_r = S cos(theta_i) E; S is Mitsuba's, normalised over the
light's directions): a collision scatters into domega_r the share S cos(theta_r) domega_r
(summed: ~ the h-averaged attenuation), and shows the camera S cos(theta_c) per collision
(a collision density c = sigma(d) L shows it sigma(camera) int S cos(theta_i) L domega, the
crossing rates' cosines cancelling). S is tabulated on 1-degree cells of (theta_i, theta_r, phi),
constant in each, sampled by its channel sum with each channel weighted by its share.

Beside the image it prints, per light, collision densities next to the Dual Scattering quantities
that stand for them: the scattered light meeting fibres at the face travelling out against A_b / t,
the fibres it crosses per fibre of the light's depth (a two-stream's diffusivity), and the
forward-only light by depth against T_f's Poisson average.

    python benchmarks/probe_slab_montecarlo.py --set userstudy           # ~1 min (the table) + 5 s a light
    python benchmarks/probe_slab_montecarlo.py --set brown --on-cone      # intermediate bounces kept on the cone
    python benchmarks/probe_slab_montecarlo.py --set brown --window-test  # forward-only light as Dual Scattering sees it
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_transport import SLAB_THICKNESS, research_preset, set_bsdf, slab_scene  # noqa: E402

DEPTH_EDGES = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, math.inf)  # hairs toward the light (bench_transport's bins)
CELLS_THETA, CELLS_PHI = 180, 360  # theta_r, phi cells of 1 degree
INCLINATIONS = 181  # theta_i from -90 to 90 degrees, 1 degree apart (nearest)
INCLINATION_ANGLES = np.radians(np.linspace(-90, 90, INCLINATIONS)).clip(-1.5699, 1.5699)  # S is finite off grazing
CELL = (math.pi / CELLS_THETA) * (2 * math.pi / CELLS_PHI)
SURVIVAL = 0.05  # Russian roulette below this weight
NEAR_FACE = 0.5  # hairs toward the light within which a collision counts as at the face
DENSITY_STEP = 0.25  # hairs toward the light per bin of the forward-only light's collision density
# forward-only light seen from the light's azimuth / spread over pi about it / at the light's inclination / as it came
WINDOWS = ("straight", "window", "on_cone", "actual")


def fibre_table(preset) -> np.ndarray:
    """(INCLINATIONS, CELLS_THETA, CELLS_PHI, 3): S cos^2(theta_r) dtheta dphi = S cos(theta_r)
    domega_r, the share a collision with light from each inclination scatters into each cell."""
    import afhfit

    theta_r = (np.arange(CELLS_THETA) + 0.5) * math.pi / CELLS_THETA - math.pi / 2
    phi = (np.arange(CELLS_PHI) + 0.5) * 2 * math.pi / CELLS_PHI - math.pi
    rows = []
    for theta_i in INCLINATION_ANGLES:
        s = np.asarray(afhfit.scattering(preset, np.float32(theta_i), theta_r[:, None], phi[None, :]), np.float64)
        rows.append(s * (np.cos(theta_r)[:, None, None] ** 2 * CELL))
    return np.stack(rows).astype(np.float32)


def angles(d):
    """(theta, phi) of unit directions d (..., 3) about the fibres' axis, -y (slab_groom runs its
    points down, root to tip: theta > 0 toward the tips); phi's sign is immaterial (the
    h-averaged S is even in phi)."""
    return np.arcsin(np.clip(-d[..., 1], -1, 1)), np.arctan2(d[..., 0], d[..., 2])


def cell_of(theta_i, theta_r, phi):
    """Table indices (nearest inclination, the cells holding theta_r and phi in [-pi, pi))."""
    i = np.clip(np.rint(np.degrees(theta_i) + 90).astype(np.int64), 0, INCLINATIONS - 1)
    t = np.clip(((theta_r + math.pi / 2) / math.pi * CELLS_THETA).astype(np.int64), 0, CELLS_THETA - 1)
    p = np.mod(((phi + math.pi) / (2 * math.pi) * CELLS_PHI).astype(np.int64), CELLS_PHI)
    return i, t, p


def hairs_per_depth(light_direction, sigma) -> float:
    """The fibres the light's unscattered ray crosses per unit of the slab's depth (z)."""
    return sigma * math.sqrt(1 - light_direction[1] ** 2) / abs(light_direction[2])


def wrapped(phi):
    """phi in [-pi, pi)."""
    return np.mod(phi + math.pi, 2 * math.pi) - math.pi


@dataclasses.dataclass
class Tallies:
    """Mean image radiance (3 channels) the walk gives, by what made it."""

    by_order: np.ndarray  # (orders, 3)
    by_depth: np.ndarray  # (depth bins, 2, 3): orders >= 2, never turned / turned before
    windows: dict  # WINDOWS -> (depth bins, 3): the forward-only light's, seen from each assumed direction
    # collision weight per photon (not image radiance): scattered light at the face travelling out / in,
    # the forward-only light per DENSITY_STEP of depth, and the outward light's crossings of the
    # plane at NEAR_FACE / 2 (sum of weight x fibres crossed per fibre of the light's depth, sum of weight)
    near_face: np.ndarray  # (2, 3)
    forward_density: np.ndarray  # (bins, 3), per unit of the hairs toward the light
    outward_crossings: np.ndarray  # (2, 3)

    @property
    def single(self):
        return self.by_order[0]

    @property
    def multiple(self):
        return self.by_order[1:].sum(0)


def transport(table, light_direction, irradiance, camera_directions, sigma, depth, photons, rng,
              orders=400, on_cone=False, window_test=False) -> Tallies:
    """The walk of the module docstring; ``on_cone`` keeps every scattering's travel inclination
    (the azimuth-only transport of a cone-preserving model) but for the camera's; ``window_test``
    also shows the camera each forward-only photon's collision as if the photon came from the
    light's azimuth, or from anywhere within pi/2 of it (Dual Scattering's N^G window), at its own
    inclination."""
    flat = table.reshape(INCLINATIONS, -1, 3)
    total = flat.sum(-1)  # channel sums, sampled by
    albedo = total.sum(-1)
    cdf = np.cumsum(total, axis=1) / np.maximum(albedo[:, None], 1e-30)
    cells = cdf.shape[1]
    # On the cone a photon keeps theta, so it keeps the h-averaged attenuation A, int S cos(theta_i)
    # domega_r, not int S cos(theta_r) domega_r = A <cos theta_r> / cos theta_i (> A toward grazing,
    # where the lobe leans toward the normal plane: kept at theta, the weights would grow without bound).
    theta_cells = (np.arange(CELLS_THETA) + 0.5) * math.pi / CELLS_THETA - math.pi / 2
    cone_albedo = (total.reshape(INCLINATIONS, CELLS_THETA, CELLS_PHI) / np.cos(theta_cells)[:, None]).sum((1, 2)) * np.cos(INCLINATION_ANGLES)
    stacked = (cdf + np.arange(INCLINATIONS)[:, None]).ravel()  # each row's CDF offset by its index: one sorted array
    light_rate = hairs_per_depth(light_direction, sigma)
    phi_light = math.atan2(-light_direction[0], -light_direction[2])
    d = np.tile(light_direction, (photons, 1))
    z = np.zeros(photons)
    weight = np.ones((photons, 3))
    turned = np.zeros(photons, bool)  # scattered into the back half before
    bins = len(DEPTH_EDGES) - 1
    out = Tallies(np.zeros((orders, 3)), np.zeros((bins, 2, 3)), {key: np.zeros((bins, 3)) for key in WINDOWS},
                  np.zeros((2, 3)), np.zeros((int(depth * light_rate / DENSITY_STEP) + 1, 3)), np.zeros((2, 3)))

    def seen_from(theta_i, phi_i, theta_c, phi_c, to_camera):
        i, t, p = cell_of(theta_i, theta_c, wrapped(phi_c - phi_i))
        return i, weight * (table[i, t, p] / (np.cos(theta_c) * CELL)[:, None]) * to_camera[:, None]  # S cos(theta_c)

    for order in range(orders):
        rate = sigma * np.sqrt(np.maximum(1 - d[:, 1] ** 2, 1e-12))
        start, z = z, z + d[:, 2] * rng.exponential(size=len(z)) / rate
        if order:
            plane = -NEAR_FACE / 2 / light_rate
            crossing = (d[:, 2] > 0) & (start < plane) & (z > plane)
            crossed = rate / np.abs(d[:, 2]) / light_rate  # fibres per fibre of the light's depth
            out.outward_crossings += [(weight[crossing] * crossed[crossing, None]).sum(0), weight[crossing].sum(0)]
        inside = (z < 0) & (z > -depth)
        d, z, weight, turned = d[inside], z[inside], weight[inside], turned[inside]
        if not len(z):
            break
        theta_i, phi_i = angles(-d)
        c = camera_directions[rng.integers(len(camera_directions), size=len(z))]
        theta_c, phi_c = angles(c)
        to_camera = np.exp(-sigma * np.cos(theta_c) * -z / c[:, 2]) / c[:, 2]  # per unit depth seen
        row, seen = seen_from(theta_i, phi_i, theta_c, phi_c, to_camera)
        out.by_order[order] = seen.sum(0)
        if order:
            hairs = -z * light_rate
            near = hairs < NEAR_FACE
            out.near_face += [weight[near & (d[:, 2] > 0)].sum(0), weight[near & (d[:, 2] < 0)].sum(0)]
            np.add.at(out.forward_density, (hairs[~turned] / DENSITY_STEP).astype(np.int64), weight[~turned] / DENSITY_STEP)
            depth_bin = np.searchsorted(DEPTH_EDGES, hairs, side="right") - 1
            np.add.at(out.by_depth, (depth_bin, turned.astype(np.int64)), seen)
            if window_test:
                forward = ~turned
                for key, spread in (("straight", 0.0), ("window", math.pi / 2)):
                    phi_in = phi_light + rng.uniform(-spread, spread, size=len(z))
                    np.add.at(out.windows[key], depth_bin[forward], seen_from(theta_i, phi_in, theta_c, phi_c, to_camera)[1][forward])
                theta_light = np.full(len(z), angles(-light_direction)[0])
                np.add.at(out.windows["on_cone"], depth_bin[forward], seen_from(theta_light, phi_i, theta_c, phi_c, to_camera)[1][forward])
                np.add.at(out.windows["actual"], depth_bin[forward], seen[forward])
        # scatter: a cell by the row's channel sum, each channel weighted by its share
        cell = np.clip(np.searchsorted(stacked, row + rng.uniform(size=len(z))) - row * cells, 0, cells - 1)
        weight = weight * (flat[row, cell] / np.maximum(total[row, cell], 1e-30)[:, None]) * (cone_albedo if on_cone else albedo)[row][:, None]
        t, p = np.divmod(cell, CELLS_PHI)
        theta_o = -theta_i if on_cone else (t + rng.uniform(size=len(t))) * math.pi / CELLS_THETA - math.pi / 2
        phi = (p + rng.uniform(size=len(t))) * 2 * math.pi / CELLS_PHI - math.pi
        turned = turned | (np.abs(phi) < math.pi / 2)
        phi_o = phi_i + phi
        d = np.stack([np.cos(theta_o) * np.sin(phi_o), -np.sin(theta_o), np.cos(theta_o) * np.cos(phi_o)], -1)
        survive = np.minimum(weight.max(1) / SURVIVAL, 1.0)
        keep = rng.uniform(size=len(z)) < survive
        d, z, weight, turned = d[keep], z[keep], weight[keep] / survive[keep][:, None], turned[keep]
    scale = abs(light_direction[2]) * irradiance / photons  # photons stand for the flux through the face
    out.by_order *= scale
    out.by_depth *= scale
    out.near_face /= photons
    out.forward_density /= photons
    for key in WINDOWS:
        out.windows[key] *= scale
    return out


def main(argv=None) -> int:
    from afhfit.render.camera import ray_directions

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="userstudy")
    parser.add_argument("--photons", type=int, default=400000)
    parser.add_argument("--density", type=float, default=60.0, help="fibres crossed per unit length (rung 4's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--table", type=Path, help="a .npy file to keep the tabulated S in (made if missing)")
    parser.add_argument("--on-cone", action="store_true", help="keep the travel inclination at every scattering but the camera's")
    parser.add_argument("--window-test", action="store_true", help="the forward-only light seen as from the light / the N^G window")
    parser.add_argument("--out", type=Path, help="a JSON file for the numbers")
    args = parser.parse_args(argv)
    bsdf = set_bsdf(args.set)
    start = time.perf_counter()
    if args.table and args.table.exists():
        table = np.load(args.table)
    else:
        table = fibre_table(research_preset(bsdf))
        if args.table:
            np.save(args.table, table)
    print(f"{args.set}: S tabulated in {time.perf_counter() - start:.1f} s")
    scene, _ = slab_scene(96, args.density)
    y, x = np.mgrid[0:scene.camera.height, 0:scene.camera.width] + 0.5
    toward_camera = -ray_directions(scene.camera, x.ravel(), y.ravel())
    rng = np.random.default_rng(args.seed)
    dual_scattering = dual_scattering_of(bsdf)
    rows = {}
    for light in scene.lights:
        start = time.perf_counter()
        out = transport(table, np.asarray(light.direction, np.float64), np.asarray(light.irradiance, np.float64),
                        toward_camera, args.density, SLAB_THICKNESS, args.photons, rng, on_cone=args.on_cone,
                        window_test=args.window_test)
        mean = lambda x: float(np.mean(x))
        row = rows[light.name] = {
            "single": mean(out.single), "multiple": mean(out.multiple), "order_2": mean(out.by_order[1]),
            "multiple_by_depth": out.by_depth.sum(1).mean(-1).tolist(),
            "never_turned_by_depth": out.by_depth[:, 0].mean(-1).tolist(), "seconds": time.perf_counter() - start}
        print(f"{light.name:11s} single {row['single']:.5f} multiple {row['multiple']:.5f} (order 2 {row['order_2']:.5f}) "
              f"{row['seconds']:.1f} s\n    multiple by depth {' '.join(f'{v:.5f}' for v in row['multiple_by_depth'])}"
              f"\n    never turned      {' '.join(f'{v:.5f}' for v in row['never_turned_by_depth'])}")
        if args.window_test:
            actual = out.windows["actual"].mean(-1)
            for key in ("straight", "window", "on_cone"):
                row[f"{key}_over_actual"] = (out.windows[key].mean(-1) / np.maximum(actual, 1e-30)).tolist()
                print(f"    forward-only seen from {key:8s} / as it came: "
                      + " ".join(f"{v:.2f}" for v in row[f"{key}_over_actual"][:3]))
        row.update(against_dual_scattering(out, dual_scattering, np.asarray(light.direction, np.float64), args.density))
        print(f"    at the face, out / in (per unscattered collision): {np.round(row['face_out'], 3)} / "
              f"{np.round(row['face_in'], 3)}; A_b / t {np.round(row['A_b_over_t'], 3)}; the outward light "
              f"crosses {np.round(row['outward_crossings_per_fibre'], 2)} fibres per fibre of depth\n"
              "    forward-only collision density / T_f's Poisson average at n "
              + ", ".join(f"{n:g}: {np.round(r, 2)}" for n, r in zip(row["forward_density_at"], row["forward_density_over_T_f"])))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))
    return 0


def dual_scattering_of(bsdf: dict):
    """Dual Scattering's tables (dual_scattering.DualScatteringTable) of the research preset of ``bsdf``."""
    import afhfit.shading.dual_scattering as ds
    from afhfit.shading.research import lobe_energies

    return ds.dual_scattering_table(lobe_energies(research_preset(bsdf).params))


def against_dual_scattering(out: Tallies, table, light_direction, sigma) -> dict:
    """The walk's collision densities beside the Dual Scattering quantities that stand for them, per
    channel, at the light's inclination: the light coming back out at the face against A_b / t
    (what A_b returns before the point's own fibre passes it on, with m = the slab's depth in the
    light's hairs), and the forward-only light against T_f's Poisson average
    exp(-n (1 - a_f)) - exp(-n)."""
    import jax.numpy as jnp

    import afhfit.shading.dual_scattering as ds

    at = ds.lookup(table, jnp.asarray(angles(-light_direction)[0]))
    light_rate = hairs_per_depth(light_direction, sigma)
    a_b_over_t = np.asarray(ds.attenuation_behind(at, jnp.asarray(SLAB_THICKNESS * light_rate))) / np.asarray(at.volume.passed)
    unscattered = 1.0 - math.exp(-NEAR_FACE)  # collisions within NEAR_FACE per photon before any scattering
    at_n = [b for b in (1, 8, 16, 30, 50) if b < len(out.forward_density)]
    n = (np.asarray(at_n) + 0.5) * DENSITY_STEP
    a_f = np.asarray(at.a_f)
    poisson = np.exp(-n[:, None] * (1 - a_f)) - np.exp(-n)[:, None]
    return {"face_out": (out.near_face[0] / unscattered).tolist(), "face_in": (out.near_face[1] / unscattered).tolist(),
            "A_b_over_t": a_b_over_t.tolist(),
            "outward_crossings_per_fibre": (out.outward_crossings[0] / np.maximum(out.outward_crossings[1], 1e-30)).tolist(),
            "forward_density_at": n.tolist(), "forward_density_over_T_f": (out.forward_density[at_n] / poisson).tolist()}


if __name__ == "__main__":
    sys.exit(main())
