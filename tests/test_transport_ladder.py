"""Rungs 1-3 of the validation ladder (benchmarks/bench_transport.py), small: afhfit's research
shader at Mitsuba's own ``hair`` parameters renders what Mitsuba 3 (scalar_rgb) path-traces.

A 48 x 48 film of the procedural wig (the default scene's camera and fibres a fifth of a pixel
wide, as on the 256 x 256 sets), lit from the front, the side and behind:

- rung 1, a sparse wig (300 strands, hardly a fibre shadows another): the direct light (Mitsuba's
  max_depth 2) is the fibre function on the film, and the multiple scattering's share of the
  light is the path tracer's (for blond hair it is a third to a half even here), with Dual
  Scattering at the point and gathered from the fibres around;
- rungs 2 and 3, a dense wig (8000 strands): the direct light with its shadows, and the whole image.

Each bound says what was measured (2026-12-18, with every part of the fibre's width lit and seen
by its own rays, and T_f averaged over the counts that occur) and how much room it leaves; the mean over the hair of a Mitsuba image here is
good to about 1%.
"""

import numpy as np
import pytest

pytest.importorskip("mitsuba")

pytestmark = pytest.mark.slow

import afhfit  # noqa: E402
from afhfit.groom import load_groom  # noqa: E402
from afhfit.io.presets import Preset  # noqa: E402
from afhfit.reference import BLOND_HAIR, render_reference  # noqa: E402
from afhfit.reference.fibre import research_controls  # noqa: E402
from afhfit.scene import scene_from_dict  # noqa: E402
from afhfit.shading.research import params_from_values  # noqa: E402

SIZE = 48
LIGHTS = {  # the default scene's front, right and back lights (direction of travel)
    "front": [0.0, -0.3, -1.0],
    "right": [-1.0, -0.2, 0.0],
    "back": [0.0, -0.35, 1.0],
}
COVERED = 0.5
GATHERED = 16  # gather directions of the sparse wig's second render


def wig_scene(strands: int, gather: int = 0):
    return scene_from_dict({
        "camera": {"origin": [0.0, 0.4, 9.0], "target": [0.0, -0.55, 0.0], "up": [0, 1, 0], "fov": 30.0,
                   "width": SIZE, "height": SIZE},
        "groom": {"path": "procedural:wig", "strands": strands, "diameter": 0.02},
        "light": [{"name": name, "direction": direction, "irradiance": [10.0, 10.0, 10.0]}
                  for name, direction in LIGHTS.items()],
        "render": {"cache": False, "gather_directions": gather},
    })


def ladder(strands: int, spp: int, gathers=(0,)) -> dict:
    """Per number of gather directions (0: Dual Scattering at the point) and light: afhfit's
    direct and whole mean over the hair, divided by Mitsuba's, and both multiple-scattering
    shares of the whole."""
    scene = wig_scene(strands)
    groom = load_groom(scene.groom)
    preset = Preset("research", params_from_values(research_controls(BLOND_HAIR), "Mitsuba"))
    passes = {gather: afhfit.render_passes(wig_scene(strands, gather), preset) for gather in gathers}
    out = {gather: {} for gather in gathers}
    for light in scene.lights:
        direct, full = (render_reference(scene, groom, light, bsdf=BLOND_HAIR, spp=spp, max_depth=depth,
                                         variant="scalar_rgb", seed=1) for depth in (2, 32))
        for gather in gathers:
            ours = passes[gather][light.name]
            hair = (full[..., 3] >= COVERED) & (ours["A"] >= COVERED)
            theirs_direct, theirs_full = direct[hair, :3].sum(), full[hair, :3].sum()
            out[gather][light.name] = {
                "direct": ours["direct"][hair].sum() / theirs_direct,
                "whole": (ours["direct"] + ours["multiple"])[hair].sum() / theirs_full,
                "mitsuba_multiple_share": 1.0 - theirs_direct / theirs_full,
                "afhfit_multiple_share": ours["multiple"][hair].sum() / (ours["direct"] + ours["multiple"])[hair].sum(),
            }
    return out


