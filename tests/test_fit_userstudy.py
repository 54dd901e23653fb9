"""The bundled user-study references (Mitsuba path traces, 8 lights: 4 train, 4 heldout), fitted
end to end through the command line, and by notebooks/fit_userstudy.ipynb, at 64 x 64 (the
256 x 256 references box-downsampled 4 x 4, which is what a 64 x 64 camera with 4 x 4
supersampling sees), then scored again by `afhfit eval`.

The bound: the heldout lights' mean relative RMSE after 4 x 4 box-downsampling (report.py) below
HELDOUT_BOUND = 0.6. Measured: 0.46 with the default [fit] settings at 64 x 64, and below the
bound with the reduced budget here (FIT_TABLE, about two minutes on two cores); the default
preset scores 1.40. For scale, the references' own Monte Carlo noise is about 0.22 per pixel at
256 x 256 (reference_images/userstudy/settings.json) and the AFC shader, the renderer's shadowing
and the path tracer's hair BSDF differ, so no controls reach 0.

Both tests are in this file so that they run one after the other on one worker: the second finds
the scene's precomputation and the fit's compiled step in the run's caches (tests/conftest.py).
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from afhfit.fit.residuals import box_downsample
from afhfit.io.images import read_image, write_image

ROOT = Path(__file__).resolve().parents[1]
FACTOR = 4
HELDOUT_BOUND = 0.6
FIT_TABLE = "[fit]\nmax_steps = 12\nlevels = 2\npixels = 256\n"

pytestmark = pytest.mark.slow


def small_userstudy(folder: Path) -> Path:
    """configs/userstudy.toml at 1/FACTOR the resolution, references box-downsampled beside it."""
    text = (ROOT / "configs" / "userstudy.toml").read_text()
    size = 256 // FACTOR
    text = text.replace("width = 256", f"width = {size}").replace("height = 256", f"height = {size}")
    text = text.replace("../reference_images/userstudy/", "")
    for name in re.findall(r'reference = "(\w+)\.exr"', text):
        rgb, alpha = read_image(ROOT / "reference_images" / "userstudy" / f"{name}.exr")
        image = np.concatenate([rgb, alpha[..., None]], axis=-1)[None]
        write_image(folder / f"{name}.exr", np.ascontiguousarray(box_downsample(image, FACTOR)[0], np.float32))
    path = folder / "scene.toml"
    path.write_text(text + "\n" + FIT_TABLE)
    return path


def afhfit(*arguments) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "afhfit", *map(str, arguments)], capture_output=True, text=True,
                          cwd=ROOT, timeout=1200)


def test_userstudy_fit_and_eval_through_the_command_line(tmp_path):
    scene = small_userstudy(tmp_path)
    out = tmp_path / "fit"
    done = afhfit("fit", scene, "--out", out)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "train mean" in done.stdout and "heldout mean" in done.stdout and "fit: afc with lm" in done.stdout
    assert " lm  stage 1/2  it    1  loss" in done.stderr  # a progress line per iteration

    lights = ["front", "back", "right", "top", "front_left", "back_left", "top_back", "low_right"]
    for name in ["preset.json", "report.json", "comparison.png", "convergence.png"] + [f"renders/{n}.exr" for n in lights]:
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert [row["split"] for row in report["lights"]] == ["train"] * 4 + ["heldout"] * 4
    heldout = report["summary"]["heldout"]["relative_rmse_coarse"]
    assert heldout < HELDOUT_BOUND, report["summary"]
    assert report["traces"][0]["heldout"], "heldout error recorded against time"
    rgba, alpha = read_image(out / "renders" / "front.exr")
    assert alpha is not None and rgba.shape == (64, 64, 3)

    evaluated = afhfit("eval", scene, "--preset", out / "preset.json", "--out", tmp_path / "eval")
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    again = json.loads((tmp_path / "eval" / "report.json").read_text())
    np.testing.assert_allclose(again["summary"]["heldout"]["relative_rmse_coarse"], heldout, rtol=1e-3)
    assert "heldout mean" in evaluated.stdout


def test_userstudy_notebook_runs(monkeypatch):
    """The notebook runs from top to bottom with a small iteration budget."""
    monkeypatch.setenv("AFHFIT_ROOT", str(ROOT))
    monkeypatch.setenv("AFHFIT_NOTEBOOK_SIZE", "64")
    monkeypatch.setenv("AFHFIT_NOTEBOOK_FIT", "max_steps = 4\nlevels = 2\npixels = 256")
    notebook = nbformat.read(ROOT / "notebooks" / "fit_userstudy.ipynb", as_version=4)
    NotebookClient(notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.get("outputs", [])]
    assert not [output for output in outputs if output.get("output_type") == "error"]
    images = [output for output in outputs if "image/png" in output.get("data", {})]
    assert len(images) >= 3  # references, comparison, convergence
    text = "".join(output.get("text", "") for output in outputs)
    assert "heldout mean" in text and "preset.json" in text
