"""Hair shaders behind one interface: the artist-friendly shader and the two it was compared with.

Each shader kind registers its shader class and the conversion of its parameters to and from
preset values; the renderer and the fitter only ever see ``(shader, params)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..errors import InputError
from . import afc, production, research
from .base import AbstractShader, ShadingGeometry, geometry


@dataclass(frozen=True)
class ShaderKind:
    name: str
    shader_class: type
    params_from_values: Callable  # (values: dict, where: str) -> params pytree
    values_from_params: Callable  # params -> dict of preset values


SHADERS: dict[str, ShaderKind] = {
    "afc": ShaderKind("afc", afc.AFCShader, afc.params_from_values, afc.values_from_params),
    "research": ShaderKind("research", research.ResearchShader, research.params_from_values, research.values_from_params),
    "production": ShaderKind("production", production.ProductionShader, production.params_from_values, production.values_from_params),
}


def shader_kind(name: str) -> ShaderKind:
    if name not in SHADERS:
        raise InputError(f"unknown shader '{name}' (known: {', '.join(SHADERS)})")
    return SHADERS[name]


def shader_for(name: str, params, free: frozenset[str] = frozenset()) -> AbstractShader:
    """The shader of kind ``name`` configured for ``params``: components fixed off are left out."""
    return shader_kind(name).shader_class.for_params(params, frozenset(free))


__all__ = ["AbstractShader", "ShadingGeometry", "geometry", "SHADERS", "ShaderKind", "shader_kind", "shader_for"]
