"""The validation ladder: afhfit's light transport against Mitsuba 3, part by part, light by light.

With the material known (the Mitsuba ``hair`` parameters that made a reference set, as a research
preset: CONTRACT.md says a research preset *is* those controls), afhfit must render what Mitsuba
renders. Each rung isolates one part of the transport:

- rung 0, the fibre function: afhfit's research single scattering against Mitsuba's ``hair`` eval
  averaged over the fibre's width, on thousands of direction pairs (no image);
- rung 1, isolated fibres: a sparse groom in which hardly any fibre shadows another, Mitsuba at
  max_depth 2 (direct) and full depth: the fibre function on the film, its cos factors, coverage,
  and a multiple scattering that stays as small as the path tracer's; with Dual Scattering at the
  point and again gathered from the fibres around (``--gather K``, render/gather.py:
  transport_rung1_gathered.png);
- rung 2, direct light on each bundled groom (``reference_images/<set>/direct/``, max_depth 2):
  shadowing;
- rung 3, everything (the bundled full-depth references): multiple scattering, also gathered
  (``--gather K``: transport_rung3_gathered.png, about 4 minutes a set more at K = 16);
- rung 4, Dual Scattering's own volume: a uniform slab of straight parallel fibres (slab_groom),
  deep enough that little light passes through and wider than the view, under the lights that
  reach its face (facing_slab), Mitsuba at max_depth 2 and full depth. No clumps, no gaps but the
  random ones, no curvature, no ends: where the model's assumptions hold best.

Per light: the mean ratio afhfit / Mitsuba over the hair pixels (sum of RGB over pixels of
coverage >= 0.5 in both) and the appearance error (afhfit.fit.report.appearance_error: display
RMSE of 4x4 block means at the reference's exposure). Rungs 1-3 also give afhfit's direct and
multiple parts apart (its render passes), and each rung draws reference | afhfit | difference.
Rung 3 also splits the multiple scattering by the hair count toward the light (multiple_by_depth):
where in depth Dual Scattering is too bright or too dark, and what putting that depth right buys.

    python benchmarks/bench_transport.py [--sets userstudy,brown] [--rungs 0,1,2,3,4] [--gather 16]

Prints the tables, writes benchmarks/results/transport.json (the rungs and sets run replace their
rows, the others are kept) and transport_rung<k>.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

import afhfit
from afhfit.fit.report import appearance_error
from afhfit.fit.residuals import box_downsample, coarse_mask
from afhfit.groom import load_groom
from afhfit.io.images import read_reference
from afhfit.io.presets import Preset
from afhfit.render import pass_images, prepare_scene, without_stats
from afhfit.scene import scene_from_dict
from afhfit.shading import shader_for
from afhfit.reference.fibre import research_controls
from afhfit.shading.research import params_from_values

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
SETS = {"userstudy": "configs/userstudy.toml", "brown": "configs/brown.toml"}
COVERED = 0.5
# hair counts toward the light (a 4x4 block's coverage-weighted mean) that split rung 3's
# multiple scattering by depth: where Dual Scattering's shape in the count goes wrong
COUNT_EDGES = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, np.inf)
# rung 4's slab (slab_groom): wider and taller than the default camera's view (4.8 units across at
# the wig), so that no fibre's end or the slab's sides are in sight: in a slab that ended in the
# view, the lights from behind and beside reached the seen fibres only along its edges
SLAB_X, SLAB_Y, SLAB_THICKNESS, SLAB_POINTS = (-3.5, 3.5), (-4.5, 3.5), 0.4, 9
SPARSE_STRANDS, SPARSE_DIAMETER, SPARSE_SIZE = 300, 0.02, 128  # rung 1's wig: thick fibres that hardly touch
NOISE_PARTS = 8  # independent Mitsuba renders a reference of rungs 1 and 4 is the mean of (ladder_on_groom)


def set_bsdf(name: str) -> dict:
    """The Mitsuba ``hair`` BSDF parameters that made the bundled reference set ``name``."""
    return json.loads((ROOT / "reference_images" / name / "settings.json").read_text())["bsdf"]


def research_preset(bsdf: dict) -> Preset:
    """The research preset of a Mitsuba ``hair`` BSDF's parameters (CONTRACT.md: same meaning)."""
    return Preset("research", params_from_values(research_controls(bsdf), "Mitsuba hair BSDF"))


