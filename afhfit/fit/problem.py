"""One fitting problem: a shader kind, its free controls as y, the residuals and the start point.

Built once per (scene, shader) and shared by every solver asked for, so that they all start from
the same point and minimise the same loss:

1. the free controls: every control but the frozen ones (``[fit] freeze``), passed to
   ``shader_for`` so that components fixed off are not computed at all;
2. the initial guess: the start preset (shader defaults, or ``[fit] start``) with every
   brightness control scaled by sum(reference) / sum(render) over the train lights' masks (the
   image is linear in that common scale, params.brightness_controls; for a photograph, the
   reference less the backdrop over the render times the camera's gain), so that the solver
   starts with the right exposure and spends its steps on shape and colour;
3. controls the images cannot see (a glint width with the glints fixed off, say): their
   Jacobian columns at the start are exactly zero, so they are frozen too, and reported, instead
   of leaving exact null directions to the solver. (The same compiled J^T J serves the
   identifiability analysis at the solution.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import render as rendering
from ..shading import shader_for
from .data import FitData, Split
from .params import Parametrisation, free_controls, parametrisation, scaled_brightness
from .residuals import (
    BlockColumn,
    ResidualFunctions,
    Residuals,
    brightness_ratio,
    relative_rmse,
    residual_data,
    residual_functions,
    sample_blocks,
    stage_weights,
)
from .report import appearance_rmse
from .settings import FitSettings

def render_images(shader, params, prepared) -> jnp.ndarray:
    """(L, H, W, 3) linear images of a prepared scene, compiled once per shader configuration
    and scene shape (not once per set of light names or preparation timings)."""
    return _render_images(shader, params, canonical(prepared))


@eqx.filter_jit
def _render_images(shader, params, prepared):
    return rendering.render_linear(shader, params, prepared)


def canonical(prepared):
    """``prepared`` with its static labels (light names, statistics) made generic: two prepared
    scenes of the same shapes then share every compiled function."""
    names = tuple(str(k) for k in range(len(prepared.light_names)))
    return dataclasses.replace(prepared, light_names=names, stats_items=())


@dataclass(frozen=True)
class Problem:
    kind: str
    shader: object
    parametrisation: Parametrisation
    residuals: ResidualFunctions  # r(y, (data, weights)) and its Jacobian
    normal_equations: Callable  # (y, args) -> (J^T J, |r|^2)
    data: Residuals
    stages: tuple[np.ndarray, ...]  # level weights per stage, coarse to fine
    y0: np.ndarray
    start_scale: float  # brightness factor applied to the start preset
    unseen: tuple[str, ...]  # free controls frozen because the images do not depend on them
    fit_data: FitData
    tracking: Split | None  # the heldout lights on the fit's pixel blocks: error against time, cheaply
    column: BlockColumn | None  # the pixel blocks compared (residuals.sample_blocks); None: every pixel

    def params(self, y):
        return self.parametrisation.params(jnp.asarray(y))

    def args(self, stage: int):
        return (self.data, jnp.asarray(self.stages[stage]))

    def render(self, y, split: Split) -> np.ndarray:
        return np.asarray(render_images(self.shader, self.params(y), split.prepared))

    def split_errors(self, y, split: Split) -> dict:
        """Means over the split's lights of the relative RMSE (residuals.relative_rmse, "error")
        and of the appearance error (report.appearance_rmse, the 4x4 display RMSE: "appearance"),
        on its mask; None where no light has a score."""
        images = split.photographed(self.render(y, split))
        lights = range(len(split.light_names))
        relative = [relative_rmse(images[k], split.references[k], split.mask[k]) for k in lights]
        clipped = [None if split.clipped is None else split.clipped[k] for k in lights]
        appearance = [appearance_rmse(images[k], split.references[k], split.mask[k], clipped[k]) for k in lights]
        return {"error": _mean(relative), "appearance": _mean(appearance)}


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def normal_equations_function(residuals: ResidualFunctions) -> Callable:
    """(y, args) -> (J^T J, |r|^2) with J = dr/dy, compiled once: used at the start (unseen
    controls) and at the solution (identifiability.py)."""

    @jax.jit
    def normal_equations(y, args):
        residual, jacobian = residuals.with_jacobian(y, args)
        return jacobian.T @ jacobian, jnp.sum(jnp.square(residual))

    return normal_equations


def unseen_controls(par: Parametrisation, hessian_diagonal: np.ndarray) -> frozenset[str]:
    """The free controls all of whose coordinates have an exactly zero Jacobian column."""
    unseen, start = set(), 0
    for block in par.blocks:
        stop = start + len(block.coordinate_names)
        if not np.any(hessian_diagonal[start:stop] > 0):
            unseen.update(block.controls)
        start = stop
    return frozenset(unseen)


def split_residual_data(split: Split, settings: FitSettings, column: BlockColumn | None = None, space=None) -> Residuals:
    """residuals.residual_data of a split's lights: its references, mask, clipped pixels and the
    camera's map of the render (data.photographed); ``space`` as there."""
    offset = split.photographed(np.zeros(split.references.shape, np.float32))
    return residual_data(canonical(split.prepared), split.references, split.mask, settings.levels, settings.epsilon,
                         column, gain=split.gain, offset=offset, clipped=split.clipped_hair, space=space)