@pytest.fixture(scope="module")
def sparse():
    return ladder(300, spp=256, gathers=(0, GATHERED))


@pytest.fixture(scope="module")
def dense():
    return ladder(8000, spp=128)[0]


@pytest.mark.parametrize("light", LIGHTS)
def test_rung1_isolated_fibres_direct_light(sparse, light):
    """Measured 0.99 (front), 1.00 (right), 1.08 (back)."""
    assert 0.93 < sparse[0][light]["direct"] < 1.12, sparse[0][light]


@pytest.mark.parametrize("light", LIGHTS)
def test_rung1_multiple_scattering_as_much_as_the_path_tracer_s(sparse, light):
    """The multiple scattering's share of the light is the path tracer's within 0.15 (measured
    0.42 / 0.64 / 0.41 against Mitsuba's 0.31 / 0.61 / 0.53 on 2026-12-16): a Dual Scattering that assumes a
    dense volume behind every point gave several times the direct light here. Measured 0.42 /
    0.64 / 0.40 against 0.31 / 0.61 / 0.53 (2026-12-18); 0.41 / 0.66 / 0.44 with T_f averaged
    over the counts that occur."""
    row = sparse[0][light]
    assert abs(row["afhfit_multiple_share"] - row["mitsuba_multiple_share"]) < 0.15, row
    assert 0.8 < row["whole"] < 1.2, row


@pytest.mark.parametrize("light", LIGHTS)
def test_rung1_gathered_multiple_scattering(sparse, light):
    """Gathered from the fibres around (render/gather.py), the multiple scattering's share is the
    path tracer's within 0.07 and the whole image within 7%; the direct light is as without.
    Measured (2026-12-24): whole 1.038 / 1.035 / 0.975, shares 0.328 / 0.620 / 0.483 against
    Mitsuba's 0.311 / 0.608 / 0.531, where Dual Scattering at the point gave 1.084 / 1.104 /
    0.936 and 0.357 / 0.644 / 0.462."""
    row, plain = sparse[GATHERED][light], sparse[0][light]
    assert abs(row["direct"] - plain["direct"]) < 1e-4, (row, plain)
    assert abs(row["afhfit_multiple_share"] - row["mitsuba_multiple_share"]) < 0.07, row
    assert 0.93 < row["whole"] < 1.07, row


def test_rung2_direct_light_from_the_camera_s_side(dense):
    """Measured 1.00. With the light's ray per part of the width but the parts weighed alike,
    0.91: the fibres that cover a part from the camera shadow it too (Fragments.seen_across)."""
    assert 0.95 < dense["front"]["direct"] < 1.05, dense["front"]


@pytest.mark.parametrize("light", ["right", "back"])
def test_rung2_direct_light_from_beside_and_behind(dense, light):
    """Measured 1.05 (right) and 0.93 (back); with one visibility for the whole width, 1.26 and
    1.01. The bounds leave the bundled sets' spread (0.90-1.04, README)."""
    assert 0.85 < dense[light]["direct"] < 1.12, dense[light]


@pytest.mark.parametrize("light", LIGHTS)
def test_rung3_the_whole_image(dense, light):
    """Measured 0.99 / 1.09 / 0.92, with Mitsuba's multiple scattering 45-62% of the light, and
    afhfit's share of it within 0.013 of Mitsuba's for each light. With T_f = a_f^n at the mean
    count on the blocked parts alone (before ds.path_to_light averaged it over the counts that
    occur), 0.95 / 0.84 / 0.80: the multiple scattering under light from beside and behind fell
    short."""
    row = dense[light]
    assert row["mitsuba_multiple_share"] > 0.3, "the dense wig must scatter a fair share of its light"
    assert 0.86 < row["whole"] < 1.15, row
    assert abs(row["afhfit_multiple_share"] - row["mitsuba_multiple_share"]) < 0.06, row
