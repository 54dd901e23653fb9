"""Fit benchmark: time to converge and heldout error per image size and solver.

For each film size, the user-study scene (configs/userstudy.toml: the 100k-strand wig, 4 train
and 4 heldout lights) is fitted with each solver asked for, and from the fit's own records:

- converge s: solver seconds until the loss is within 1% of its final value (on the last
  pyramid stage, whose loss is the final one; the earlier stages' time is included);
- solver s, iterations, compile s and prepare s (visibility, shadows; the renderer's cache off
  would make it longer, see bench_render.py), and the whole fit's wall time;
- heldout: mean relative RMSE of the heldout lights after 4x4 box-downsampling (report.py).

References: the bundled Mitsuba path traces (256 x 256), box-downsampled for smaller films. For a
film larger than the path traces (512 x 512) the references are rendered by afhfit itself with
the controls found at 256 x 256 (the defaults if 256 is not run; "afhfit" in the table): no model
mismatch there, so its heldout error measures the optimiser, not the model.

    .venv/bin/python benchmarks/bench_fit.py [--sizes 128,256,512] [--solvers lm,dogleg,bfgs,adam]

Prints a table; writes benchmarks/results/fit.json and fit.png (heldout error against solver
seconds, one line per size and solver).
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from afhfit.fit import fit  # noqa: E402
from afhfit.fit.residuals import box_downsample  # noqa: E402
from afhfit.fit.solve import enable_compilation_cache  # noqa: E402
from afhfit.io.atomic import write_text_atomic  # noqa: E402
from afhfit.io.images import read_image, write_image  # noqa: E402
from afhfit.io.presets import default_preset  # noqa: E402
from afhfit.render import render  # noqa: E402
from afhfit.scene import load_scene  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
REFERENCE_SIZE = 256
CONVERGED = 0.01  # "converged": loss within this fraction of its final value


def scene_at(size: int, folder: Path, preset_for_synthetic=None) -> tuple[Path, str]:
    """The user-study scene at ``size`` in ``folder`` with its references; (path, reference source)."""
    text = (ROOT / "configs" / "userstudy.toml").read_text()
    text = text.replace("width = 256", f"width = {size}").replace("height = 256", f"height = {size}")
    text = text.replace("../reference_images/userstudy/", "")
    path = folder / "scene.toml"
    path.write_text(text)
    names = re.findall(r'reference = "(\w+)\.exr"', text)
    if size <= REFERENCE_SIZE and REFERENCE_SIZE % size == 0:
        for name in names:
            rgb, alpha = read_image(ROOT / "reference_images" / "userstudy" / f"{name}.exr")
            image = np.concatenate([rgb, alpha[..., None]], axis=-1)[None]
            write_image(folder / f"{name}.exr", np.ascontiguousarray(box_downsample(image, REFERENCE_SIZE // size)[0], np.float32))
        return path, "mitsuba"
    for name, image in render(load_scene(path), preset_for_synthetic or default_preset("afc")).items():
        write_image(folder / f"{name}.exr", image)
    return path, "afhfit"


def converge_seconds(trace: dict) -> float:
    """Solver seconds until the loss is within CONVERGED of the final loss, on the last stage."""
    last = max(point["stage"] for point in trace["iterations"])
    points = [point for point in trace["iterations"] if point["stage"] == last]
    final = points[-1]["loss"]
    return next(point["time"] for point in points if point["loss"] <= (1 + CONVERGED) * final)


def run(sizes, solvers) -> list[dict]:
    rows, synthetic_preset = [], None
    for size in sizes:
        with tempfile.TemporaryDirectory() as folder:
            path, source = scene_at(size, Path(folder), synthetic_preset)
            started = time.perf_counter()
            result = fit(load_scene(path), "afc", ",".join(solvers), progress=None)
            wall = time.perf_counter() - started
        if size == REFERENCE_SIZE:
            synthetic_preset = result.preset
        for run_, trace in zip(result.runs, result.report["traces"]):
            rows.append({
                "size": size,
                "references": source,
                "solver": run_.solver,
                "converge_s": converge_seconds(trace),
                "solver_s": trace["iterations"][-1]["time"],
                "iterations": run_.steps,
                "compile_s": trace["compile_seconds"],
                "prepare_s": result.report["seconds"]["prepare"],
                "wall_s": wall,
                "loss": run_.loss,
                "heldout_tracked": trace["heldout"][-1]["error"] if trace["heldout"] else None,
                "trace": trace,
            })
        best = result.report["solver"]
        for row in rows[-len(result.runs):]:
            if row["solver"] == best:
                row["heldout"] = result.report["summary"]["heldout"]["relative_rmse_coarse"]
                row["train"] = result.report["summary"]["train"]["relative_rmse_coarse"]
        print(table(rows[-len(result.runs):]), flush=True)
    return rows


COLUMNS = [  # key, width, format, label
    ("size", 5, "d", "size"), ("references", 8, "s", "refs"), ("solver", 7, "s", "solver"),
    ("converge_s", 10, ".1f", "converge s"), ("solver_s", 9, ".1f", "solver s"), ("iterations", 6, "d", "iters"),
    ("compile_s", 9, ".1f", "compile s"), ("prepare_s", 9, ".1f", "prepare s"), ("wall_s", 7, ".1f", "wall s"),
    ("loss", 10, ".1f", "loss"), ("heldout_tracked", 8, ".3f", "tracked"), ("train", 7, ".3f", "train"),
    ("heldout", 8, ".3f", "heldout"),
]


def table(rows) -> str:
    """One line per (size, solver); train and heldout (4x4 relative RMSE, all pixels) for the best
    solver of a size, tracked: heldout error on the fit's pixel blocks, for every solver."""
    lines = [" ".join(f"{label:>{width}}" for _, width, _, label in COLUMNS)]
    for row in rows:
        lines.append(" ".join(
            f"{row[key]:>{width}{form}}" if row.get(key) is not None else f"{'-':>{width}}" for key, width, form, _ in COLUMNS
        ))
    return "\n".join(lines)


def plot(rows, path: Path) -> None:
    from afhfit.fit.figures import SOLVER_COLOURS, save_figure
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 4), layout="constrained")
    axis = figure.subplots()
    styles = ["-", "--", ":", "-."]
    sizes = sorted({row["size"] for row in rows})
    for row in rows:
        points = row["trace"]["heldout"]
        if points:
            axis.plot([p["time"] for p in points], [p["error"] for p in points], styles[sizes.index(row["size"]) % 4],
                      color=SOLVER_COLOURS.get(row["solver"]), label=f"{row['solver']} {row['size']}^2 ({row['references']})")
    axis.set(xlabel="solver seconds", ylabel="heldout relative RMSE (fit's pixel blocks)", title="heldout error against time")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    save_figure(figure, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--solvers", default="lm")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    enable_compilation_cache()
    rows = run([int(s) for s in args.sizes.split(",")], args.solvers.split(","))
    print(table(rows))
    args.out.mkdir(parents=True, exist_ok=True)
    machine = {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()}
    write_text_atomic(args.out / "fit.json", json.dumps({"machine": machine, "rows": rows}, indent=1) + "\n")
    plot(rows, args.out / "fit.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
