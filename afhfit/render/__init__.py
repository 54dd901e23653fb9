"""The differentiable renderer of a hair shader over a groom.

prepare_scene (once per scene, cached): visibility and coverage of sub-pixel fibres as weighted
fragments, hair counts toward each light, shading angles. render_linear (per iteration, traced):
shade the fragments and sum them into images.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import numpy as np

from .prepare import PreparedScene, lights_of, prepare_scene
from .shade import render_linear

__all__ = ["PreparedScene", "lights_of", "prepare_scene", "render", "render_linear"]

_render_jit = eqx.filter_jit(render_linear)


def without_stats(prepared: PreparedScene) -> PreparedScene:
    """``prepared`` less its stats: they are static (timings included), so a jitted function
    given them would compile again for every preparation of the same scene."""
    return dataclasses.replace(prepared, stats_items=())


def render(scene, preset, light_names=None) -> dict[str, np.ndarray]:
    """Render ``preset`` (an afhfit.io.presets.Preset) under the scene's lights.

    Returns {light name: float32 (H, W, 4)}: linear RGB and A = hair coverage.
    """
    from ..shading import shader_for

    shader, params = shader_for(preset.shader, preset.params), preset.params
    prepared = prepare_scene(scene, light_names=light_names)
    images = np.asarray(_render_jit(shader, params, without_stats(prepared)))
    alpha = np.asarray(prepared.alpha)[..., None]
    return {name: np.concatenate([images[k], alpha], axis=-1).astype(np.float32)
            for k, name in enumerate(prepared.light_names)}