def fibre_function_rung(bsdf: dict, samples: int, seed: int = 0) -> dict:
    """Rung 0: afhfit's S cos(theta_i) (the renderer's radiance per unit irradiance) against
    Mitsuba's h-averaged ``hair`` eval, on random directions (a quarter within 0.27 rad of grazing),
    where Mitsuba's value is at least 5% of the sample's largest."""
    from afhfit.reference.fibre import fibre_function

    rng = np.random.default_rng(seed)
    theta = lambda: np.where(rng.uniform(size=samples) < 0.25, rng.choice([-1, 1], samples) * rng.uniform(1.3, 1.5707, samples),
                             np.arcsin(rng.uniform(-1, 1, samples)))
    theta_i, theta_r, phi = theta(), theta(), rng.uniform(-np.pi, np.pi, samples)
    start = time.perf_counter()
    theirs = fibre_function(bsdf, theta_i, theta_r, phi)
    mitsuba_s = time.perf_counter() - start
    start = time.perf_counter()
    ours = np.asarray(afhfit.scattering(research_preset(bsdf), theta_i, theta_r, phi)) * np.cos(theta_i)[:, None]
    afhfit_s = time.perf_counter() - start
    matters = theirs >= 0.05 * theirs.max()
    ratio = ours[matters] / theirs[matters]
    return {"samples": samples, "compared": int(matters.sum()), "ratio_min": float(ratio.min()),
            "ratio_median": float(np.median(ratio)), "ratio_max": float(ratio.max()),
            "within_2_percent": float(np.mean(np.abs(ratio - 1) <= 0.02)), "mitsuba_s": mitsuba_s, "afhfit_s": afhfit_s}


def research_passes(preset: Preset, prepared) -> dict:
    """afhfit's render passes (afhfit.render_passes) of ``preset`` over an already prepared scene."""
    return pass_images(shader_for(preset.shader, preset.params), preset.params, without_stats(prepared))


def compare(render_rgb: np.ndarray, reference_rgb: np.ndarray, mask: np.ndarray) -> dict:
    """Mean ratio over the hair and the appearance error of one image against its reference."""
    total = float(np.sum(reference_rgb[mask]))
    ratio = float(np.sum(render_rgb[mask])) / total if total > 0 else float("nan")
    return {"ratio": ratio, **appearance_error(render_rgb, reference_rgb, mask)}


def block_counts(prepared, light: int) -> np.ndarray:
    """(H/4, W/4): the coverage-weighted mean hair count toward light ``light`` of each 4x4 block."""
    pixel, weight = np.asarray(prepared.pixel), np.asarray(prepared.weight, np.float64)
    count = np.asarray(prepared.geometry.hair_count)[:, light]
    size = prepared.height * prepared.width
    per_pixel = np.stack([np.bincount(pixel, weight * count, size), np.bincount(pixel, weight, size)], -1)
    sums = box_downsample(per_pixel.reshape(prepared.height, prepared.width, 2), 4)
    return sums[..., 0] / np.maximum(sums[..., 1], 1e-30)


