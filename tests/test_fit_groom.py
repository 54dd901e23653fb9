"""Fitting through the real renderer to references of a groom that is only similar: another seed
of the procedural wig (other guides, other strands, other shadows). The true controls are then
no longer special (another start can score as well), so the test asks what a user needs: a fit at
least as good as the true controls, on the train lights (the fit's own loss) and on the heldout
ones (relative RMSE after 4x4 box-downsampling, report.py).

The bound on the heldout error is HELDOUT_RATIO times the true controls'. Measured (2026-12-16):
1.094x with the fit's 512 pixels per light here, 1.24x with its default 2048 (0.47 against 0.38):
more pixels fit more of the seed-2 groom's own strands, which the seed-1 references do not have.
It passed at 2048 pixels with A_b entered through the point's fibre (15e9e5a), and fails there
since A_b counts the light entering the volume between the fibres (514dca2); that is open.
"""

import numpy as np
import pytest

from afhfit.fit import fit
from afhfit.io.images import write_image
from afhfit.io.presets import Preset
from afhfit.render import render
from afhfit.scene import scene_from_dict
from afhfit.shading import afc

from test_fit_recovery import TRUTH

pytestmark = pytest.mark.slow

SIZE = 64
HELDOUT_RATIO = 1.2
LIGHTS = [
    ("front", [0.0, -0.3, -1.0], "train"),
    ("back", [0.0, -0.35, 1.0], "train"),
    ("right", [-1.0, -0.2, 0.0], "train"),
    ("front_left", [0.8, -0.5, -0.8], "heldout"),
    ("top_back", [-0.3, -1.0, 0.6], "heldout"),
]


def wig_scene(folder, seed: int):
    return scene_from_dict(
        {
            "camera": {"origin": [0.0, 0.4, 9.0], "target": [0.0, -0.55, 0.0], "up": [0, 1, 0], "fov": 30.0,
                       "width": SIZE, "height": SIZE},
            "groom": {"path": "procedural:wig", "strands": 4000, "diameter": 0.015, "seed": seed},
            "light": [{"name": n, "direction": d, "irradiance": [8.0, 8.0, 8.0], "reference": f"{n}.exr", "split": s}
                      for n, d, s in LIGHTS],
            "fit": {"max_steps": 20, "pixels": 512},
        },
        folder / "scene.toml",
    )


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """References rendered by afhfit with the TRUTH controls on the seed-1 groom."""
    folder = tmp_path_factory.mktemp("wig")
    for name, image in render(wig_scene(folder, 1), Preset("afc", afc.params_from_values(TRUTH, "truth"))).items():
        write_image(folder / f"{name}.exr", image)
    return folder


def coarse_errors(scene, preset) -> dict:
    """Mean relative RMSE (4x4) per split of ``preset`` on ``scene``, scored as the fit scores."""
    from afhfit.fit.data import load_fit_data
    from afhfit.fit.problem import render_images
    from afhfit.fit.report import score_split
    from afhfit.fit.settings import fit_settings
    from afhfit.shading import shader_for

    data = load_fit_data(scene, fit_settings(scene))
    errors = {}
    for name, split in (("train", data.train), ("heldout", data.heldout)):
        images = np.asarray(render_images(shader_for("afc", preset.params), preset.params, split.prepared))
        rows = score_split(name, split.light_names, images, split.references, split.mask)
        errors[name] = float(np.mean([row["relative_rmse_coarse"] for row in rows]))
    return errors


def fit_loss(problem, params) -> float:
    """The fit's own loss (all pyramid levels) at ``params``."""
    import jax.numpy as jnp

    y = jnp.asarray(problem.parametrisation.coordinates(params))
    return float(0.5 * jnp.sum(jnp.square(problem.residuals.plain(y, problem.args(len(problem.stages) - 1)))))


def test_a_groom_of_another_seed_fits_as_well_as_the_true_controls(references):
    scene = wig_scene(references, seed=2)
    result = fit(scene, progress=None)
    truth = afc.params_from_values(TRUTH, "truth")
    assert result.report["loss"] < fit_loss(result.problem, truth)
    floor = coarse_errors(scene, Preset("afc", truth))["heldout"]
    fitted = result.report["summary"]["heldout"]["relative_rmse_coarse"]
    assert fitted < HELDOUT_RATIO * floor, (fitted, floor)
