"""Fit a shader's controls to reference images of the scene's train lights; score every light.

    result = afhfit.fit(scene, shader="afc")      # result.preset, result.report (dict)

The flow (each step its own module):

    settings.py  [fit] table -> FitSettings
    data.py      lights by split, references, masks, prepared scenes         once per scene
    problem.py   free controls -> y (params.py), initial guess, residuals    once per shader
                 (residuals.py: masked log radiance over an image pyramid)
    solve.py     one or more solvers, coarse-to-fine stages, progress, Ctrl-C
    report.py    per-light scores, train and heldout apart; identifiability.py: standard errors
    figures.py   reference | fit | difference per light; loss and heldout error against time

``afhfit fit SCENE --out DIR`` is :func:`fit_command`; it writes DIR/preset.json,
DIR/report.json, DIR/renders/<light>.exr, DIR/comparison.png and DIR/convergence.png, each
file atomically, after everything has been computed.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.presets import Preset, default_preset, load_preset, save_preset
from ..scene import Scene, load_scene
from ..shading import shader_kind
from .data import FitData, load_fit_data, photo_summary
from .identifiability import describe, problem_identifiability
from .params import free_controls
from .problem import Problem, make_problem, render_images
from .report import REPORT_FORMAT, REPORT_VERSION, format_fit_summary, split_scores, summary, write_json
from .settings import FitSettings, fit_settings, solver_names
from .solve import Run, best_run, enable_compilation_cache, run_solver


@dataclass
class FitResult:
    """The fitted preset, the report (report.json's content), the renders of every light
    ({name: (H, W, 4) linear RGBA, A = coverage}) and every solver's run."""

    preset: Preset
    report: dict
    renders: dict[str, np.ndarray]
    runs: list[Run]
    problem: Problem


def start_preset(scene: Scene, settings: FitSettings, shader: str) -> Preset:
    """``[fit] start`` (a preset file, relative to the scene) or the shader's defaults."""
    if settings.start is None:
        return default_preset(shader)
    preset = load_preset(scene.base_dir / settings.start)
    if preset.shader != shader:
        raise InputError(f"{scene.base_dir / settings.start}: [fit].start is a '{preset.shader}' preset, not '{shader}'")
    return preset


def fit(scene: Scene | str | Path, shader: str = "afc", solver: str | None = None, out: str | Path | None = None,
        *, groom=None, progress=sys.stderr) -> FitResult:
    """Fit ``shader`` to the scene's train lights with ``solver`` ("lm", or several: "lm,bfgs";
    default the scene's ``[fit] solver``), render and score every light, and if ``out`` is given
    write the outputs there. ``groom`` replaces the scene's groom (a Groom object)."""
    started = time.perf_counter()
    scene = load_scene(scene) if isinstance(scene, (str, Path)) else scene
    settings = fit_settings(scene)
    solvers = solver_names(solver, settings)
    shader_kind(shader)
    start = start_preset(scene, settings, shader)
    free_controls(start.params, settings.freeze, f"{scene.path}: [fit].freeze")  # unknown names fail here, early
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    data = load_fit_data(scene, settings, groom)
    prepared_seconds = time.perf_counter() - started
    result = fit_data(data, shader, start.params, settings, solvers, scene.name, progress=progress,
                      started=started, prepared_seconds=prepared_seconds)
    if out is not None:
        write_fit_outputs(Path(out), result)
    return result


def fit_data(data: FitData, shader: str, start, settings: FitSettings, solvers, scene_name: str = "scene",
             *, progress=sys.stderr, started: float | None = None, prepared_seconds: float = 0.0) -> FitResult:
    """The fit itself, on data already read and prepared (fit() for scene files; tests)."""
    started = time.perf_counter() if started is None else started
    problem = make_problem(data, shader, start, settings)
    runs = []
    for name in solvers:
        runs.append(run_solver(problem, name, settings, progress))
        if not runs[-1].complete:
            break
    best = best_run(runs)
    fitted = time.perf_counter()
    params = problem.params(best.y)
    renders, lights = render_and_score(problem, best.y)
    identified = problem_identifiability(problem, best.y)
    report = fit_report(problem, runs, best, lights, identified, scene_name, settings,
                        {"total": fitted - started, "prepare": prepared_seconds,
                         "compile": sum(run.trace.compile_seconds for run in runs),
                         "solver": sum(run.trace.seconds for run in runs),
                         "report": time.perf_counter() - fitted})
    info = {"fit": {"scene": scene_name, "solver": best.solver, "loss": best.loss,
                    "train": report["summary"]["train"], "heldout": report["summary"]["heldout"]}}
    return FitResult(Preset(shader, params, info), report, renders, runs, problem)


def render_and_score(problem: Problem, y) -> tuple[dict[str, np.ndarray], list[dict]]:
    """RGBA renders of every light (the hair over black: the material, no camera) and the scores
    of those with references, the renders photographed as they were (data.photographed)."""
    data, renders, lights = problem.fit_data, {}, []
    for split_name, split in (("train", data.train), ("heldout", data.heldout)):
        if split is None:
            continue
        images = problem.render(y, split)
        renders.update(rgba(split.light_names, images, split.prepared.alpha))
        lights += split_scores(split_name, split, images)
    if data.unscored is not None:
        images = np.asarray(render_images(problem.shader, problem.params(y), data.unscored))
        renders.update(rgba(data.unscored.light_names, images, data.unscored.alpha))
    return renders, lights


def rgba(names, images: np.ndarray, alpha) -> dict[str, np.ndarray]:
    alpha = np.asarray(alpha, np.float32)[..., None]
    return {name: np.concatenate([images[k], alpha], axis=-1).astype(np.float32) for k, name in enumerate(names)}


def fit_report(problem: Problem, runs: list[Run], best: Run, lights: list[dict], identified: dict,
               scene_name: str, settings: FitSettings, seconds: dict) -> dict:
    par = problem.parametrisation
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "scene": scene_name,
        "shader": problem.kind,
        "solver": best.solver,
        "iterations": best.steps,
        "loss": best.loss,
        "interrupted": any(not run.complete for run in runs),
        "seconds": seconds,
        "lights": lights,
        "summary": summary(lights),
        "photo": photo_summary(problem.fit_data.photo),
        "controls": {
            "free": sorted(par.free, key=list(par.slots).index),
            "frozen": list(settings.freeze),
            "unseen": list(problem.unseen),
            "start_brightness_scale": problem.start_scale,
        },
        "residuals": {
            "space": "2 sqrt((eps + linear radiance) / mean)",
            "eps": float(problem.data.space.eps),
            "mean": float(problem.data.space.mean),
            "levels": [level.factor for level in problem.data.levels],
            "pixels": [int(level.index.shape[0]) for level in problem.data.levels],
        },
        "identifiability": identified,
        "solvers": [
            {
                "solver": run.solver,
                "loss": run.loss,
                "iterations": run.steps,
                "stages": run.stages_done,
                "solver_seconds": run.trace.seconds,
                "compile_seconds": run.trace.compile_seconds,
                "heldout_error": run.trace.heldout[-1]["error"] if run.trace.heldout else None,
                "interrupted": not run.complete,
            }
            for run in runs
        ],
        "traces": [run.trace.to_dict() for run in runs],
    }