def multiple_by_depth(ours: dict, direct: np.ndarray, full: np.ndarray, mask: np.ndarray, counts: np.ndarray) -> list[dict]:
    """Per COUNT_EDGES bin of ``counts`` (block_counts): afhfit / Mitsuba multiple scattering over
    its 4x4 blocks, the bin's share of Mitsuba's multiple scattering, and what the whole image's
    appearance error would be with Mitsuba's multiple scattering (full - direct) in place of
    afhfit's on every block at least as deep as the bin (what getting the deep hair right buys)."""
    multiple = full - direct
    blocks = coarse_mask(mask, 4)
    ours_b, reference_b = (box_downsample(np.asarray(x, np.float64), 4).sum(-1) for x in (ours["multiple"], multiple))
    total = float(np.sum(reference_b[blocks]))
    per_pixel = np.repeat(np.repeat(counts, 4, axis=0), 4, axis=1)[..., None]  # blocks beyond the last whole one: never replaced
    per_pixel = np.pad(per_pixel, ((0, mask.shape[0] - per_pixel.shape[0]), (0, mask.shape[1] - per_pixel.shape[1]), (0, 0)))
    rows = []
    for low, high in zip(COUNT_EDGES, COUNT_EDGES[1:]):
        inside = blocks & (counts >= low) & (counts < high)
        mitsuba = float(np.sum(reference_b[inside]))
        deep_right = ours["direct"] + np.where(per_pixel >= low, multiple, ours["multiple"])
        rows.append({"counts": [low, high if np.isfinite(high) else None], "blocks": int(inside.sum()),
                     "mitsuba_share": mitsuba / total if total > 0 else None,
                     "ratio": float(np.sum(ours_b[inside])) / mitsuba if mitsuba > 0 else None,
                     "appearance_if_right_from_here": appearance_error(deep_right, full, mask)["appearance_rmse"]})
    return rows


def ladder_on_set(name: str, scene_path: Path, gather: int = 0) -> tuple[dict, dict]:
    """Rungs 2 and 3 on one bundled set: per light, direct against ``direct/`` and the whole image
    against the full reference, with afhfit's multiple scattering against Mitsuba's full - direct;
    with ``gather`` > 0 also the whole image with the multiple scattering gathered over that many
    directions (render/gather.py), in each row's "gathered"."""
    scene = afhfit.load_scene(scene_path)
    folder = ROOT / "reference_images" / name
    preset = research_preset(set_bsdf(name))
    start = time.perf_counter()
    prepared = prepare_scene(scene)  # once: the passes are shaded with its counts, which split rung 3
    passes = research_passes(preset, prepared)
    seconds = time.perf_counter() - start
    if gather:
        start = time.perf_counter()
        gathered = prepare_scene(gathered_scene(scene, gather))
        gathered_prepare_s = time.perf_counter() - start
        gathered_passes = research_passes(preset, gathered)
        gathered_s = time.perf_counter() - start - gathered_prepare_s
    cam = scene.camera
    rows, images = {}, {}
    for k, light in enumerate(scene.lights):
        full, alpha = read_reference(light.reference, light, cam.width, cam.height)
        direct, _ = read_reference(folder / "direct" / f"{light.name}.exr", light, cam.width, cam.height)
        ours = passes[light.name]
        mask = (alpha >= COVERED) & (ours["A"] >= COVERED)
        whole = ours["direct"] + ours["multiple"]
        rows[light.name] = {
            "direct": compare(ours["direct"], direct, mask),
            "whole": compare(whole, full, mask),
            "multiple_ratio": compare(ours["multiple"], full - direct, mask)["ratio"],
            "multiple_by_depth": multiple_by_depth(ours, direct, full, mask, block_counts(prepared, k)),
        }
        images[light.name] = {"direct": (direct, ours["direct"]), "whole": (full, whole)}
        if gather:
            rows[light.name]["gathered"], images[light.name]["gathered"] = gathered_row(gathered_passes[light.name], direct, full, mask)
    result = {"lights": rows, "render_s": seconds, "preset": preset_values(preset)}
    if gather:
        result.update(gather_directions=gather, gathered_prepare_s=gathered_prepare_s, gathered_render_s=gathered_s)
    return result, images


def scene_with_groom(groom_settings: dict, size: int):
    """The default scene's camera and lights at ``size`` x ``size`` pixels over another groom,
    without references or a cache."""
    path = ROOT / SETS["userstudy"]
    data = tomllib.loads(path.read_text())
    data["groom"] = groom_settings
    data["camera"].update(width=size, height=size)
    data["render"] = {"cache": False}
    for light in data["light"]:
        light.pop("reference", None)
    return scene_from_dict(data, path)


