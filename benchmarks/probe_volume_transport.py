"""Probe: multiple scattering as radiative transfer through the groom's fibre density, against Mitsuba.

Not part of afhfit's renderer: a measurement of what a volumetric model of the multiple scattering
would give, where Dual Scattering's count along the straight path to the light starves the hair
deep behind other hair (bench_transport.py, rung 3's multiple_by_depth). With the material known
(the research preset at a reference set's Mitsuba parameters), it solves the transport of the
light scattered at least once on a voxel grid and gathers it at afhfit's visible fragments:

- the grid holds, per voxel of size h, the fibres' projected area per volume rho = sum l d / h^3
  and their mean axis t (the leading eigenvector of the length-weighted <t t^T>, whose share of
  the trace says how aligned they are); a ray of direction w crosses sigma(w) = rho sin(w, t)
  fibres per unit length (render/shadows.py deposits the same area along the light);
- discrete ordinates: radiance I_k in K directions d_k (a Fibonacci sphere, weight 4 pi / K each),
  marched along each direction with the step characteristic of dI/ds = -sigma I + q (the exit
  radiance of a cell carries on; the cell's average scatters and is gathered), light from
  outside none;
- hair keeps the travel component along its axis: a fibre scatters light travelling along d into
  the cone d' . t = d . t, spread by a Gaussian of width BETA in d' . t, and around the axis as its
  own azimuthal energy E(theta_i, phi) = int S cos(theta_r) dtheta_r says (from the shader itself;
  int E dphi = a_f + a_b, the table's); --isotropic spreads the same energies evenly over the
  sphere instead;
- the first scattering is of the unscattered beam, its power removed cell by cell (cell-averaged:
  a surface cell is optically thick, 10-25 fibres, and its centre would see e^-5 of the light);
  source iteration to a relative change of 2e-3;
- at a fragment, L = sum_k S(-d_k -> camera) cos(theta_k) I_k (4 pi / K), the renderer's convention.

    python benchmarks/probe_volume_transport.py [--set userstudy] [--slab | --sparse] [--grid 72] [--directions 96]
        [--lights low_right,front] [--isotropic]

Measured (2026-12-24, 2-core CPU, 30-45 s a light at 72 cells): on the bundled wigs the probe's
multiple scattering is flat in depth, as Mitsuba's is (blond, n >= 100: 0.31-1.04x Mitsuba's,
where Dual Scattering gives 0.00-0.28x), but short near the surface, where a cell holds 10-25
fibres and the light scatters in its first few: 0.34-0.52x over the image under the lights from
the front and side (--isotropic: 0.79x under front, 0.59x under low_right), closing slowly with
the grid (blond low_right 0.50 / 0.56x at 72 / 100 cells). Not a renderer's term yet: it depends
on the material (a fit would solve or tabulate it per iteration) and costs minutes per scene.
Known simplifications: the cone's Gaussian is in d' . t, not in angle, so it spreads light nearly
along the fibres over a wider angle than the lobes do; no cuticle tilt; one mean axis per voxel.

Prints per light afhfit's and the probe's multiple scattering against Mitsuba's (full - direct),
whole and per depth bin (bench_transport.COUNT_EDGES), the appearance error with each, and with
the probe's on the 4x4 blocks of at least --hybrid-from hairs toward the light, afhfit's elsewhere.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_transport as bt  # noqa: E402

import afhfit  # noqa: E402
from afhfit.fit.report import appearance_error  # noqa: E402
from afhfit.fit.residuals import box_downsample, coarse_mask  # noqa: E402
from afhfit.groom import load_groom  # noqa: E402
from afhfit.io.images import read_reference  # noqa: E402
from afhfit.render import prepare_scene  # noqa: E402
from afhfit.render.camera import direction_to_camera  # noqa: E402
from afhfit.render.fragments import visible_fragments  # noqa: E402
from afhfit.render.geometry import shading_geometry  # noqa: E402
from afhfit.shading import shader_for  # noqa: E402

BETA = 0.3  # the cone's spread in d' . t per scattering (the lobes' longitudinal widths, about)
AXES = 48  # fibre axes a voxel's mean axis is rounded to (one phase matrix each; 400 changed nothing)
AZIMUTHS = 72  # bins of the azimuthal energy E(theta_i, phi)
TOLERANCE = 2e-3  # source iteration stops at this relative change


@numba.njit(cache=True)
def deposit(p0, p1, diameter, origin, h, shape, area, across):
    """Trilinear splats, every h/2 along each segment, of its projected area l d / h^3 (``area``)
    and of l d (I - t t^T) / h^3 (``across``: xx, yy, zz, xy, xz, yz)."""
    for s in range(p0.shape[0]):
        dx = p1[s] - p0[s]
        length = math.sqrt(dx[0] ** 2 + dx[1] ** 2 + dx[2] ** 2)
        if length == 0.0:
            continue
        t = dx / length
        pieces = int(math.ceil(length / (0.5 * h)))
        w = length * diameter[s] / pieces / h**3
        parts = (1 - t[0] * t[0], 1 - t[1] * t[1], 1 - t[2] * t[2], -t[0] * t[1], -t[0] * t[2], -t[1] * t[2])
        for j in range(pieces):
            g = (p0[s] + dx * ((j + 0.5) / pieces) - origin) / h - 0.5
            i0, i1, i2 = int(math.floor(g[0])), int(math.floor(g[1])), int(math.floor(g[2]))
            f0, f1, f2 = g[0] - i0, g[1] - i1, g[2] - i2
            for a in range(2):
                for b in range(2):
                    for c in range(2):
                        x, y, z = i0 + a, i1 + b, i2 + c
                        if 0 <= x < shape[0] and 0 <= y < shape[1] and 0 <= z < shape[2]:
                            ww = w * (f0 if a else 1 - f0) * (f1 if b else 1 - f1) * (f2 if c else 1 - f2)
                            area[x, y, z] += ww
                            for q in range(6):
                                across[q, x, y, z] += ww * parts[q]


@numba.njit(cache=True)
def march(sigma, q, omega, h):
    """Cell-averaged radiance along ``omega`` of dI/ds = -sigma I + q (q (C, *grid)), nothing coming
    in from outside: slice by slice along the dominant axis, the previous slice's exit radiance
    read bilinearly upstream. Per cell, with x = sigma ds and f = (1 - e^-x) / x:
    exit = I_in e^-x + q ds f, average = I_in f + q ds (1 - f) / x."""
    channels = q.shape[0]
    a = 0
    for k in range(1, 3):
        if abs(omega[k]) > abs(omega[a]):
            a = k
    b, c = (a + 1) % 3, (a + 2) % 3
    n_a, n_b, n_c = sigma.shape[a], sigma.shape[b], sigma.shape[c]
    shift_b, shift_c = omega[b] / abs(omega[a]), omega[c] / abs(omega[a])
    ds = h / abs(omega[a])
    average = np.zeros_like(q)
    previous, current = np.zeros((channels, n_b, n_c)), np.zeros((channels, n_b, n_c))
    cell = np.zeros(3, np.int64)
    for n in range(n_a):
        cell[a] = n if omega[a] > 0 else n_a - 1 - n
        for jb in range(n_b):
            for jc in range(n_c):
                ub, uc = jb - shift_b, jc - shift_c
                kb, kc = int(math.floor(ub)), int(math.floor(uc))
                fb, fc = ub - kb, uc - kc
                cell[b], cell[c] = jb, jc
                x = sigma[cell[0], cell[1], cell[2]] * ds
                if x < 1e-4:
                    f, rest = 1.0 - 0.5 * x, 0.5 - x / 6.0
                else:
                    f = -math.expm1(-x) / x
                    rest = (1.0 - f) / x
                for ch in range(channels):
                    incoming = 0.0
                    if n > 0:
                        for ob in range(2):
                            for oc in range(2):
                                xb, xc = kb + ob, kc + oc
                                if 0 <= xb < n_b and 0 <= xc < n_c:
                                    incoming += previous[ch, xb, xc] * (fb if ob else 1 - fb) * (fc if oc else 1 - fc)
                    source = q[ch, cell[0], cell[1], cell[2]] * ds
                    current[ch, jb, jc] = incoming * (1.0 - x * f) + source * f
                    average[ch, cell[0], cell[1], cell[2]] = incoming * f + source * rest
        previous, current = current, previous
    return average


def fibonacci_sphere(count: int) -> np.ndarray:
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(np.pi * (1 + 5**0.5) * i), r * np.sin(np.pi * (1 + 5**0.5) * i), z], -1)


class Volume:
    """The groom on a cubic grid of ``cells`` along its longest side (module docstring)."""

    def __init__(self, groom, cells: int):
        p0, p1, d0, d1, _ = groom.segments()
        p0, p1 = p0.astype(np.float64), p1.astype(np.float64)
        low, high = np.minimum(p0.min(0), p1.min(0)), np.maximum(p0.max(0), p1.max(0))
        self.h = float((high - low).max() / (cells - 4))
        self.shape = tuple(int(x) for x in np.ceil((high - low) / self.h) + 4)
        self.origin = low - 2 * self.h
        area, across = np.zeros(self.shape), np.zeros((6,) + self.shape)
        deposit(p0, p1, 0.5 * (d0 + d1).astype(np.float64), self.origin, self.h, np.array(self.shape), area, across)
        self.area = area.reshape(-1)
        self.filled = np.nonzero(self.area > 1e-6 * self.area.max())[0]
        m = across.reshape(6, -1)[:, self.filled] / self.area[self.filled]
        along = np.zeros((len(self.filled), 3, 3))  # <t t^T> = I - across / area
        along[:, 0, 0], along[:, 1, 1], along[:, 2, 2] = 1 - m[0], 1 - m[1], 1 - m[2]
        along[:, 0, 1] = along[:, 1, 0] = -m[3]
        along[:, 0, 2] = along[:, 2, 0] = -m[4]
        along[:, 1, 2] = along[:, 2, 1] = -m[5]
        eigenvalues, eigenvectors = np.linalg.eigh(along)
        self.alignment = float(np.median(eigenvalues[:, -1]))
        axes = fibonacci_sphere(2 * AXES)
        self.axes = axes[axes[:, 2] >= 0]  # up to sign
        self.axis_of = np.argmax(np.abs(eigenvectors[:, :, -1] @ self.axes.T), 1)  # per filled voxel

    def crossings(self, direction) -> np.ndarray:
        """sigma(direction) per voxel (flat): fibres crossed per unit length."""
        out = np.zeros_like(self.area)
        sine = np.sqrt(np.clip(1 - (self.axes @ direction) ** 2, 0, 1))
        out[self.filled] = self.area[self.filled] * sine[self.axis_of]
        return out

    def at(self, field, points) -> np.ndarray:
        """Trilinear lookup of a (..., *grid) field at (P, 3) points: (..., P)."""
        field = field.reshape(field.shape[:-1] + self.shape)
        g = (points - self.origin) / self.h - 0.5
        i = np.floor(g).astype(int)
        f = g - i
        top = np.array(self.shape) - 1
        out = 0.0
        for corner in np.ndindex(2, 2, 2):
            j = np.clip(i + corner, 0, top)
            w = np.prod(np.where(corner, f, 1 - f), axis=-1)
            out = out + field[..., j[:, 0], j[:, 1], j[:, 2]] * w
        return out


class ConePhase:
    """Energy fractions a fibre of axis t sends from travel direction d into the K bins (module docstring)."""

    def __init__(self, preset, shader, directions, isotropic: bool = False):
        self.directions, self.isotropic = directions, isotropic
        _, table = shader.multiple_scattering_table(preset.params)
        self.total = np.asarray(table.a_f + table.a_b)  # (T, 3)
        theta_i = np.linspace(-np.pi / 2, np.pi / 2, len(self.total))
        theta_r = np.linspace(-np.pi / 2, np.pi / 2, 97)[1:-1]
        phi = (np.arange(AZIMUTHS) + 0.5) / AZIMUTHS * 2 * np.pi - np.pi
        grid = np.meshgrid(theta_i, theta_r, phi, indexing="ij")
        s = np.asarray(afhfit.scattering(preset, *grid))  # (T, R, AZIMUTHS, 3)
        self.azimuthal = (s * np.cos(grid[1])[..., None]).sum(1)  # (T, AZIMUTHS, 3), up to dtheta_r

    def rows(self, axis, travel) -> np.ndarray:
        """(len(travel), K, 3): from each travel direction into each bin (``isotropic``: the same
        energies spread evenly over the bins, for comparison)."""
        along_in, along_out = travel @ axis, self.directions @ axis
        theta_i = np.arcsin(np.clip(-along_in, -1, 1))  # the inclination of the way back to the source
        row = np.clip(np.round((theta_i + np.pi / 2) / np.pi * (len(self.total) - 1)).astype(int), 0, len(self.total) - 1)
        if self.isotropic:
            return np.repeat(self.total[row][:, None] / len(self.directions), len(self.directions), axis=1)
        e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        turn = np.arctan2(self.directions @ e2, self.directions @ e1)[None] - np.arctan2(travel @ e2, travel @ e1)[:, None]
        phi = np.angle(np.exp(1j * (turn - np.pi)))  # Marschner's phi: 0 back toward the source, pi straight on
        column = np.clip(((phi + np.pi) / (2 * np.pi) * AZIMUTHS).astype(int), 0, AZIMUTHS - 1)
        cone = np.exp(-0.5 * ((along_out[None] - along_in[:, None]) / BETA) ** 2)
        raw = cone[..., None] * self.azimuthal[row[:, None], column]
        return raw / np.maximum(raw.sum(1, keepdims=True), 1e-30) * self.total[row][:, None]


def multiple_scattering(volume: Volume, phase: ConePhase, to_light_travel, gather, positions) -> tuple[np.ndarray, int]:
    """(F, 3) multiple-scattered radiance per unit irradiance at ``positions`` and the iterations
    taken; ``gather`` (K, 3, F) is S(-d_k -> camera) cos(theta_k) at each fragment."""
    directions = phase.directions
    weight = 4 * np.pi / len(directions)
    light = volume.crossings(to_light_travel)
    depth = march(np.zeros(volume.shape), light.reshape((1,) + volume.shape), to_light_travel, volume.h).reshape(-1)
    ds = volume.h / np.abs(to_light_travel).max()
    x = light * ds
    # the unscattered beam's power removed in each cell per unit length; march's depth is the cell's
    # average, so the beam enters the cell at depth - x / 2
    removed = np.exp(-(depth - 0.5 * x)) * -np.expm1(-x) / ds
    sigma = np.stack([volume.crossings(d) for d in directions])  # (K, V)
    first = np.zeros((len(directions), 3, volume.area.size))
    matrices = []
    for j, axis in enumerate(volume.axes):
        cells = volume.filled[volume.axis_of == j]
        first[:, :, cells] = removed[cells][None, None] * phase.rows(axis, to_light_travel[None])[0][:, :, None] / weight
        matrices.append((cells, phase.rows(axis, directions)))
    radiance = np.zeros_like(first)
    for iteration in range(1, 61):
        source = first.copy()
        flux = sigma[:, None] * radiance
        for cells, matrix in matrices:
            for c in range(3):
                source[:, c, cells] += matrix[:, :, c].T @ flux[:, c, cells]
        new = np.stack([march(sigma[k].reshape(volume.shape), source[k].reshape((3,) + volume.shape), directions[k],
                              volume.h).reshape(3, -1) for k in range(len(directions))])
        change = np.abs(new - radiance).sum() / max(np.abs(new).sum(), 1e-30)
        radiance = new
        if change < TOLERANCE:
            break
    at_fragments = volume.at(radiance, positions)  # (K, 3, F)
    return np.einsum("kcf,kcf->fc", gather, at_fragments) * weight, iteration


def references(args, scene, groom, bsdf):
    """{light: (Mitsuba's full (H, W, 3), its coverage (H, W), its direct part)}: the set's own
    files, or rendered for the slab and the sparse wig."""
    if not (args.slab or args.sparse):
        folder = bt.ROOT / "reference_images" / args.set
        cam = scene.camera
        read = lambda path, light: read_reference(path, light, cam.width, cam.height)
        return {light.name: (*read(light.reference, light), read(folder / "direct" / f"{light.name}.exr", light)[0])
                for light in scene.lights}
    from afhfit.reference import render_reference

    rendered = {light.name: [render_reference(scene, groom, light, bsdf=bsdf, spp=args.spp, max_depth=depth, seed=0)
                             for depth in (32, 2)] for light in scene.lights}
    return {name: (full[..., :3], full[..., 3], direct[..., :3]) for name, (full, direct) in rendered.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="userstudy", help="the bundled set (its material; its groom unless --slab)")
    groom_choice = parser.add_mutually_exclusive_group()
    groom_choice.add_argument("--slab", action="store_true", help="bench_transport's rung 4 slab instead of the set's groom")
    groom_choice.add_argument("--sparse", action="store_true", help="bench_transport's rung 1 sparse wig (its defaults) instead")
    parser.add_argument("--grid", type=int, default=72, help="cells along the groom's longest side")
    parser.add_argument("--directions", type=int, default=96)
    parser.add_argument("--lights", default=None, help="comma-separated (default: all)")
    parser.add_argument("--spp", type=int, default=256, help="--slab, --sparse: Mitsuba's samples per pixel")
    parser.add_argument("--isotropic", action="store_true", help="scatter evenly over the sphere instead of along the fibres' cones")
    parser.add_argument("--hybrid-from", type=float, default=10.0, help="count from which the probe's multiple scattering stands in for afhfit's")
    args = parser.parse_args(argv)
    bsdf = bt.set_bsdf(args.set)
    if args.slab:
        scene, groom = bt.slab_scene(96, 60.0)
    elif args.sparse:
        scene = bt.sparse_scene()
        groom = load_groom(scene.groom)
    else:
        scene = afhfit.load_scene(bt.ROOT / bt.SETS[args.set])
        groom = load_groom(scene.groom)
    names = args.lights.split(",") if args.lights else [light.name for light in scene.lights]
    preset = bt.research_preset(bsdf)
    shader = shader_for(preset.shader, preset.params)
    prepared = prepare_scene(scene, groom)
    passes = bt.research_passes(preset, prepared)
    fragments = visible_fragments(scene.camera, groom, scene.render.antialias, scene.render.min_weight)
    truth = references(args, scene, groom, bsdf)

    start = time.perf_counter()
    volume = Volume(groom, args.grid)
    directions = fibonacci_sphere(args.directions)
    phase = ConePhase(preset, shader, directions, args.isotropic)
    camera = direction_to_camera(scene.camera, fragments.position)
    s_cos = jax.jit(lambda g: shader.single_scattering(preset.params, g)[..., 0] * g.cos_theta_i[:, 0])  # the renderer's S cos(theta_i)
    none = np.zeros((len(fragments.weight), 1), np.float32)  # no fibres in the way: the bin's light arrives whole
    gather = np.stack([np.asarray(s_cos(shading_geometry(fragments.tangent, camera, -d[None], none, none, fragments.strand_id)))
                       for d in directions])  # (K, 3, F)
    print(f"grid {volume.shape} (h {volume.h:.4f}, alignment {volume.alignment:.3f}), {len(directions)} directions, "
          f"phase and gather {time.perf_counter() - start:.0f} s")
    size = scene.camera.height * scene.camera.width
    for k, light in enumerate(scene.lights):
        if light.name not in names:
            continue
        start = time.perf_counter()
        travel = np.asarray(light.direction, np.float64) / np.linalg.norm(light.direction)
        radiance, iterations = multiple_scattering(volume, phase, travel, gather, fragments.position.astype(np.float64))
        radiance = radiance * np.asarray(prepared.irradiance)[k][None]
        probe = np.stack([np.bincount(fragments.pixel, fragments.weight * radiance[:, c], size) for c in range(3)], -1)
        probe = probe.reshape(scene.camera.height, scene.camera.width, 3)
        full, alpha, direct = truth[light.name]
        ours = passes[light.name]
        mask = (alpha >= bt.COVERED) & (ours["A"] >= bt.COVERED)
        mitsuba = full - direct
        ratio = lambda image, where=mask: float(image[where].sum() / max(mitsuba[where].sum(), 1e-30))
        whole = lambda multiple: float((ours["direct"] + multiple)[mask].sum() / max(full[mask].sum(), 1e-30))
        print(f"{light.name:10s} {iterations} iterations {time.perf_counter() - start:.0f} s: multiple / Mitsuba's: afhfit "
              f"{ratio(ours['multiple']):.3f}, probe {ratio(probe):.3f}; whole image afhfit {whole(ours['multiple']):.3f}, "
              f"with the probe's {whole(probe):.3f}; appearance error afhfit "
              f"{appearance_error(ours['direct'] + ours['multiple'], full, mask)['appearance_rmse']:.4f}, probe "
              f"{appearance_error(ours['direct'] + probe, full, mask)['appearance_rmse']:.4f}")
        blocks, counts = coarse_mask(mask, 4), bt.block_counts(prepared, k)
        sums = [box_downsample(np.asarray(x, np.float64), 4).sum(-1) for x in (mitsuba, ours["multiple"], probe)]
        cells = []
        for low, high in zip(bt.COUNT_EDGES, bt.COUNT_EDGES[1:]):
            inside = blocks & (counts >= low) & (counts < high)
            if sums[0][inside].sum() > 0:
                cells.append(f"n>={low:g}: {sums[1][inside].sum() / sums[0][inside].sum():.2f} / {sums[2][inside].sum() / sums[0][inside].sum():.2f}")
        print("           by depth, afhfit / probe: " + ", ".join(cells))
        deep = np.kron(counts >= args.hybrid_from, np.ones((4, 4), bool))[..., None]
        deep = np.pad(deep, ((0, mask.shape[0] - deep.shape[0]), (0, mask.shape[1] - deep.shape[1]), (0, 0)))
        hybrid = ours["direct"] + np.where(deep, probe, ours["multiple"])
        print(f"           afhfit with the probe's multiple scattering on the blocks of n >= {args.hybrid_from:g}: "
              f"appearance error {appearance_error(hybrid, full, mask)['appearance_rmse']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
