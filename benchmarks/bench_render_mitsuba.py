"""afhfit against Mitsuba 3 on the same scene: error against run time.

For one light of a reference scene, Mitsuba 3 (its ``hair`` BSDF) renders at a few sample counts
and afhfit renders a preset; each is scored against the scene's high-sample reference (the
bundled 512-spp path trace) by relative RMSE over the hair, at full resolution and on 8x8 block
averages (where the reference's own path-tracing noise is small). afhfit's time is given both
per render (what a fit iteration pays) and with its once-per-scene precomputation.

    python benchmarks/bench_render_mitsuba.py [--scene configs/userstudy.toml] [--light front]
        [--preset configs/presets/userstudy-afc.json] [--spp 4,16,64]

Prints a table, writes benchmarks/results/render_mitsuba.json and render_mitsuba.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import afhfit
from afhfit.fit.residuals import box_downsample, relative_rmse
from afhfit.groom import load_groom
from afhfit.io.images import read_reference
from afhfit.reference import mitsuba as mitsuba_reference
from afhfit.render import prepare_scene, render_linear
from afhfit.shading import shader_for

RESULTS = Path(__file__).parent / "results"


def errors(rgb, reference, alpha) -> dict:
    """Relative RMSE (the fit reports' definition) at full resolution and on 8x8 blocks (mask:
    hair coverage > 0.5)."""
    coarse = [box_downsample(np.asarray(x)[None], 8)[0] for x in (rgb, reference, alpha[..., None])]
    return {
        "rel_rmse_full": relative_rmse(rgb, reference, alpha > 0.5),
        "rel_rmse_8x8": relative_rmse(coarse[0], coarse[1], coarse[2][..., 0] > 0.5),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=Path("configs/userstudy.toml"))
    parser.add_argument("--light", default="front")
    parser.add_argument("--preset", type=Path, default=Path("configs/presets/userstudy-afc.json"))
    parser.add_argument("--spp", default="4,16,64")
    parser.add_argument("--max-depth", type=int, default=32)
    args = parser.parse_args()

    scene = afhfit.load_scene(args.scene)
    light = next(l for l in scene.lights if l.name == args.light)
    cam = scene.camera
    reference, alpha = read_reference(light.reference, light, cam.width, cam.height)
    preset = afhfit.load_preset(args.preset) if args.preset.exists() else afhfit.default_preset("afc")
    rows = []

    # afhfit: precomputation (once per scene) and the per-iteration render, apart.
    start = time.perf_counter()
    groom = load_groom(scene.groom)
    prepared = prepare_scene(scene, groom, light_names=[light.name])
    precompute_s = time.perf_counter() - start
    shader = shader_for(preset.shader, preset.params)
    import equinox as eqx
    import jax

    render = eqx.filter_jit(render_linear)
    jax.block_until_ready(render(shader, preset.params, prepared))
    start = time.perf_counter()
    image = np.asarray(jax.block_until_ready(render(shader, preset.params, prepared)))[0]
    render_s = time.perf_counter() - start
    rows.append({"renderer": f"afhfit ({preset.shader} preset {args.preset.name if args.preset.exists() else 'default'})",
                 "seconds": render_s, "seconds_with_precompute": render_s + precompute_s, **errors(image, reference, alpha)})

    # Mitsuba at several sample counts, the same bsdf as the references.
    settings = json.loads((Path(light.reference).parent / "settings.json").read_text())
    curves = mitsuba_reference.curve_files(groom)
    for spp in [int(s) for s in args.spp.split(",")]:
        start = time.perf_counter()
        rgba = mitsuba_reference.render_reference(
            scene, groom, light, bsdf=settings["bsdf"], spp=spp, max_depth=args.max_depth, seed=1234, curves=curves
        )
        seconds = time.perf_counter() - start
        rows.append({"renderer": f"Mitsuba 3 {mitsuba_reference.select_variant()} {spp} spp", "seconds": seconds,
                     "seconds_with_precompute": seconds, **errors(rgba[..., :3], reference, alpha)})

    mitsuba_512 = settings["lights"].get(light.name, {}).get("seconds_cpu")
    print(f"{'renderer':44s} {'seconds':>9s} {'+precomp':>9s} {'relRMSE':>8s} {'relRMSE 8x8':>11s}")
    for r in rows:
        print(f"{r['renderer']:44s} {r['seconds']:9.3f} {r['seconds_with_precompute']:9.2f} {r['rel_rmse_full']:8.3f} {r['rel_rmse_8x8']:11.3f}")
    ratio = {r["renderer"]: r["seconds"] / rows[0]["seconds"] for r in rows[1:]}
    print("Mitsuba time / afhfit render time:", {k: round(v, 1) for k, v in ratio.items()})
    RESULTS.mkdir(exist_ok=True)
    out = {"scene": str(args.scene), "light": light.name, "size": [cam.width, cam.height], "rows": rows,
           "mitsuba_over_afhfit": ratio, "reference_seconds": mitsuba_512, "reference_spp": settings.get("spp")}
    (RESULTS / "render_mitsuba.json").write_text(json.dumps(out, indent=2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for key, marker in (("rel_rmse_full", "o"), ("rel_rmse_8x8", "s")):
        m = [r for r in rows if r["renderer"].startswith("Mitsuba")]
        ax.plot([r["seconds"] for r in m], [r[key] for r in m], marker + "-", label=f"Mitsuba 3, {key[9:]}")
        ax.plot([rows[0]["seconds"]], [rows[0][key]], marker, ms=10, label=f"afhfit render, {key[9:]}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds (one light, this machine)")
    ax.set_ylabel("relative RMSE vs 512-spp reference")
    ax.set_title(f"{scene.name}, light '{light.name}', {cam.width}x{cam.height}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "render_mitsuba.png", dpi=110)
    print(f"wrote {RESULTS / 'render_mitsuba.json'}")


if __name__ == "__main__":
    main()