def sparse_scene(strands: int = SPARSE_STRANDS, diameter: float = SPARSE_DIAMETER, size: int = SPARSE_SIZE):
    """Rung 1's scene: the default camera and lights at ``size`` x ``size`` pixels over a procedural
    wig of ``strands`` fibres of ``diameter``."""
    return scene_with_groom({"path": "procedural:wig", "strands": strands, "diameter": diameter}, size)


def slab_groom(density: float, thickness: float = SLAB_THICKNESS, diameter: float = 0.004, seed: int = 0):
    """Rung 4's groom: straight vertical fibres of ``diameter`` at uniformly random places in the
    box SLAB_X x SLAB_Y x [-thickness, 0] facing the camera and filling its view, as many as make
    ``density`` fibres crossed per unit length of a ray across them (a ray straight through
    crosses density x thickness of them: 24 at the defaults, a volume as deep as Dual Scattering
    assumes). Parallel, uniform, no clumps and no gaps but the random ones: the model's own volume."""
    from afhfit.groom.strands import Groom

    rng = np.random.default_rng(seed)
    fibres = int(round(density * (SLAB_X[1] - SLAB_X[0]) * thickness / diameter))
    x, z = rng.uniform(*SLAB_X, fibres), rng.uniform(-thickness, 0.0, fibres)
    y = np.linspace(SLAB_Y[1], SLAB_Y[0], SLAB_POINTS)
    points = np.stack([np.repeat(x, SLAB_POINTS), np.tile(y, fibres), np.repeat(z, SLAB_POINTS)], -1)
    offsets = np.arange(0, fibres * SLAB_POINTS + 1, SLAB_POINTS, dtype=np.int64)
    return Groom(points.astype(np.float32), np.full(len(points), diameter, np.float32), offsets)


def facing_slab(light) -> bool:
    """Whether ``light`` enters the slab through the face the camera sees (its travel direction's
    z below -0.1 of its length). The others reach the seen fibres only through the slab's 24
    fibres (the lights from behind: nothing to measure in either renderer) or along the face."""
    direction = np.asarray(light.direction, np.float64)
    return direction[2] < -0.1 * np.linalg.norm(direction)


def slab_scene(size: int, density: float):
    """(scene, groom) of rung 4: the default camera at ``size`` x ``size`` pixels and the lights
    facing the slab, over slab_groom(density) (the scene's own groom setting is not read)."""
    scene = scene_with_groom({"path": "procedural:wig"}, size)
    return dataclasses.replace(scene, lights=tuple(light for light in scene.lights if facing_slab(light))), slab_groom(density)


