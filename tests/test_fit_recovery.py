"""Parameter recovery: images rendered with known controls are fitted back from another start.

The references are rendered by afhfit's own render_linear on a hand-built prepared scene
(tests/helpers.py, a few hundred fragments), so a perfect fit exists and the controls that the
images determine must come back.
"""

import numpy as np
import pytest

import afhfit.render as rendering
from afhfit.fit import data as fit_data_module
from afhfit.fit import fit_data
from afhfit.fit.residuals import reference_coverage
from afhfit.fit.settings import FitSettings
from afhfit.shading import afc, shader_for

from helpers import synthetic_prepared

pytestmark = pytest.mark.slow

TRUTH = {
    "r_color": [0.9, 0.85, 0.8],
    "r_intensity": 0.4,
    "r_shift": -7.0,
    "r_width": 6.5,
    "tt_color": [0.9, 0.7, 0.4],
    "tt_intensity": 0.8,
    "tt_shift": 3.5,
    "tt_width": 4.0,
    "tt_azimuthal_width": 20.0,
    "trt_color": [0.85, 0.6, 0.3],
    "trt_intensity": 0.35,
    "trt_shift": 9.0,
    "trt_width": 12.0,
    "glint_intensity": 0.8,
    "glint_width": 4.0,
    "glint_angle_range": [32.0, 42.0],
    "forward_color": [1.0, 0.9, 0.8],
    "forward_intensity": 1.3,
    "back_color": [1.0, 0.85, 0.7],
    "back_intensity": 0.8,
    "back_shift": 3.0,
    "back_width": 5.0,
}


def synthetic_split(params, seed: int, size: int = 24, lights: int = 3):
    prepared = synthetic_prepared(size=size, lights=lights, seed=seed)
    shader = shader_for("afc", params)
    references = np.asarray(rendering.render_linear(shader, params, prepared))
    alpha = np.asarray(prepared.alpha)
    coverage = reference_coverage(references, [alpha] * lights, 0.01)
    return fit_data_module.split_from_arrays(prepared.light_names, prepared, references, coverage)


LOBES = ("r", "tt", "trt")


def products(values: dict) -> dict:
    """Colours and intensities as the images determine them: colour x intensity for every pair,
    and for the lobes also the albedo level max(colour) (params.AlbedoProduct)."""
    out = dict(values)
    for stem in ("forward", "back") + LOBES:
        colour = np.asarray(out[f"{stem}_color"])
        if stem in LOBES:
            out[f"{stem}_level"] = colour.max()
        out[f"{stem}_color"] = colour * out.pop(f"{stem}_intensity")
    return out


def test_fit_recovers_known_controls_from_the_default_start():
    truth = afc.params_from_values(TRUTH, "truth")
    data = fit_data_module.FitData(synthetic_split(truth, seed=0), synthetic_split(truth, seed=1))
    settings = FitSettings(levels=1, max_steps=60, rtol=1e-5, atol=1e-8, heldout_every=0.0)
    result = fit_data(data, "afc", afc.params_from_values({}, "start"), settings, ("lm",), progress=None)

    for light in result.report["lights"]:
        assert light["relative_rmse"] < 1e-3, light
    fitted = products(result.preset.values)
    # the lobes' albedo levels reach the image only through the dim multiple scattering (the
    # loosest directions of the report, asserted below), and the B.S. shift only through its
    # backscattering. Since Dual Scattering's f_back and N^G carry the energies their definitions
    # give, that light is 2-4x dimmer, and with images matched to 1e-3 at 60 steps the levels were
    # 6.5-20% off and the shift 2.9%: 25% and 10% here, 2% for every other control
    off = {}
    for name, value in products(TRUTH).items():
        tolerance = 0.25 if name.endswith("_level") else 0.1 if name == "back_shift" else 0.02
        error = np.max(np.abs(np.asarray(fitted[name]) - np.asarray(value)) / np.abs(np.asarray(value)))
        if error > tolerance:
            off[name] = (float(error), tolerance)
    assert not off, off
    identified = result.report["identifiability"]
    assert set(identified["standard_errors"]) == set(result.problem.parametrisation.value_names)
    loosest = set(identified["loosest_directions"][0]["coordinates"])
    assert loosest & {"r_color[level]", "tt_color[level]", "trt_color[level]", "glint_angle_range[max-min]"}
    assert result.report["solvers"][0]["iterations"] == result.report["iterations"]


class InterruptAfter:
    """A progress stream that raises KeyboardInterrupt (as Ctrl-C does) once, at its n-th line."""

    def __init__(self, lines: int):
        self.lines, self.seen = lines, 0

    def write(self, text):
        self.seen += text.count("\n")
        if self.seen == self.lines and text.endswith("\n"):
            raise KeyboardInterrupt

    def flush(self):
        pass


def test_ctrl_c_stops_and_keeps_the_best_point_so_far():
    truth = afc.params_from_values(TRUTH, "truth")
    data = fit_data_module.FitData(synthetic_split(truth, seed=0), None)
    settings = FitSettings(levels=2, max_steps=30, heldout_every=0.0)
    result = fit_data(data, "afc", afc.params_from_values({}, "start"), settings, ("lm", "bfgs"),
                      progress=InterruptAfter(4))
    assert result.report["interrupted"]
    assert [run.solver for run in result.runs] == ["lm"]  # nothing runs after Ctrl-C
    trace = result.report["traces"][0]["iterations"]
    assert len(trace) == 4 and result.report["loss"] == min(point["loss"] for point in trace)
    assert result.report["loss"] <= trace[0]["loss"]


def short_fit(solver: str):
    truth = afc.params_from_values(TRUTH, "truth")
    data = fit_data_module.FitData(synthetic_split(truth, seed=0), None)
    settings = FitSettings(levels=1, max_steps=8, heldout_every=0.0)
    result = fit_data(data, "afc", afc.params_from_values({}, "start"), settings, (solver,), progress=None)
    assert result.report["solver"] == solver
    return result, [point["loss"] for point in result.report["traces"][0]["iterations"]]


@pytest.mark.parametrize("solver", ["dogleg", "bfgs", "adam"])
def test_other_solvers_lower_the_loss(solver):
    result, losses = short_fit(solver)
    assert min(losses) < 0.7 * losses[0], losses


def test_gauss_newton_keeps_the_best_point_when_it_overshoots():
    """Undamped Gauss-Newton takes full steps; from the default start it overshoots here, and the
    fit keeps the best point it saw (Levenberg-Marquardt's damping is why LM is the default)."""
    result, losses = short_fit("gn")
    assert result.report["loss"] == min(losses)
