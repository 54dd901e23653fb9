"""Shading angles per (fragment, light), in Marschner's convention (afhfit/shading/base.py).

With t the fibre's unit tangent, omega_i the direction toward the light (-light.direction) and
omega_r the direction toward the camera, and omega_perp = omega - (omega . t) t the projection
on the fibre's normal plane:

    theta = atan2(omega . t, |omega_perp|)     (= asin(omega . t), well conditioned at +-90 deg)
    phi = phi_r - phi_i = atan2(t . (omega_i_perp x omega_r_perp), omega_i_perp . omega_r_perp)

phi is in (-pi, pi]: 0 when the view is back toward the light, pi straight through the fibre.
A direction along the tangent has no azimuth; atan2(0, 0) = 0 then, so nothing is NaN.

Computed with XLA (float32, fused, on every core): once per scene, never per iteration.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..groom.strands import strand_random
from ..shading.base import ShadingGeometry, geometry
from .padding import padded_rows, size_class


def _along_and_across(omega, tangent):
    """(omega . t, omega_perp) for unit vectors broadcast over the last axis (3)."""
    along = jnp.sum(omega * tangent, axis=-1)
    return along, omega - along[..., None] * tangent


def _inclination(along, perp):
    return jnp.arctan2(along, jnp.linalg.norm(perp, axis=-1))


def angles(tangent, toward_light, toward_camera):
    """(theta_i, theta_r, phi) of unit ``tangent``, ``toward_light`` and ``toward_camera``
    vectors broadcast over their last axis (3), as the module docstring defines them."""
    camera_along, camera_perp = _along_and_across(toward_camera, tangent)
    light_along, light_perp = _along_and_across(toward_light, tangent)
    sine = jnp.sum(tangent * jnp.cross(light_perp, camera_perp), axis=-1)
    cosine = jnp.sum(light_perp * camera_perp, axis=-1)
    phi = jnp.arctan2(sine, cosine)
    return _inclination(light_along, light_perp), _inclination(camera_along, camera_perp), jnp.where(phi <= -jnp.pi, jnp.pi, phi)


@jax.jit
def _shading_geometry(tangent, to_camera, to_lights, strand_random, hair_count, hairs_behind, lit_across, inclination_per_turn2) -> ShadingGeometry:
    """The geometry of (F, 3) unit tangents and directions to the camera under (L, 3) unit
    directions toward the lights: theta_i, phi (F, L), theta_r (F, 1), and their trigonometry."""
    theta_i, theta_r, phi = angles(tangent[:, None, :], to_lights[None, :, :], to_camera[:, None, :])
    return geometry(
        theta_i=theta_i,
        theta_r=theta_r,
        phi=phi,
        hair_count=hair_count,
        strand_random=strand_random,
        hairs_behind=hairs_behind,
        lit_across=lit_across,
        inclination_per_turn2=inclination_per_turn2,
    )


def shading_geometry(tangent: np.ndarray, to_camera: np.ndarray, to_lights: np.ndarray, hair_count: np.ndarray,
                     hairs_behind: np.ndarray, strand_id: np.ndarray, lit_across: np.ndarray | None = None,
                     inclination_per_turn2: np.ndarray | None = None) -> ShadingGeometry:
    """The :class:`ShadingGeometry` of F fragments under L lights, as float32 numpy arrays.

    ``tangent``, ``to_camera``: (F, 3) unit; ``to_lights``: (L, 3) unit, toward each light;
    ``hair_count``, ``hairs_behind``: (F, L), the fibres in front of each fragment and beyond it
    along each light; ``lit_across`` (F, L, WIDTH_PARTS): the share of the light reaching each
    part of its width (default: shading.base.geometry's); ``inclination_per_turn2`` (F, L): ShadingGeometry's
    (default 0). theta_i, phi and the counts are (F, L); theta_r and strand_random (F, 1).
    """
    count = len(tangent)
    rows = size_class(count)
    inclination_per_turn2 = np.zeros(np.shape(hair_count), np.float32) if inclination_per_turn2 is None else inclination_per_turn2
    per_light = [None if a is None else padded_rows(a, rows) for a in (hair_count, hairs_behind, lit_across, inclination_per_turn2)]
    padded = _shading_geometry(
        padded_rows(tangent, rows), padded_rows(to_camera, rows), jnp.asarray(np.reshape(to_lights, (-1, 3)), jnp.float32),
        padded_rows(strand_random(strand_id)[:, None], rows), *per_light,
    )
    return jax.tree.map(lambda leaf: np.asarray(leaf)[:count], padded)