def ladder_on_groom(bsdf: dict, scene, groom, prepared, spp: int, gathered=None) -> tuple[dict, dict]:
    """Rungs 1 and 4: Mitsuba renders ``groom`` (max_depth 2 and full depth) beside afhfit's passes
    over ``prepared`` (prepare_scene(scene, groom): it holds no material, so one serves every set),
    and over ``gathered`` where given (the same with ``[render] gather_directions``: its whole
    image and multiple scattering in each row's "gathered").

    Each reference is the mean of NOISE_PARTS renders of spp / NOISE_PARTS samples with seeds 0,
    1, ...: ``mitsuba_noise`` holds, per split, the standard error of the ratio (the parts' sums
    over the hair spread about their mean, over sqrt(NOISE_PARTS)) and the appearance error of the
    mean from half that of the parts' two halves against each other. Two parts cannot measure a
    spread whose tail is a few bright samples: under top_back the sparse wig's direct light is in
    glints at the crown's silhouette, where renders of 256 spp ranged 1.007-1.104x afhfit's
    (2026-12-24); two halves of 512 had read +-0.001 where 32 renders said +-0.011 at 1024 spp.
    At 256 spp the direct references' sums differed by up to 2.5% between seeds under the side
    lights (their light is in a few bright glints), as much as the targets allow."""
    from afhfit.reference import render_reference

    preset = research_preset(bsdf)
    start = time.perf_counter()
    passes = research_passes(preset, prepared)
    seconds = time.perf_counter() - start
    if gathered is not None:
        start = time.perf_counter()
        gathered_passes = research_passes(preset, gathered)
        gathered_s = time.perf_counter() - start
    rows, images, mitsuba_s = {}, {}, 0.0
    for light in scene.lights:
        start = time.perf_counter()
        parts = {depth: [render_reference(scene, groom, light, bsdf=bsdf, spp=max(1, spp // NOISE_PARTS), max_depth=depth, seed=seed)
                         for seed in range(NOISE_PARTS)] for depth in (2, 32)}
        mitsuba_s += time.perf_counter() - start
        direct, full = (np.mean(parts[depth], axis=0) for depth in (2, 32))
        ours = passes[light.name]
        mask = (full[..., 3] >= COVERED) & (ours["A"] >= COVERED)
        whole = ours["direct"] + ours["multiple"]
        rows[light.name] = {
            "direct": compare(ours["direct"], direct[..., :3], mask),
            "whole": compare(whole, full[..., :3], mask),
            "multiple_ratio": compare(ours["multiple"], full[..., :3] - direct[..., :3], mask)["ratio"],
            "mitsuba_multiple_share": float(np.sum((full - direct)[mask, :3]) / max(np.sum(full[mask, :3]), 1e-30)),
            "mitsuba_noise": {split: noise_of_mean(parts[depth], mask) for split, depth in (("direct", 2), ("whole", 32))},
        }
        images[light.name] = {"direct": (direct[..., :3], ours["direct"]), "whole": (full[..., :3], whole)}
        if gathered is not None:
            rows[light.name]["gathered"], images[light.name]["gathered"] = gathered_row(gathered_passes[light.name], direct[..., :3],
                                                                                        full[..., :3], mask)
    result = {"lights": rows, "render_s": seconds, "mitsuba_s": mitsuba_s, "preset": preset_values(preset)}
    if gathered is not None:
        result.update(gather_directions=int(gathered.stats["gather_directions"]), gathered_render_s=gathered_s)
    return result, images


def gathered_scene(scene, directions: int):
    """``scene`` with its multiple scattering gathered over ``directions`` (render/gather.py)."""
    return dataclasses.replace(scene, render=dataclasses.replace(scene.render, gather_directions=directions))


def gathered_row(ours: dict, direct: np.ndarray, full: np.ndarray, mask: np.ndarray) -> tuple[dict, tuple]:
    """A light's gathered whole image and multiple scattering against Mitsuba's, and its figure pair."""
    whole = ours["direct"] + ours["multiple"]
    row = {"whole": compare(whole, full, mask), "multiple_ratio": compare(ours["multiple"], full - direct, mask)["ratio"]}
    return row, (full, whole)


def noise_of_mean(parts: list[np.ndarray], mask: np.ndarray) -> dict:
    """The noise of the mean of independent renders (RGBA) of one image: the standard error of its
    sum over the hair, relative, and half the appearance error between the means of its two halves."""
    sums = np.array([np.sum(part[mask, :3], dtype=np.float64) for part in parts])
    half = len(parts) // 2
    between = compare(np.mean(parts[half:], axis=0)[..., :3], np.mean(parts[:half], axis=0)[..., :3], mask)
    return {"ratio": float(sums.std(ddof=1) / np.sqrt(len(sums)) / sums.mean()), "appearance_rmse": between["appearance_rmse"] / 2.0}


def preset_values(preset: Preset) -> dict:
    return {k: (list(map(float, v)) if isinstance(v, (list, tuple)) else float(v)) for k, v in preset.values.items()}


def print_set(name: str, result: dict) -> None:
    print(f"\n{name}: afhfit / Mitsuba (research preset at the set's own hair parameters), render {result['render_s']:.1f} s")
    noise_column = "   Mitsuba's noise (direct, whole)" if any("mitsuba_noise" in row for row in result["lights"].values()) else ""
    print(f"{'light':12s} {'direct':>8s} {'app.err':>8s} {'whole':>8s} {'app.err':>8s} {'multiple':>9s}{noise_column}")
    for light, row in result["lights"].items():
        d, w = row["direct"], row["whole"]
        noise = row.get("mitsuba_noise")
        noted = (f"   +-{noise['direct']['ratio']:.3f} {noise['direct']['appearance_rmse']:.4f}, "
                 f"+-{noise['whole']['ratio']:.3f} {noise['whole']['appearance_rmse']:.4f}") if noise else ""
        print(f"{light:12s} {d['ratio']:8.3f} {d['appearance_rmse']:8.4f} {w['ratio']:8.3f} "
              f"{w['appearance_rmse']:8.4f} {row['multiple_ratio']:9.3f}{noted}")
    if "gather_directions" in result:
        print(f"gathered over {result['gather_directions']} directions (render {result['gathered_render_s']:.1f} s"
              + (f", precompute {result['gathered_prepare_s']:.1f} s" if "gathered_prepare_s" in result else "") + "): "
              f"{'light':12s} {'whole':>8s} {'app.err':>8s} {'multiple':>9s}")
        for light, row in result["lights"].items():
            g = row["gathered"]
            print(f"{'':>40s}{light:12s} {g['whole']['ratio']:8.3f} {g['whole']['appearance_rmse']:8.4f} {g['multiple_ratio']:9.3f}")
    if any("multiple_by_depth" in row for row in result["lights"].values()):
        bins = next(iter(result["lights"].values()))["multiple_by_depth"]
        heads = [f"n<{b['counts'][1]:g}" if b["counts"][1] else f"n>={b['counts'][0]:g}" for b in bins]
        print("multiple scattering by hairs n toward the light (4x4 blocks): afhfit / Mitsuba (Mitsuba's share) "
              "[whole image's app. err. with Mitsuba's multiple from this n on]")
        print(f"{'light':12s} " + " ".join(f"{h:>20s}" for h in heads))
        for light, row in result["lights"].items():
            cells = [(f"{b['ratio']:4.2f} ({b['mitsuba_share']:4.2f}) " if b["ratio"] is not None else "- ")
                     + f"[{b['appearance_if_right_from_here']:.3f}]" for b in row["multiple_by_depth"]]
            print(f"{light:12s} " + " ".join(f"{c:>20s}" for c in cells))


def figure(images: dict, split: str, path: Path) -> None:
    """Per light a row: Mitsuba | afhfit | difference of the ``split`` ("direct" or "whole"), at
    the reference's display exposure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from afhfit.fit.report import display, display_exposure

    rows = [(f"{s}/{light}", *pair[split]) for s, per_light in images.items() for light, pair in per_light.items()]
    fig, axes = plt.subplots(len(rows), 3, figsize=(7.5, 2.5 * len(rows)), squeeze=False)
    for (label, reference, ours), ax in zip(rows, axes):
        exposure = display_exposure(reference, reference.max(axis=-1) > 0)
        ax[0].imshow(display(reference, exposure))
        ax[1].imshow(display(ours, exposure))
        difference = (ours - reference).mean(axis=-1) * exposure
        ax[2].imshow(difference, cmap="RdBu_r", vmin=-0.5, vmax=0.5)
        ax[0].set_ylabel(label, fontsize=8)
        for a in ax:
            a.set_xticks([]), a.set_yticks([])
    for a, title in zip(axes[0], ("Mitsuba", "afhfit", "afhfit - Mitsuba")):
        a.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", default="userstudy,brown")
    parser.add_argument("--rungs", default="0,1,2,3,4")
    parser.add_argument("--fibre-samples", type=int, default=4000, help="rung 0: direction pairs")
    parser.add_argument("--sparse-strands", type=int, default=SPARSE_STRANDS, help="rung 1: fibres of the sparse wig")
    parser.add_argument("--sparse-diameter", type=float, default=SPARSE_DIAMETER, help="rung 1: their diameter")
    parser.add_argument("--sparse-size", type=int, default=SPARSE_SIZE, help="rung 1: image size")
    parser.add_argument("--sparse-spp", type=int, default=1024, help="rung 1: Mitsuba samples per pixel (NOISE_PARTS renders)")
    parser.add_argument("--gather", type=int, default=16, help="rungs 1 and 3: also with the multiple scattering gathered over this many directions (0: not)")
    parser.add_argument("--slab-density", type=float, default=60.0, help="rung 4: fibres crossed per unit length")
    parser.add_argument("--slab-size", type=int, default=96, help="rung 4: image size")
    parser.add_argument("--slab-spp", type=int, default=256, help="rung 4: Mitsuba samples per pixel (NOISE_PARTS renders)")
    args = parser.parse_args(argv)
    rungs = {int(r) for r in args.rungs.split(",")}
    RESULTS.mkdir(exist_ok=True)
    stored = RESULTS / "transport.json"
    results = json.loads(stored.read_text()) if stored.exists() else {}  # the rungs not re-run keep their rows
    images = {}
    if 0 in rungs:
        for name in args.sets.split(","):
            bsdf = set_bsdf(name)
            row = results[f"fibre-{name}"] = fibre_function_rung(bsdf, args.fibre_samples)
            print(f"\nrung 0, {name}: S cos(theta_i) / Mitsuba's h-averaged eval on {row['compared']} of "
                  f"{row['samples']} directions: min {row['ratio_min']:.4f} median {row['ratio_median']:.4f} "
                  f"max {row['ratio_max']:.4f}, {100 * row['within_2_percent']:.1f}% within 2% "
                  f"(Mitsuba {row['mitsuba_s']:.1f} s, afhfit {row['afhfit_s']:.1f} s)")
    if 1 in rungs:
        # a sparse wig: fibres that hardly touch
        scene = sparse_scene(args.sparse_strands, args.sparse_diameter, args.sparse_size)
        groom = load_groom(scene.groom)
        prepared = prepare_scene(scene, groom)
        gathered = None
        if args.gather:
            gathered = prepare_scene(gathered_scene(scene, args.gather), groom)
        for name in args.sets.split(","):
            key = f"sparse-{name}"
            results[key], images.setdefault("rung1", {})[key] = ladder_on_groom(set_bsdf(name), scene, groom, prepared, args.sparse_spp,
                                                                                 gathered)
            results[key]["groom"] = {"strands": args.sparse_strands, "diameter": args.sparse_diameter,
                                     "size": args.sparse_size, "spp": args.sparse_spp}
            print_set(key, results[key])
        figure(images["rung1"], "direct", RESULTS / "transport_rung1.png")
        if args.gather:
            figure(images["rung1"], "gathered", RESULTS / "transport_rung1_gathered.png")
    if 4 in rungs:
        scene, groom = slab_scene(args.slab_size, args.slab_density)
        prepared = prepare_scene(scene, groom)
        for name in args.sets.split(","):
            key = f"slab-{name}"
            results[key], images.setdefault("rung4", {})[key] = ladder_on_groom(set_bsdf(name), scene, groom, prepared, args.slab_spp)
            results[key]["groom"] = {"fibres": groom.n_strands, "density": args.slab_density, "thickness": SLAB_THICKNESS,
                                     "size": args.slab_size, "spp": args.slab_spp}
            print_set(key, results[key])
        figure(images["rung4"], "whole", RESULTS / "transport_rung4.png")
    if rungs & {2, 3}:
        for name in args.sets.split(","):
            results[name], images.setdefault("bundled", {})[name] = ladder_on_set(name, ROOT / SETS[name], args.gather if 3 in rungs else 0)
            print_set(name, results[name])
        for rung, split in ((2, "direct"), (3, "whole")):
            if rung in rungs:
                figure(images["bundled"], split, RESULTS / f"transport_rung{rung}.png")
        if 3 in rungs and args.gather:
            figure(images["bundled"], "gathered", RESULTS / "transport_rung3_gathered.png")
    stored.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