def make_problem(data: FitData, kind: str, start, settings: FitSettings) -> Problem:
    """The problem of fitting ``kind`` from the ``start`` params to ``data``'s train lights."""
    train = data.train
    free = free_controls(start, settings.freeze)
    shader = shader_for(kind, start, free)
    offset = train.photographed(np.zeros(train.references.shape, np.float32))  # (1 - coverage) * background
    rendered = np.asarray(render_images(shader, start, train.prepared)) * np.asarray(train.gain)
    scale = brightness_ratio(rendered, train.references - offset, train.mask)  # of the hair's part
    start = scaled_brightness(start, scale)
    block = 2 ** (settings.levels - 1)
    compared = train.mask if train.clipped_hair is None else train.mask | train.clipped_hair
    column = BlockColumn.of(sample_blocks(compared, block, settings.pixels, settings.seed), block) if settings.pixels else None
    residuals_data = split_residual_data(train, settings, column)
    stages = tuple(stage_weights(settings.levels))
    all_levels = (residuals_data, jnp.asarray(stages[-1]))

    par = parametrisation(start, free, shader)
    residuals = residual_functions(shader, par)
    normal_equations = normal_equations_function(residuals)
    hessian, _ = normal_equations(jnp.asarray(par.coordinates(start)), all_levels)
    unseen = unseen_controls(par, np.diag(np.asarray(hessian)))
    if unseen:
        free = free - unseen
        shader = shader_for(kind, start, free)
        par = parametrisation(start, free, shader)
        residuals = residual_functions(shader, par)
        normal_equations = normal_equations_function(residuals)
    return Problem(
        kind=kind,
        shader=shader,
        parametrisation=par,
        residuals=residuals,
        normal_equations=normal_equations,
        data=residuals_data,
        stages=stages,
        y0=par.coordinates(start),
        start_scale=scale,
        unseen=tuple(sorted(unseen, key=list(par.slots).index)),
        fit_data=data,
        tracking=data.heldout if data.heldout is None or column is None else on_blocks(data.heldout, column),
        column=column,
    )


def on_blocks(split: Split, column: BlockColumn) -> Split:
    """``split`` restricted to the fit's pixel blocks (residuals.sample_blocks), as a column of them."""
    return dataclasses.replace(split, prepared=column.scene(canonical(split.prepared)),
                               references=column.images(split.references), mask=column.planes(split.mask),
                               clipped=None if split.clipped is None else column.planes(split.clipped),
                               clipped_hair=None if split.clipped_hair is None else column.planes(split.clipped_hair))
