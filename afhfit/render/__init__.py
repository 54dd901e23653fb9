"""The differentiable renderer of a hair shader over a groom.

prepare_scene (once per scene, cached): visibility and coverage of sub-pixel fibres as weighted
fragments, hair counts toward each light, shading angles. render_linear (per iteration, traced):
shade the fragments and sum them into images; render_passes_linear: the same split into render
passes (each single-scattering lobe lit directly, the multiple scattering).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import numpy as np

from .prepare import PreparedScene, lights_of, prepare_scene
from .shade import pass_layout, render_linear, render_passes_linear

__all__ = ["PreparedScene", "lights_of", "prepare_scene", "render", "render_linear", "render_passes",
           "render_passes_linear"]

_render_jit = eqx.filter_jit(render_linear)
_passes_jit = eqx.filter_jit(render_passes_linear)


def without_stats(prepared: PreparedScene) -> PreparedScene:
    """``prepared`` less its stats: they are static (timings included), so a jitted function
    given them would compile again for every preparation of the same scene."""
    return dataclasses.replace(prepared, stats_items=())


def render(scene, preset, light_names=None) -> dict[str, np.ndarray]:
    """Render ``preset`` (an afhfit.io.presets.Preset) under the scene's lights.

    Returns {light name: float32 (H, W, 4)}: linear RGB and A = hair coverage.
    """
    return beauty_images(*_prepared_for(scene, preset, light_names))


def render_passes(scene, preset, light_names=None) -> dict[str, dict[str, np.ndarray]]:
    """The render passes of ``preset`` under the scene's lights (render_passes_linear).

    Returns {light name: {"direct": (H, W, 3), "multiple": (H, W, 3), <lobe>: (H, W, 3) for each
    single-scattering lobe of the shader, "A": (H, W)}}, float32 linear: direct (the single
    scattering lit directly by the light) = the sum of the lobes; direct + multiple = the image
    :func:`render` gives; A = hair coverage.
    """
    return pass_images(*_prepared_for(scene, preset, light_names))


def render_and_passes(scene, preset, light_names=None):
    """(:func:`render`'s images, :func:`render_passes`'s passes) from one preparation."""
    prepared = _prepared_for(scene, preset, light_names)
    return beauty_images(*prepared), pass_images(*prepared)


def _prepared_for(scene, preset, light_names):
    from ..shading import shader_for

    prepared = prepare_scene(scene, light_names=light_names)
    return shader_for(preset.shader, preset.params), preset.params, without_stats(prepared)


def beauty_images(shader, params, prepared: PreparedScene) -> dict[str, np.ndarray]:
    images = np.asarray(_render_jit(shader, params, prepared))
    alpha = np.asarray(prepared.alpha)[..., None]
    return {name: np.concatenate([images[k], alpha], axis=-1).astype(np.float32)
            for k, name in enumerate(prepared.light_names)}


def pass_images(shader, params, prepared: PreparedScene) -> dict[str, dict[str, np.ndarray]]:
    computed = _passes_jit(shader, params, prepared)  # a dict through jit: its keys come back sorted
    order = ("direct", "multiple", *pass_layout(shader, params, prepared)[0])
    passes = {name: np.asarray(computed[name]) for name in order}
    alpha = np.asarray(prepared.alpha, np.float32)
    return {light: {**{name: images[k] for name, images in passes.items()}, "A": alpha}
            for k, light in enumerate(prepared.light_names)}
