"""Renderer benchmark: precompute and render times, fragment counts and memory for the 100k wig.

For each film size and light count: ``prepare_scene`` (visibility, hair counts, angles; cache
off) timed, then again for its peak traced memory, then ``render_linear``, jitted, timed after its first
(compiling) call, with two shaders: ``LobeCostShader`` (three Gaussian lobes, about thirty
transcendental operations per fragment and light: the renderer's own cost) and the AFC shader
with its default preset (the real one). Prints a table and writes benchmarks/results/render.json.

    .venv/bin/python benchmarks/bench_render.py [--sizes 256 512 1024] [--lights 1 8]

Each column is one entry of COLUMNS, computed from the measurements of a row; a comparison with
Mitsuba's render time is one more measurement and one more column.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
import tracemalloc
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from afhfit.groom.procedural import wig
from afhfit.io.presets import default_preset
from afhfit.render import prepare_scene, render_linear
from afhfit.scene import scene_from_dict
from afhfit.shading import shader_for
from afhfit.shading.base import AbstractShader, channels

RESULTS = Path(__file__).parent / "results" / "render.json"
LIGHT_DIRECTIONS = [  # travel directions around the head: key, back, sides, top, three-quarters
    [0.0, -0.25, -1.0], [0.0, -0.3, 1.0], [1.0, -0.2, -0.2], [-1.0, -0.2, -0.2],
    [0.0, -1.0, -0.1], [0.6, -0.5, -0.6], [-0.6, 0.2, 0.7], [0.4, -0.8, 0.5],
]
RENDER_REPEATS = 3


class LobeCostShader(AbstractShader):
    """Three longitudinal Gaussians times azimuthal terms, Fresnel-like powers, per-channel
    attenuation by the hair count: about thirty transcendental operations per evaluation."""

    name = "lobe-cost"

    def single_scattering(self, params, geom):
        theta_h = 0.5 * (geom.theta_i + geom.theta_r)
        theta_d = 0.5 * (geom.theta_r - geom.theta_i)
        total = 0.0
        for shift, width, colour in params["lobes"]:
            longitudinal = jnp.exp(-0.5 * ((theta_h - shift) / width) ** 2) / (width * jnp.sqrt(2 * jnp.pi))
            azimuthal = jnp.cos(0.5 * geom.phi) ** 2 + jnp.exp(-((jnp.abs(geom.phi) - jnp.pi) ** 2) / 0.3)
            fresnel = jnp.power(1 - jnp.abs(jnp.cos(theta_d)), 5.0)
            lobe = longitudinal * azimuthal * (0.04 + 0.96 * fresnel)
            total = total + channels(colour, lobe) * lobe  # channels first, as every shader
        return total / jnp.cos(theta_d) ** 2

    def radiance(self, params, geom, table=None):
        attenuation = jnp.exp(-channels(params["absorption"], geom.hair_count) * geom.hair_count)
        return self.single_scattering(params, geom) * jnp.cos(geom.theta_i) * attenuation


LOBE_PARAMS = {
    "lobes": [(jnp.float32(-0.08), jnp.float32(0.1), jnp.array([1.0, 0.9, 0.8])),
              (jnp.float32(0.04), jnp.float32(0.05), jnp.array([0.8, 0.5, 0.3])),
              (jnp.float32(0.12), jnp.float32(0.2), jnp.array([0.6, 0.4, 0.2]))],
    "absorption": jnp.array([0.2, 0.3, 0.5]),
}


def time_render(shader, params, prepared) -> tuple[float, float]:
    """(median render time, compile time) of the jitted render_linear, seconds."""
    render = jax.jit(render_linear, static_argnums=0)
    start = time.perf_counter()
    render(shader, params, prepared).block_until_ready()
    first_call = time.perf_counter() - start
    times = []
    for _ in range(RENDER_REPEATS):
        start = time.perf_counter()
        render(shader, params, prepared).block_until_ready()
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    return median, first_call - median


def make_scene(size: int, n_lights: int):
    return scene_from_dict({
        "camera": {"origin": [0.0, 0.4, 9.0], "target": [0.0, -0.55, 0.0], "up": [0.0, 1.0, 0.0], "fov": 30.0,
                   "width": size, "height": size},
        "light": [{"name": f"light{k}", "direction": d} for k, d in enumerate(LIGHT_DIRECTIONS[:n_lights])],
        "render": {"cache": False},
    })


def measure(groom, size: int, n_lights: int) -> dict:
    """Times (s), counts and memory (MB) of preparing and rendering one configuration."""
    scene = make_scene(size, n_lights)
    start = time.perf_counter()
    prepared = prepare_scene(scene, groom)
    precompute = time.perf_counter() - start
    # the peak from a second, traced preparation: tracing every allocation serialises the threads
    # (the 8-light preparation of the 100k wig: 109 s traced, 52 s untraced)
    tracemalloc.start()
    prepare_scene(scene, groom)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    render_s, compile_s = time_render(LobeCostShader(), LOBE_PARAMS, prepared)
    preset = default_preset("afc")
    afc_s, _ = time_render(shader_for(preset.shader, preset.params), preset.params, prepared)
    stats = prepared.stats
    return {
        "size": size, "lights": n_lights,
        "fragments": stats["fragments"], "fragments_per_covered_pixel": stats["fragments_per_covered_pixel"],
        "dropped_weight_fraction": stats["dropped_weight_fraction"], "camera_rays": stats["camera_rays"],
        "precompute_s": precompute, "fragments_s": stats["fragments_s"],
        "shadows_s": stats["shadows_s"],
        "render_s": render_s, "compile_s": compile_s, "render_afc_s": afc_s,
        "precompute_peak_mb": traced_peak / 2**20,
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


COLUMNS = [  # (header, format, key)
    ("size", "{:>5}", "size"), ("lights", "{:>6}", "lights"),
    ("fragments", "{:>10,}", "fragments"), ("frag/px", "{:>7.1f}", "fragments_per_covered_pixel"),
    ("dropped", "{:>8.2%}", "dropped_weight_fraction"),
    ("precompute s", "{:>12.2f}", "precompute_s"), ("(visib. s", "{:>9.2f}", "fragments_s"),
    ("shadows s)", "{:>10.2f}", "shadows_s"), ("render s", "{:>8.3f}", "render_s"),
    ("compile s", "{:>9.2f}", "compile_s"), ("AFC render s", "{:>12.3f}", "render_afc_s"),
    ("peak MB", "{:>8.0f}", "precompute_peak_mb"),
    ("max RSS MB", "{:>10.0f}", "max_rss_mb"),
]


def table(rows: list[dict]) -> str:
    widths = [len(f.format(rows[0][key])) if rows else len(h) for h, f, key in COLUMNS]
    lines = ["  ".join(h.rjust(max(w, len(h))) for (h, _, _), w in zip(COLUMNS, widths))]
    for row in rows:
        lines.append("  ".join(f.format(row[key]).rjust(max(w, len(h))) for (h, f, key), w in zip(COLUMNS, widths)))
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    parser.add_argument("--lights", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--strands", type=int, default=100_000)
    args = parser.parse_args()

    start = time.perf_counter()
    groom = wig(strands=args.strands, seed=0)
    groom_s = time.perf_counter() - start
    rows = [measure(groom, size, n) for size in args.sizes for n in args.lights]
    print(f"wig: {groom.n_strands:,} strands, {groom.n_points:,} points, generated in {groom_s:.1f} s")
    print(table(rows))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "benchmark": "render", "strands": groom.n_strands, "points": groom.n_points, "groom_s": groom_s,
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor(), "jax": jax.__version__},
        "rows": rows,
    }, indent=2))
    print(f"written {RESULTS}")


if __name__ == "__main__":
    main()
