"""``afhfit study SCENE --out DIR``: the paper's evaluation (section 7) with a fitter for an artist.

The three shaders of the user study, afc (the artist-friendly one), research (Marschner with
Dual Scattering) and production (Kajiya-Kay with tweaks), are each fitted to the same train
lights and scored on every light. The paper ranked the artists' renders of all eight lights
against the photographs (Fig. 16); here every light ranks the shaders by relative RMSE (1 is
best), and the shaders are ordered by their mean heldout rank: how well a shader's controls,
set on the train lights, hold under lighting they were not set for. The summary gives the mean
appearance error (report.appearance_rmse) beside: relative RMSE is ruled by the darkest lights.

Writes DIR/<shader>/ (each fit's outputs, as ``afhfit fit``), DIR/study.json and DIR/study.png,
and prints the table.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..scene import load_scene
from .report import SPLITS, write_json

SHADERS = ("afc", "research", "production")
METRIC = "relative_rmse_coarse"
STUDY_FORMAT = "afhfit-study"


def ranks(results: list[dict]) -> dict[str, dict[str, int]]:
    """{light: {shader: rank}} by relative RMSE, 1 the lowest (ties share the better rank)."""
    lights = [row["name"] for row in results[0]["lights"]]
    out = {}
    for k, light in enumerate(lights):
        errors = {result["shader"]: result["lights"][k][METRIC] for result in results}
        out[light] = {shader: 1 + sum(other < error for other in errors.values()) for shader, error in errors.items()}
    return out


def study_summary(results: list[dict]) -> list[dict]:
    """Per shader: mean error and mean rank per split, fit time; ordered by mean heldout rank
    (mean train rank where no light is heldout)."""
    light_ranks = ranks(results)
    rows = []
    for result in results:
        row = {"shader": result["shader"], "seconds": result["seconds"]}
        for split in SPLITS:
            lights = [light for light in result["lights"] if light["split"] == split]
            row[f"{split}_error"] = float(np.mean([light[METRIC] for light in lights])) if lights else None
            appearance = [light["appearance_rmse"] for light in lights if light.get("appearance_rmse") is not None]
            row[f"{split}_appearance"] = float(np.mean(appearance)) if appearance else None
            row[f"{split}_rank"] = (
                float(np.mean([light_ranks[light["name"]][result["shader"]] for light in lights])) if lights else None
            )
        rows.append(row)
    key = "heldout_rank" if all(row["heldout_rank"] is not None for row in rows) else "train_rank"
    return sorted(rows, key=lambda row: row[key])


def format_study(results: list[dict], summary: list[dict]) -> str:
    light_ranks = ranks(results)
    by_shader = {result["shader"]: result for result in results}
    names = [row["name"] for row in results[0]["lights"]]
    splits = {row["name"]: row["split"] for row in results[0]["lights"]}
    width = max(len(n) for n in names + ["light"])
    order = [row["shader"] for row in summary]
    header = f"{'light':<{width}}  {'split':<8}" + "".join(f" {shader:>16}" for shader in order)
    lines = ["relative RMSE at 4x4 (rank) per light", header]
    for split in SPLITS:
        for k, name in enumerate(names):
            if splits[name] != split:
                continue
            cells = "".join(
                f" {by_shader[s]['lights'][k][METRIC]:>11.4f} ({light_ranks[name][s]})" for s in order
            )
            lines.append(f"{name:<{width}}  {split:<8}{cells}")
    lines.append("")
    lines.append(f"{'shader':<12} {'train err':>10} {'heldout err':>12} {'train app.':>11} {'heldout app.':>13} "
                 f"{'train rank':>11} {'heldout rank':>13} {'fit s':>8}")
    for row in summary:
        cells = [_cell(row["train_error"], "10.4f"), _cell(row["heldout_error"], "12.4f"),
                 _cell(row["train_appearance"], "11.4f"), _cell(row["heldout_appearance"], "13.4f"),
                 _cell(row["train_rank"], "11.2f"), _cell(row["heldout_rank"], "13.2f"), f"{row['seconds']:8.1f}"]
        lines.append(f"{row['shader']:<12} " + " ".join(cells))
    return "\n".join(lines)


def _cell(value, form: str) -> str:
    return format(value, form) if value is not None else format("-", form.rstrip("f").split(".")[0] + "s")


def run_study(scene, out: Path, shaders=SHADERS, solver: str | None = None, progress=sys.stderr) -> dict:
    """Fit every shader, write each fit's outputs under ``out``, and the study's table and figure."""
    from . import fit
    from .figures import save_figure, study_figure

    results = []
    for shader in shaders:
        result = fit(scene, shader, solver, out=out / shader, progress=progress)
        results.append({
            "shader": shader,
            "seconds": result.report["seconds"]["total"],
            "solver": result.report["solver"],
            "iterations": result.report["iterations"],
            "lights": [{key: light[key] for key in ("name", "split", "relative_rmse", METRIC, "appearance_rmse", "psnr", "ssim")}
                       for light in result.report["lights"]],
        })
    summary = study_summary(results)
    study = {"format": STUDY_FORMAT, "version": 1, "scene": scene.name, "shaders": results,
             "ranks": ranks(results), "summary": summary}
    save_figure(study_figure(results), out / "study.png")
    write_json(out / "study.json", study)
    return study


def study_command(args) -> int:
    """``afhfit study SCENE --out DIR``."""
    from .solve import enable_compilation_cache

    enable_compilation_cache()
    scene = load_scene(args.scene)
    study = run_study(scene, Path(args.out), solver=getattr(args, "solver", None))
    print(format_study(study["shaders"], study["summary"]))
    print(f"wrote {Path(args.out) / 'study.json'} and study.png", file=sys.stderr)
    return 0
