"""Where the research fit's bias comes from: its controls' shift, split by light and by part of the light transport.

The research shader at the very material that made a bundled reference set should render it; the
fit moves away from that material as far as afhfit's light transport differs from Mitsuba's. To
first order the fit ends one Gauss-Newton step from the truth y*:

    dy = -J^+ r(y*),     d(controls) = G dy,

with r the fit's residuals (fit/residuals.py: the last stage, every pyramid level, the fit's pixel
blocks) against the references, J = dr/dy and G = d(controls)/dy at y*. r is a sum of pieces, and
so, to first order, is the shift: the piece (light l, part c) is r(y*) against a reference that is
afhfit's own render at y* except for part c of light l, which is Mitsuba's (c = direct: afhfit's
direct light against the set's max_depth 2 render; c = multiple: afhfit's multiple scattering against
Mitsuba's full minus direct). The residual space (its mean m and eps) stays the references' for
every piece, so the pieces are on the fit's own scale. The rows "every light" put all lights' part c
in at once. The references' own noise is in the "multiple" pieces (the full renders are the noisier).

    .venv/bin/python benchmarks/bench_fit_bias.py [--sets userstudy,brown]

Prints a table per set (each control's shift, and as a share of the tolerance the recovery target
gives it: ior 0.1, beta_m 10%, beta_n 15%, tilt 0.75 deg, each absorption channel 20%), writes
benchmarks/results/fit_bias.json and fit_bias.png (the shares as bars, per piece: a colour per light,
hatched for the multiple scattering).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import afhfit  # noqa: E402
from afhfit.fit.data import load_fit_data  # noqa: E402
from afhfit.fit.problem import make_problem, split_residual_data  # noqa: E402
from afhfit.fit.settings import fit_settings  # noqa: E402
from afhfit.io.atomic import write_text_atomic  # noqa: E402
from afhfit.io.images import read_reference  # noqa: E402
from bench_transport import SETS, research_preset, set_bsdf  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
# the research fit's recovery targets (issue 10): (absolute or relative, tolerance)
TOLERANCE = {"ior": ("abs", 0.1), "longitudinal_roughness": ("rel", 0.10), "azimuthal_roughness": ("rel", 0.15),
             "cuticle_tilt": ("abs", 0.75), "absorption[r]": ("rel", 0.20), "absorption[g]": ("rel", 0.20),
             "absorption[b]": ("rel", 0.20)}
PARTS = ("direct", "multiple")


def share_of_tolerance(name: str, shift: float, truth: float) -> float | None:
    """``shift`` of control ``name`` as a share of its recovery tolerance (None: no target)."""
    if name not in TOLERANCE:
        return None
    kind, tolerance = TOLERANCE[name]
    return shift / (tolerance * (abs(truth) if kind == "rel" else 1.0))


def bias_on_set(name: str) -> dict:
    """The Gauss-Newton shift from the truth and its pieces (module docstring) on one bundled set."""
    started = time.perf_counter()
    scene = afhfit.load_scene(ROOT / SETS[name])
    folder = ROOT / "reference_images" / name
    preset = research_preset(set_bsdf(name))
    settings = fit_settings(scene)
    data = load_fit_data(scene, settings)
    problem = make_problem(data, "research", preset.params, settings)
    train, par = data.train, problem.parametrisation
    y = jnp.asarray(par.coordinates(preset.params))  # the truth itself, not the start make_problem rescales
    weights = problem.args(len(problem.stages) - 1)[1]
    residual, jacobian = problem.residuals.with_jacobian(y, (problem.data, weights))
    to_controls = np.asarray(jax.jacobian(par.preset_values)(y), np.float64) @ np.linalg.pinv(np.asarray(jacobian, np.float64))

    def shift(reference: np.ndarray) -> np.ndarray:
        target = split_residual_data(dataclasses.replace(train, references=np.maximum(reference, 0.0)), settings,
                                     problem.column, space=problem.data.space)
        return -to_controls @ np.asarray(problem.residuals.plain(y, (target, weights)), np.float64)

    passes = afhfit.render_passes(scene, preset, light_names=list(train.light_names))
    ours = {part: np.stack([passes[light][part] for light in train.light_names]) for part in PARTS}
    lights = [next(light for light in scene.lights if light.name == n) for n in train.light_names]
    direct = np.stack([read_reference(folder / "direct" / f"{light.name}.exr", light, scene.camera.width,
                                      scene.camera.height)[0] for light in lights])
    theirs = {"direct": direct, "multiple": train.references - direct}
    own = ours["direct"] + ours["multiple"]
    prepared_s = time.perf_counter() - started
    pieces = {"all": -to_controls @ np.asarray(residual, np.float64)}
    for part in PARTS:
        pieces[f"every light / {part}"] = shift(own - ours[part] + theirs[part])
    for k, light in enumerate(train.light_names):
        for part in PARTS:
            reference = own.copy()
            reference[k] += theirs[part][k] - ours[part][k]
            pieces[f"{light} / {part}"] = shift(reference)
    truth = dict(zip(par.value_names, np.asarray(par.preset_values(y), np.float64).tolist()))
    rows = {piece: {n: {"shift": float(v), "of_tolerance": share_of_tolerance(n, float(v), truth[n])}
                    for n, v in zip(par.value_names, values)} for piece, values in pieces.items()}
    return {"truth": truth, "train_lights": list(train.light_names), "pieces": rows,
            "prepare_s": prepared_s, "attribution_s": time.perf_counter() - started - prepared_s}


def print_set(name: str, result: dict) -> None:
    names = list(result["truth"])
    print(f"\n{name}: research controls' shift from the truth, one Gauss-Newton step "
          f"(share of the recovery tolerance in brackets; {result['prepare_s']:.0f} s to prepare, "
          f"{result['attribution_s']:.0f} s to attribute)")
    print("piece".ljust(24) + "".join(n[:22].rjust(24) for n in names))
    print("truth".ljust(24) + "".join(f"{result['truth'][n]:24.4f}" for n in names))
    for piece, row in result["pieces"].items():
        cells = [f"{row[n]['shift']:+.4f}" + ("" if row[n]["of_tolerance"] is None else f" ({row[n]['of_tolerance']:+.2f})")
                 for n in names]
        print(piece.ljust(24) + "".join(c.rjust(24) for c in cells))


def figure(results: dict, path: Path) -> None:
    """Per set, the pieces' shifts as shares of each control's tolerance (bars per piece)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(9, 3.2 * len(results)), squeeze=False)
    for (name, result), ax in zip(results.items(), axes[:, 0]):
        names = [n for n in result["truth"] if n in TOLERANCE]
        pieces = [p for p in result["pieces"] if not p.startswith("every light")]
        width = 0.8 / len(pieces)
        for j, piece in enumerate(pieces):
            shares = [result["pieces"][piece][n]["of_tolerance"] for n in names]
            light = piece.split(" / ")[0]
            colour = "black" if piece == "all" else plt.cm.tab10(result["train_lights"].index(light))
            ax.bar(np.arange(len(names)) + (j - (len(pieces) - 1) / 2) * width, shares, width, label=piece,
                   color=colour, hatch="////" if piece.endswith("multiple") else None, edgecolor="white", linewidth=0)
        ax.axhline(1, color="grey", lw=0.8, ls="--"), ax.axhline(-1, color="grey", lw=0.8, ls="--"), ax.axhline(0, color="black", lw=0.5)
        ax.set_xticks(np.arange(len(names)), [n.replace("_roughness", " rough.") for n in names], fontsize=8)
        ax.set_ylabel("shift / tolerance")
        ax.set_title(f"{name}: the research fit's shift from the true material, by piece (Gauss-Newton step)", fontsize=9)
    axes[0, 0].legend(fontsize=6, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", default="userstudy,brown")
    args = parser.parse_args(argv)
    RESULTS.mkdir(exist_ok=True)
    results = {name: bias_on_set(name) for name in args.sets.split(",")}
    for name, result in results.items():
        print_set(name, result)
    write_text_atomic(RESULTS / "fit_bias.json", json.dumps(results, indent=2))
    figure(results, RESULTS / "fit_bias.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