def comparison_rows(result: FitResult) -> list[dict]:
    """What figures.comparison_figure draws: every scored light, the fit photographed as its
    reference was (data.photographed), with the camera's clipped pixels."""
    data, rows = result.problem.fit_data, []
    for split_name, split in (("train", data.train), ("heldout", data.heldout)):
        if split is None:
            continue
        shown = split.photographed(np.stack([result.renders[name][..., :3] for name in split.light_names]))
        for k, name in enumerate(split.light_names):
            rows.append({"name": name, "split": split_name, "reference": split.references[k], "render": shown[k],
                         "mask": split.mask[k], "clipped": None if split.clipped is None else split.clipped[k],
                         "exposure": None if data.photo is None else 1.0})
    return rows


def write_fit_outputs(out: Path, result: FitResult) -> None:
    """DIR/preset.json, report.json, renders/<light>.exr and the figures, each file atomically."""
    from ..io.images import write_image
    from .figures import comparison_figure, convergence_figure, save_figure

    figures = {"comparison.png": comparison_figure(comparison_rows(result)),
               "convergence.png": convergence_figure(result.report["traces"])}
    (out / "renders").mkdir(parents=True, exist_ok=True)
    for name, image in result.renders.items():
        write_image(out / "renders" / f"{name}.exr", image)
    for name, figure in figures.items():
        save_figure(figure, out / name)
    write_json(out / "report.json", result.report)
    save_preset(result.preset, out / "preset.json")


def fit_command(args) -> int:
    """``afhfit fit SCENE --out DIR [--shader S] [--solver a,b]``."""
    enable_compilation_cache()
    scene = load_scene(args.scene)
    shader = getattr(args, "shader", None) or scene.shader
    result = fit(scene, shader, getattr(args, "solver", None), out=args.out)
    print(format_fit_summary(result.report))
    lines = describe(result.report["identifiability"])
    if lines:
        print("least identified directions (identifiability in report.json):")
        print("\n".join(lines))
    print(f"wrote {Path(args.out) / 'preset.json'}, report.json, renders/ and plots", file=sys.stderr)
    return 0


__all__ = ["FitResult", "fit", "fit_command", "fit_data"]
