"""Shading benchmark: (fragment, light) evaluations per second of the artist-friendly shader.

Full model (single + multiple scattering), float32, 10^6 pairs by default; forward and gradient
(reverse mode, d sum(radiance) / d every control), the gradient also relative to the forward pass
of what it differentiates. Twice: as the renderer evaluates it
(render.shade.shaded_sum: chunks of pairs, summed into pixels, the gradient recomputing each
chunk), and as one call of the shader on all pairs at once; then the parts apart, to show where
the time goes. Prints a table and writes benchmarks/results/shading.json.

    python benchmarks/bench_shading.py [--pairs 1000000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from afhfit.render.shade import shaded_sum
from afhfit.shading import afc, geometry
from afhfit.shading.base import broadcast_geometry

LIGHTS = 8  # the renderer's pairs: pairs / LIGHTS fragments under LIGHTS lights
PIXELS = 256 * 256


def random_geometry(pairs: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return geometry(
        rng.uniform(-1.5, 1.5, pairs).astype(np.float32),
        rng.uniform(-1.5, 1.5, pairs).astype(np.float32),
        rng.uniform(-np.pi, np.pi, pairs).astype(np.float32),
        rng.exponential(5.0, pairs).astype(np.float32),
        rng.uniform(0, 1, pairs).astype(np.float32),
    )


def seconds(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "shading.json")
    args = parser.parse_args()

    params = afc.params_from_values({}, "defaults")
    g = random_geometry(args.pairs)
    full = afc.AFCShader()
    single_only = afc.AFCShader(multiple=frozenset())

    fragments = args.pairs // LIGHTS
    rng = np.random.default_rng(1)
    pixel = jnp.asarray(np.sort(rng.integers(0, PIXELS, fragments)).astype(np.int32))
    weight = jnp.asarray(rng.uniform(0.0, 0.1, fragments).astype(np.float32))
    irradiance = jnp.ones((LIGHTS, 3), jnp.float32)
    g_fl = jax.tree.map(lambda x: x.reshape((fragments, LIGHTS) + x.shape[1:]), broadcast_geometry(random_geometry(fragments * LIGHTS)))
    # arguments, as the renderer passes its prepared scene: closed over, XLA:CPU folds them into
    # the program as constants, and its YNNPACK fusions (jax 0.10.2) then crash in the gradient of
    # the single scattering (XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type= avoids it too)
    scene = (pixel, weight, g_fl, irradiance)

    def rendered(shader):
        return lambda p, s: shaded_sum(shader, p, *s, PIXELS)

    def gradient(fn):
        return eqx.filter_jit(jax.grad(lambda p, g: jnp.sum(fn(p, g))))

    # (path, model, mode): the renderer's path (chunks summed into pixels) or the shader alone on all pairs
    cases = {
        ("renderer", "full", "forward"): eqx.filter_jit(rendered(full)),
        ("renderer", "full", "gradient"): gradient(rendered(full)),
        ("renderer", "single scattering only", "forward"): eqx.filter_jit(rendered(single_only)),
        ("renderer", "single scattering only", "gradient"): gradient(rendered(single_only)),
        ("shader alone", "full", "forward"): eqx.filter_jit(full.radiance),
        ("shader alone", "full", "gradient"): gradient(full.radiance),
        ("shader alone", "single scattering only", "forward"): eqx.filter_jit(single_only.radiance),
        ("shader alone", "multiple scattering only", "forward"): eqx.filter_jit(full.multiple_scattering),
        ("shader alone", "multiple scattering tables", "forward"): eqx.filter_jit(full.multiple_scattering_table),
    }
    rows = []
    for (path, model, mode), fn in cases.items():
        tables = "tables" in model
        fn_args = (params,) if tables else (params, scene if path == "renderer" else g)
        print(f"{path}, {model}, {mode} ...", file=sys.stderr, flush=True)  # which case, should one crash
        t = seconds(fn, *fn_args, repeats=args.repeats)
        pairs = fragments * LIGHTS if path == "renderer" else args.pairs
        rows.append({"case": f"{path}, {model}, {mode}", "path": path, "model": model, "mode": mode,
                     "pairs": pairs, "seconds": t, "pairs_per_second": None if tables else pairs / t})
    # per pair, relative to the full model's forward pass on the same path; a gradient also
    # relative to the forward pass of what it differentiates
    forward = {(row["path"], row["model"]): row["seconds"] / row["pairs"] for row in rows if row["mode"] == "forward"}
    for row in rows:
        row["relative_to_forward"] = row["seconds"] / (forward[row["path"], "full"] * row["pairs"])
        if row["mode"] == "gradient":
            row["relative_to_own_forward"] = row["seconds"] / (forward[row["path"], row["model"]] * row["pairs"])

    print(f"{'case':52s} {'seconds':>9s} {'pairs/s':>10s} {'x full fwd':>10s} {'x own fwd':>9s}")
    for row in rows:
        rate = f"{row['pairs_per_second']:.3g}" if row["pairs_per_second"] else "-"
        own = f"{row['relative_to_own_forward']:9.2f}" if "relative_to_own_forward" in row else f"{'-':>9s}"
        print(f"{row['case']:52s} {row['seconds']:9.4f} {rate:>10s} {row['relative_to_forward']:10.2f} {own}")
    result = {
        "pairs": args.pairs,
        "dtype": "float32",
        "device": str(jax.devices()[0]),
        "cpu_count": jax.local_device_count(),
        "machine": platform.processor() or platform.machine(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
