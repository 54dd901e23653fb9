"""Probe: the direct light of a groom's bent polylines against Mitsuba, and of the same groom smoothed.

Rung 1's sparse wig (bench_transport.py) has 20 points a strand, its joints bent 9-19 deg (median,
up to 40 near the root). Under top_back its direct light read 1.04-1.05x Mitsuba's, most of it on
the root segments' glints. This probe renders one light's direct light (research shader at the
set's own material, Mitsuba at max_depth 2) for the groom as it is (``--groom polyline``; the
reference a B-spline through ``--pieces`` cuts a segment, reference/mitsuba.py) or smoothed
(``--groom smooth``: the interpolating B-spline through its points evaluated at four points a
span, given to both renderers), and prints the ratio and appearance error and, for the polyline,
the ratio by the fragments' distance to the nearest joint (in diameters, per pixel). Measured
2026-12-24 (blond, top_back, 4096 spp): polyline 1.047 (appearance 0.0103), smoothed 0.998
(0.0056); 16 pieces 1.044 (README, "What it reaches").

    python benchmarks/probe_groom_bends.py --light top_back --spp 4096              # ~1 min
    python benchmarks/probe_groom_bends.py --light top_back --groom smooth --spp 4096
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_transport as bt  # noqa: E402

SEEDS = 4  # Mitsuba renders averaged, of spp / SEEDS samples each
JOINT_BINS = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 10.0)  # diameters from the nearest joint


def smoothed(groom, points_per_span: int = 4):
    """``groom`` along the uniform cubic B-spline through its points (reference.mitsuba's
    interpolating_bspline), ``points_per_span`` points a span and the last point."""
    from afhfit.groom.strands import Groom
    from afhfit.reference.mitsuba import interpolating_bspline

    control = interpolating_bspline(groom)
    u = np.arange(points_per_span) / points_per_span
    basis = np.stack([(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3], 1) / 6.0
    values = np.column_stack([control.points, control.diameters]).astype(np.float64)
    strands = []
    for start, end in zip(control.offsets[:-1], control.offsets[1:]):
        q = values[start:end]
        spans = [basis @ q[i:i + 4] for i in range(len(q) - 3)]
        strands.append(np.concatenate(spans + [np.array([[0.0, 1.0, 4.0, 1.0]]) / 6.0 @ q[-4:]]))
    offsets = np.concatenate([[0], np.cumsum([len(s) for s in strands])])
    out = np.concatenate(strands)
    return Groom(out[:, :3].astype(np.float32), out[:, 3].astype(np.float32), offsets)


def joint_distance(scene, groom, prepared) -> np.ndarray:
    """(H, W): per pixel the fragments' weighted distance, in diameters, to their segment's
    nearest joint (a root's end is no joint)."""
    from afhfit.render.fragments import visible_fragments

    frags = visible_fragments(scene.camera, groom, scene.render.antialias, scene.render.min_weight)
    p0, p1 = (groom.points[frags.segment + k].astype(np.float64) for k in (0, 1))
    axis = p1 - p0
    u = np.clip(np.einsum("ij,ij->i", frags.position - p0, axis) / np.einsum("ij,ij->i", axis, axis), 0.0, 1.0)
    at_root = frags.segment == groom.offsets[frags.strand_id]
    distance = np.where(at_root, 1.0 - u, np.minimum(u, 1.0 - u)) * np.linalg.norm(axis, axis=1) / frags.diameter
    size = prepared.height * prepared.width
    weight = np.maximum(np.bincount(frags.pixel, frags.weight, size), 1e-30)
    return (np.bincount(frags.pixel, frags.weight * distance, size) / weight).reshape(prepared.height, prepared.width)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="userstudy")
    parser.add_argument("--light", default="top_back")
    parser.add_argument("--groom", choices=("polyline", "smooth"), default="polyline")
    parser.add_argument("--pieces", type=int, default=None, help="the reference's B-spline cuts a segment (default: reference/mitsuba.py's)")
    parser.add_argument("--spp", type=int, default=1024)
    args = parser.parse_args(argv)

    from afhfit.groom import load_groom
    from afhfit.reference import mitsuba, render_reference
    from afhfit.render import prepare_scene

    if args.pieces:
        mitsuba.POLYLINE_PIECES = args.pieces
        mitsuba.polyline_bspline.__defaults__ = (args.pieces,)
    scene = bt.sparse_scene()
    groom = load_groom(scene.groom)
    groom = smoothed(groom) if args.groom == "smooth" else groom
    light = next(light for light in scene.lights if light.name == args.light)
    one_light = dataclasses.replace(scene, lights=(light,))
    prepared = prepare_scene(one_light, groom)
    bsdf = bt.set_bsdf(args.set)
    ours = bt.research_passes(bt.research_preset(bsdf), prepared)[light.name]
    reference = np.mean([render_reference(scene, groom, light, bsdf=bsdf, spp=max(1, args.spp // SEEDS), max_depth=2, seed=seed)
                         for seed in range(SEEDS)], axis=0)
    mask = (reference[..., 3] >= bt.COVERED) & (ours["A"] >= bt.COVERED)
    result = bt.compare(ours["direct"], reference[..., :3], mask)
    print(f"{args.set} {light.name} {args.groom} ({groom.n_points} points): direct afhfit / Mitsuba {result['ratio']:.4f}, "
          f"appearance error {result['appearance_rmse']:.4f}")
    if args.groom == "polyline":
        distance = joint_distance(scene, groom, prepared)
        ours_sum, reference_sum = ours["direct"].sum(-1), reference[..., :3].sum(-1)
        total = reference_sum[mask].sum()
        print("diameters from a joint   pixels   Mitsuba's share   afhfit / Mitsuba")
        for low, high in zip(JOINT_BINS, JOINT_BINS[1:]):
            inside = mask & (distance >= low) & (distance < high)
            if inside.any():
                print(f"[{low:4.1f}, {high:4.1f})            {inside.sum():6d}   {reference_sum[inside].sum() / total:15.3f}   "
                      f"{ours_sum[inside].sum() / reference_sum[inside].sum():16.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
