"""Lobe shapes shared by the shaders, and their integrals in closed form.

Closed forms (erf) are used wherever a lobe is integrated, so that razor-thin lobes (0.5 degree)
integrate as accurately as wide ones; a fixed grid would miss them.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i0e

SQRT2 = math.sqrt(2.0)

# Eq. 12 divides by cos^2(theta_d), which vanishes when both directions graze the fibre from
# opposite sides. Flooring it at cos^2(89 deg) keeps values and gradients finite (float32 too)
# while leaving every direction up to 89 degrees untouched.
COS2_THETA_D_FLOOR = math.cos(math.radians(89.0)) ** 2


def inverse_cos2(theta_d):
    """1 / cos^2(theta_d), floored as described at COS2_THETA_D_FLOOR."""
    return 1.0 / jnp.maximum(jnp.cos(theta_d) ** 2, COS2_THETA_D_FLOOR)


def unit_height_gaussian(x, width):
    """g'(width^2, x) = exp(-x^2 / (2 width^2)): peak 1 whatever the width (paper eq. 5)."""
    return jnp.exp(-0.5 * jnp.square(x / width))


def unit_height_gaussian_mass(lower, upper, width):
    """Integral of g'(width^2, x) over x in [lower, upper]: width sqrt(pi/2) (erf(u) - erf(l))."""
    scale = 1.0 / (SQRT2 * width)
    return width * math.sqrt(math.pi / 2.0) * (jax.scipy.special.erf(upper * scale) - jax.scipy.special.erf(lower * scale))


# Gauss-Legendre rule used for the longitudinal energy integrals. The nodes are placed on a
# window of +-LOBE_WINDOW widths around the lobe, so the rule resolves any width.
LOBE_WINDOW = 7.0
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(48)


def integrate_around_lobe(integrand, centre, width, lower, upper):
    """Integral over [lower, upper] of integrand(x), where the integrand is a lobe of the given
    centre and width (times something smooth) and is negligible beyond LOBE_WINDOW widths.

    ``centre``, ``width``, ``lower`` and ``upper`` broadcast together; ``integrand`` takes x of
    shape (..., nodes).
    """
    a = jnp.clip(centre - LOBE_WINDOW * width, lower, upper)
    b = jnp.clip(centre + LOBE_WINDOW * width, lower, upper)
    half = 0.5 * (b - a)
    x = (0.5 * (a + b))[..., None] + half[..., None] * jnp.asarray(_GL_NODES, dtype=jnp.result_type(half))
    return half * jnp.sum(integrand(x) * jnp.asarray(_GL_WEIGHTS, dtype=x.dtype), axis=-1)


def fold_inclination(theta):
    """An inclination moved past a pole, folded back into [-pi/2, pi/2] (pbrt's rotation of
    sin theta with cos theta -> |cos theta|): pi - theta above pi/2, -pi - theta below -pi/2."""
    return jnp.where(theta > math.pi / 2, math.pi - theta, jnp.where(theta < -math.pi / 2, -math.pi - theta, theta))


def deon_longitudinal(theta_i, theta_r, v):
    """M = exp(-sin theta_i sin theta_r / v) I0(cos theta_i cos theta_r / v) / (2 v sinh(1/v))
    (d'Eon et al. 2011's longitudinal lobe; pbrt-v4 Mp), peaking on the cone theta_r = -theta_i.

    Written as i0e(a) exp(-2 sin^2((theta_i + theta_r)/2) / v) / (v (1 - exp(-2/v))): the large
    terms a - b - 1/v cancel analytically, so any v (0.0004 to 100) is stable in float32, and
    int M cos(theta_r) dtheta_r = 1 exactly for every theta_i (and, M being symmetric, over theta_i).
    """
    a = jnp.maximum(jnp.cos(theta_i) * jnp.cos(theta_r), 0.0) / v
    exponent = -2.0 * jnp.square(jnp.sin(0.5 * (theta_i + theta_r))) / v
    return i0e(a) * jnp.exp(exponent) / (v * -jnp.expm1(-2.0 / v))
