"""What every shader offers the renderer and the fitter, and the geometry it is evaluated on.

Angles follow Marschner et al. 2003 (and CONTRACT.md, "Python API"): ``theta_i`` and ``theta_r``
are the inclinations of the directions *toward the light* and *toward the viewer* from the fibre's
normal plane (sin theta = omega . tangent); ``phi = phi_r - phi_i`` in (-pi, pi] is their relative
azimuth around the fibre, 0 back toward the light, pi straight through the fibre.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class ShadingGeometry(eqx.Module):
    """Everything a shader needs at a (fragment, light) pair; broadcastable arrays.

    Nothing here depends on the shading controls, so the renderer computes it once per scene.
    """

    theta_i: Float[Array, "..."]
    theta_r: Float[Array, "..."]
    phi: Float[Array, "..."]
    hair_count: Float[Array, "..."]  # fibres between the point and the light (0: lit directly)
    strand_random: Float[Array, "..."]  # uniform in [0, 1), fixed per strand (glint angles)


def geometry(theta_i, theta_r, phi, hair_count=0.0, strand_random=0.5) -> ShadingGeometry:
    """A :class:`ShadingGeometry` from array-likes (defaults: lit directly, middle glint angle)."""
    return ShadingGeometry(*(jnp.asarray(x) for x in (theta_i, theta_r, phi, hair_count, strand_random)))


class AbstractShader(eqx.Module):
    """A hair shader: a static configuration (fields) evaluated with a parameter pytree.

    Concrete shaders are small: they hold only static switches (which components are computed),
    and their parameters are a separate pytree so that the fitter can differentiate through them.
    """

    name: ClassVar[str]

    @abc.abstractmethod
    def single_scattering(self, params, geom: ShadingGeometry) -> Float[Array, "... 3"]:
        """The fibre scattering function f_s(theta_i, theta_r, phi) (per unit solid angle), RGB."""

    @abc.abstractmethod
    def radiance(self, params, geom: ShadingGeometry) -> Float[Array, "... 3"]:
        """Outgoing radiance per unit irradiance of a directional light: f cos(theta_i), with
        self-shadowing and multiple scattering where the shader has them."""
