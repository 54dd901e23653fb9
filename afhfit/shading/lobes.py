"""Lobe shapes shared by the shaders, and their integrals in closed form.

Closed forms (erf) are used wherever a lobe is integrated, so that razor-thin lobes (0.5 degree)
integrate as accurately as wide ones; a fixed grid would miss them.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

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


# I0(x) e^-x by Abramowitz and Stegun 9.8.1-9.8.2 (relative error below 2e-7, under float32's
# resolution of the lobes): short polynomials, where jax.scipy.special.i0e's Chebyshev series
# (and i1e's in its derivative) made the backscattering lobe 4x the cost of the rest of the
# model's gradient (benchmarks/bench_shading.py).
_I0_SMALL = (1.0, 3.5156229, 3.0899424, 1.2067492, 0.2659732, 0.0360768, 0.0045813)  # in (x / 3.75)^2
_I0_LARGE = (0.39894228, 0.01328592, 0.00225319, -0.00157565, 0.00916281,
             -0.02057706, 0.02635537, -0.01647633, 0.00392377)  # in 3.75 / x, times x^-1/2


def _derivative(coefficients):
    return tuple(k * c for k, c in enumerate(coefficients))[1:]


_I0_SMALL_SLOPE, _I0_LARGE_SLOPE = _derivative(_I0_SMALL), _derivative(_I0_LARGE)


def _horner(coefficients, t):
    value = coefficients[-1]
    for c in coefficients[-2::-1]:
        value = value * t + c
    return value


def _bessel_parts(x):
    """(I0 e^-x, d/dx log(I0 e^-x)) for x >= 0, the slope the derivative of the polynomials
    themselves (A&S's own I1 polynomial differs from it by up to 3e-4 of the slope: a gradient
    that is not the value's), written so that it keeps its precision (-1/2x) for large x:
    -(t p'(t) / p(t) + 1/2) / x with t = 3.75 / x, and 2 x p'(s) / (3.75^2 p(s)) - 1 with
    s = (x / 3.75)^2 below 3.75."""
    is_small = x < 3.75
    small = jnp.where(is_small, x, 3.75)  # where, not min/max: those split the gradient at the seam
    large = jnp.where(is_small, 3.75, x)
    t2, t = jnp.square(small / 3.75), 3.75 / large
    i0_small = _horner(_I0_SMALL, t2)
    p0_large = _horner(_I0_LARGE, t)
    value = jnp.where(is_small, i0_small * jnp.exp(-small), p0_large * jax.lax.rsqrt(large))
    slope = jnp.where(is_small, (2.0 / 3.75**2) * small * _horner(_I0_SMALL_SLOPE, t2) / i0_small - 1.0,
                      -(t * _horner(_I0_LARGE_SLOPE, t) / p0_large + 0.5) / large)
    return value, slope


@jax.custom_jvp
def deon_longitudinal(theta_i, theta_r, v):
    """M = exp(-sin theta_i sin theta_r / v) I0(cos theta_i cos theta_r / v) / (2 v sinh(1/v))
    (d'Eon et al. 2011's longitudinal lobe; pbrt-v4 Mp), peaking on the cone theta_r = -theta_i.

    Written as I0(a) e^-a exp(-2 sin^2((theta_i + theta_r)/2) / v) / (v (1 - exp(-2/v))): the large
    terms a - b - 1/v cancel analytically, so any v (0.0004 to 100) is stable in float32, and
    int M cos(theta_r) dtheta_r = 1 exactly for every theta_i (and, M being symmetric, over theta_i).
    Its derivative is written out (_deon_longitudinal_jvp): autodiff carried every tangent of the
    fit's Jacobian through each step of the Bessel polynomials.
    """
    return _deon_parts(theta_i, theta_r, v)[0]


def _deon_parts(theta_i, theta_r, v):
    """M and what its derivative reuses: a, the exponent, d log(I0 e^-a) / da, cos theta_i, cos theta_r."""
    cos_i, cos_r = jnp.cos(theta_i), jnp.cos(theta_r)
    a = jnp.maximum(cos_i * cos_r, 0.0) / v
    exponent = -2.0 * jnp.square(jnp.sin(0.5 * (theta_i + theta_r))) / v
    i0e, log_slope = _bessel_parts(a)
    return i0e * jnp.exp(exponent) / (v * -jnp.expm1(-2.0 / v)), a, exponent, log_slope, cos_i, cos_r


def _deon_longitudinal_jvp(primals, tangents):
    """dM = M [(d log(I0 e^-a) / da) da + de - dlog Z], Z = v (1 - e^{-2/v}), with
    da = -(sin_i cos_r dtheta_i + cos_i sin_r dtheta_r) / v - a dv / v (0 where a is clamped),
    de = -sin(theta_i + theta_r) (dtheta_i + dtheta_r) / v - e dv / v,
    dlog Z = (1/v - (2/v^2) / (e^{2/v} - 1)) dv."""
    theta_i, theta_r, v = primals
    d_theta_i, d_theta_r, d_v = (t if not isinstance(t, SymbolicZero) else None for t in tangents)
    value, a, exponent, log_slope, cos_i, cos_r = _deon_parts(theta_i, theta_r, v)
    inverse_v = 1.0 / v
    log_tangent = 0.0
    if d_theta_i is not None or d_theta_r is not None:
        lit = (cos_i * cos_r > 0.0) * log_slope
        slope_sum = -jnp.sin(theta_i + theta_r) * inverse_v
        if d_theta_i is not None:
            log_tangent = log_tangent + (slope_sum - lit * jnp.sin(theta_i) * cos_r * inverse_v) * d_theta_i
        if d_theta_r is not None:
            log_tangent = log_tangent + (slope_sum - lit * cos_i * jnp.sin(theta_r) * inverse_v) * d_theta_r
    if d_v is not None:
        d_log_z = inverse_v - 2.0 * jnp.square(inverse_v) / jnp.expm1(2.0 * inverse_v)
        log_tangent = log_tangent + (-(log_slope * a + exponent) * inverse_v - d_log_z) * d_v
    return value, value * log_tangent


deon_longitudinal.defjvp(_deon_longitudinal_jvp, symbolic_zeros=True)  # the geometry's tangents are zero
