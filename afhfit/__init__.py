"""afhfit: fit the artist-friendly hair shader of Sadeghi et al. 2010 to reference images.

The public API (CONTRACT.md, "Python API")::

    scene = afhfit.load_scene("scene.toml")
    preset = afhfit.load_preset("preset.json")          # or afhfit.default_preset("afc")
    images = afhfit.render(scene, preset)               # {light name: float32 (H, W, 4)}
    passes = afhfit.render_passes(scene, preset)        # {light: {"direct", "multiple", <lobe>: (H, W, 3), "A"}}
    result = afhfit.fit(scene, shader="afc")            # result.preset, result.report
    f = afhfit.scattering(preset, theta_i, theta_r, phi)

Everything is imported on first use, so ``import afhfit`` is cheap (no JAX, no OpenImageIO).

``render`` and ``fit`` are also the names of subpackages (afhfit/render/, afhfit/fit/), and
importing a subpackage makes it the attribute of that name. So those two subpackages are made
callable: ``afhfit.render(...)`` calls ``afhfit.render.render(...)`` and ``afhfit.fit(...)``
calls ``afhfit.fit.fit(...)``, while ``afhfit.render.camera`` and ``import afhfit.fit.report``
work as usual.
"""

from __future__ import annotations

import importlib
import sys
import types

__all__ = ["Preset", "default_preset", "fit", "load_preset", "load_scene", "render", "render_passes", "save_preset",
           "scattering"]

_LAZY = {  # public name -> module it lives in
    "load_scene": "afhfit.scene",
    "Preset": "afhfit.io.presets",
    "load_preset": "afhfit.io.presets",
    "default_preset": "afhfit.io.presets",
    "save_preset": "afhfit.io.presets",
    "render_passes": "afhfit.render",
}
_CALLABLE_SUBPACKAGES = ("render", "fit")


class _CallableSubpackage(types.ModuleType):
    """A subpackage that is also its namesake function: calling it calls ``<package>.<name>``."""

    def __call__(self, *args, **kwargs):
        return getattr(self, self.__name__.rpartition(".")[2])(*args, **kwargs)


class _Package(types.ModuleType):
    """This package's module type: makes ``render`` and ``fit`` callable as they are imported."""

    def __setattr__(self, name, value):
        if name in _CALLABLE_SUBPACKAGES and type(value) is types.ModuleType:
            value.__class__ = _CallableSubpackage
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in _CALLABLE_SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")  # the import sets (and converts) the attribute
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


def scattering(preset, theta_i, theta_r, phi):
    """The single-scattering function f'_s (the paper's eq. 12) of ``preset``, shape (..., 3).

    Angles in radians, arrays that broadcast together, in Marschner's convention: theta_i and
    theta_r are the inclinations of the light and view directions from the fibre's normal plane,
    phi = phi_r - phi_i (0 back toward the light, pi straight through the fibre). One strand,
    lit directly, its glints at the middle of ``glint_angle_range``.
    """
    import jax.numpy as jnp

    from .shading import geometry, shader_for

    theta_i, theta_r, phi = jnp.broadcast_arrays(*(jnp.asarray(x, dtype=jnp.float32) for x in (theta_i, theta_r, phi)))
    shader = shader_for(preset.shader, preset.params)
    f = shader.single_scattering(preset.params, geometry(theta_i, theta_r, phi, 0.0, 0.5))
    return jnp.moveaxis(f, 0, -1)  # the shaders compute channels first (shading/base.py)
