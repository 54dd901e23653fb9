"""Rung 0 of the transport ladder: the research shader's fibre function is Mitsuba 3's ``hair`` BSDF.

afhfit's radiance per unit irradiance of a directional light, as the renderer forms it
(``afhfit.scattering`` of a research preset times cos(theta_i)), against Mitsuba's ``hair`` eval
averaged over the camera's offset h (afhfit.reference.fibre), in Mitsuba's ``scalar_rgb``, on
random directions over the sphere, grazing ones included.
"""

import math

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

import afhfit  # noqa: E402
from afhfit.io.presets import Preset  # noqa: E402
from afhfit.reference import BLOND_HAIR, BROWN_HAIR  # noqa: E402
from afhfit.reference.fibre import fibre_function, research_controls  # noqa: E402
from afhfit.shading import research  # noqa: E402

BLOND = {k: v for k, v in BLOND_HAIR.items() if k != "type"}
MATERIALS = {
    "blond": BLOND,
    "brown": {k: v for k, v in BROWN_HAIR.items() if k != "type"},
    "tilt -3, smooth": {**BLOND, "scale_tilt": -3.0, "longitudinal_roughness": 0.1},
    "clear, rough": {**BLOND, "eumelanin": 0.0, "pheomelanin": 0.0, "longitudinal_roughness": 0.6},
}
SAMPLES = 400
MATTERS = 0.05  # of the largest value over the sample
TOLERANCE = 0.02


@pytest.fixture(scope="module")
def scalar_rgb():
    """Mitsuba's scalar variant for the module; the variant before it is set back afterwards."""
    before = mi.variant()
    mi.set_variant("scalar_rgb")
    yield
    if before is not None:
        mi.set_variant(before)


def directions(rng, n):
    """(theta_i, theta_r, phi) uniform over the sphere for both directions, a quarter of them
    with one direction within 0.27 rad of the fibre's axis."""
    theta_i, theta_r = np.arcsin(rng.uniform(-1, 1, (2, n)))
    phi = rng.uniform(-math.pi, math.pi, n)
    q = n // 8
    theta_i[:q] = np.sign(theta_i[:q]) * rng.uniform(1.3, math.pi / 2, q)
    theta_r[q:2 * q] = np.sign(theta_r[q:2 * q]) * rng.uniform(1.3, math.pi / 2, q)
    return theta_i, theta_r, phi


@pytest.mark.parametrize("name", list(MATERIALS))
def test_research_fibre_function_is_mitsubas_hair(scalar_rgb, name):
    bsdf = MATERIALS[name]
    theta_i, theta_r, phi = directions(np.random.default_rng(3), SAMPLES)
    reference = fibre_function(bsdf, theta_i, theta_r, phi, nodes=48, variant="scalar_rgb")
    preset = Preset("research", research.params_from_values(research_controls(bsdf), name))
    ours = np.asarray(afhfit.scattering(preset, theta_i, theta_r, phi), np.float64) * np.cos(theta_i)[:, None]
    matters = reference >= MATTERS * reference.max(axis=0)
    ratio = ours[matters] / reference[matters]
    worst = int(np.argmax(np.abs(ratio - 1)))
    assert np.count_nonzero(matters) > SAMPLES // 20
    assert np.all(np.abs(ratio - 1) <= TOLERANCE), f"{name}: ratio {ratio[worst]:.3f} (median {np.median(ratio):.3f})"


def test_reference_is_symmetric_in_phi_and_flips_with_the_fibre(scalar_rgb):
    """The h-average is even in phi; reversing the fibre negates both inclinations and the tilt."""
    theta_i, theta_r, phi = directions(np.random.default_rng(4), 40)
    f = fibre_function(BLOND, theta_i, theta_r, phi, nodes=32, variant="scalar_rgb")
    np.testing.assert_allclose(fibre_function(BLOND, theta_i, theta_r, -phi, nodes=32, variant="scalar_rgb"), f,
                               rtol=1e-4, atol=1e-6 * f.max())
    flipped = fibre_function({**BLOND, "scale_tilt": -BLOND["scale_tilt"]}, -theta_i, -theta_r, phi, nodes=32,
                             variant="scalar_rgb")
    np.testing.assert_allclose(flipped, f, rtol=1e-4, atol=1e-6 * f.max())
