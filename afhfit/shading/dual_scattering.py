"""The Dual Scattering approximation of multiple scattering in hair (Zinke et al. 2008).

Shared by the artist-friendly shader (driven by its normalised pseudo scattering function, paper
eq. 13) and the research shader (driven by Marschner's physically based one). A shader supplies,
on a grid of light inclinations theta_i, the energy each of its lobes scatters into the front
(|phi| > pi/2) and back (|phi| < pi/2) half of the directions, per colour channel, with the
lobes' longitudinal shifts and variances; this module turns them into the tables of the model
and combines them with the per-point hair counts.

Energy here is that of a fibre scattering function S: for light from inclination theta_i, the
fraction scattered into directions D is  int_D S(theta_i, theta_r, phi) cos(theta_r) dtheta_r dphi,
so a lossless fibre scatters a_f + a_b = 1 (the white furnace).

Choices where published formulas disagree (see MODEL-NOTES.md):
- tables are indexed by theta_i (Sadeghi and Tamstorf 2010);
- the average widths are energy-weighted averages of the lobes' *variances* (moment matching);
- T_f = a_f^n is the transmittance through n hairs (1 when n = 0), with the density factor d_f
  applied once, in F_scatter, so that F_scatter vanishes for a directly lit point; F_scatter is
  weighed by T_f (1 - directFraction), equal to the published T_f - directFraction for a shadow
  ray's directFraction of 0 or 1 and never negative in between;
- the backscattering spread is the A1/A3-weighted mean of the two spreads,
  sigma_b = (1 + d_b a_f^2) (a_b s1 + a_b^3 s3) / (a_b + a_b^3); the published denominator
  a_b + a_b^3 (2 beta_f + 3 beta_b) adds radians to a pure number;
- (1 - a_f^2) is computed as (1 - a_f)(1 + a_f) with 1 - a_f = a_b + absorbed supplied exactly by
  the shader (no cancellation as absorption goes to zero) and floored at DENOMINATOR_FLOOR.
"""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .base import AbstractShader, ShadingGeometry, broadcast_geometry, computed_apart
from .lobes import deon_longitudinal, fold_inclination

DENSITY_FRONT = 0.7  # d_f: hair density factor (human hair 0.6 to 0.8)
DENSITY_BACK = 0.7  # d_b
WEIGHT_FLOOR = 1e-12  # energy fractions below this do not weight the averaged shifts and widths
DENOMINATOR_FLOOR = 1e-4  # floor of 1 - a_f^2: a lossless, purely forward-scattering fibre
TABLE_SIZE = 91  # light inclinations theta_i in [-pi/2, pi/2], 2 degrees apart
TABLE_THETA_I = jnp.linspace(-math.pi / 2, math.pi / 2, TABLE_SIZE)
# The forward-scattered light reaching a point behind other fibres arrives from azimuths spread
# within pi/2 of the light's (Zinke et al. 2008, 4.1), so a fibre sends toward an outgoing azimuth
# phi what its N sends into the window of width pi around phi: N^G(phi) = (1/pi) int_{|phi'-phi|<pi/2} N.
# Zinke et al. replace that by its value at phi = pi, the front half's mass, for every phi: twice
# the energy over the circle, and the back light's transmission (TT) shown toward the light's side.
# Measured on a sparse 300-fibre wig, the forward term then gave 1.7x Mitsuba's whole multiple
# scattering under a light beside the camera. The research shader tabulates the window at these
# outgoing azimuths (its h-averaged N is smooth in phi); the AFC shader's is in closed form per point.
WINDOW_SIZE = 37  # outgoing azimuths |phi| in [0, pi], 5 degrees apart
WINDOW_CENTRES = jnp.linspace(0.0, math.pi, WINDOW_SIZE)


class LobeEnergies(eqx.Module):
    """Per light inclination (T), lobe (X) and channel: what a shader's single scattering does."""

    front: Float[Array, "T X 3"]  # energy into the front half (forward scattering)
    back: Float[Array, "T X 3"]  # energy into the back half
    absorbed: Float[Array, "T 3"]  # 1 - sum of both, computed without cancellation
    shift: Float[Array, "X"]  # alpha_X, radians, in theta_h
    variance: Float[Array, "X"]  # beta_X^2, radians^2
    window: Float[Array, "T W X 3"] | None = None  # energy into |phi' - phi| < pi/2, phi = WINDOW_CENTRES


class DualScatteringTable(eqx.Module):
    """The model's averaged quantities on the theta_i grid TABLE_THETA_I, per channel (T, 3)."""

    a_f: Float[Array, "T 3"]  # average forward attenuation
    a_b: Float[Array, "T 3"]  # average backward attenuation
    beta_f2: Float[Array, "T 3"]  # average forward variance
    A_b: Float[Array, "T 3"]  # average backscattering attenuation
    delta_b: Float[Array, "T 3"]  # average backscattering shift
    sigma_b2: Float[Array, "T 3"]  # average backscattering variance


def _weighted_mean(weights, values, axis):
    """sum(w v) / sum(w), or the plain mean of v where the weights carry a negligible share of
    the energy (below WEIGHT_FLOOR): no NaN, and no overflow in the gradient, as they vanish."""
    total = jnp.sum(weights, axis=axis)
    enough = total > WEIGHT_FLOOR
    safe = jnp.where(enough, total, 1.0)
    return jnp.where(enough, jnp.sum(weights * values, axis=axis) / safe, jnp.mean(values, axis=axis))


def dual_scattering_table(energies: LobeEnergies) -> DualScatteringTable:
    """Average attenuations, shifts and spreads (Zinke et al. 2008, section 4) from lobe energies."""
    front, back = energies.front, energies.back
    a_f = jnp.sum(front, axis=1)
    a_b = jnp.sum(back, axis=1)
    shift = energies.shift[None, :, None]
    variance = energies.variance[None, :, None]
    alpha_f = _weighted_mean(front, shift, axis=1)
    alpha_b = _weighted_mean(back, shift, axis=1)
    beta_f2 = _weighted_mean(front, variance, axis=1)
    beta_b2 = _weighted_mean(back, variance, axis=1)

    one_minus_a_f = a_b + energies.absorbed
    d = jnp.maximum(one_minus_a_f * (1.0 + a_f), DENOMINATOR_FLOOR)  # 1 - a_f^2
    a_f2, a_b2 = a_f**2, a_b**2
    A_1 = a_b * a_f2 / d
    A_3 = a_b * a_b2 * a_f2 / d**3
    A_b = A_1 + A_3
    delta_b = alpha_b * (1.0 - 2.0 * a_b2 / d**2) + alpha_f * (2.0 * d**2 + 4.0 * a_f2 * a_b2) / d**3
    delta_b = jnp.clip(delta_b, -math.pi / 2, math.pi / 2)  # a longitudinal angle, whatever d is
    spread_1 = jnp.sqrt(2.0 * beta_f2 + beta_b2)
    spread_3 = jnp.sqrt(2.0 * beta_f2 + 3.0 * beta_b2)
    sigma_b = (1.0 + DENSITY_BACK * a_f2) * (spread_1 + a_b2 * spread_3) / (1.0 + a_b2)  # a_b cancelled
    return DualScatteringTable(a_f, a_b, beta_f2, A_b, delta_b, sigma_b**2)


def lookup(tables, theta_i):
    """Every (T, *C) leaf of the pytree ``tables`` linearly interpolated at theta_i (shape S),
    channels first: (*C, *S), as the shaders lay out RGB (base.py, "Channels first").

    One gather per leaf, along the table's last axis, of a value and a slope per cell.
    """
    position = (jnp.clip(theta_i, -math.pi / 2, math.pi / 2) + math.pi / 2) * ((TABLE_SIZE - 1) / math.pi)
    cell = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, TABLE_SIZE - 2)
    t = position - cell

    def interpolate(leaf):
        # a lerp between two gathered entries compiled to scalar code (4x slower, measured with channels last)
        value, slope = (computed_apart(jnp.moveaxis(x, 0, -1)) for x in (leaf[:-1], leaf[1:] - leaf[:-1]))
        return value[..., cell] + slope[..., cell] * t

    return jax.tree.map(interpolate, tables)


def lookup_window(leaf, theta_i, abs_phi):
    """A (T, W, *C) table, on TABLE_THETA_I x WINDOW_CENTRES, bilinearly interpolated at
    (theta_i, |phi|) (shape S), channels first: (*C, *S). Four gathers from one flat table."""
    position = (jnp.clip(theta_i, -math.pi / 2, math.pi / 2) + math.pi / 2) * ((TABLE_SIZE - 1) / math.pi)
    row = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, TABLE_SIZE - 2)
    t = position - row
    position = jnp.clip(abs_phi, 0.0, math.pi) * ((WINDOW_SIZE - 1) / math.pi)
    column = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, WINDOW_SIZE - 2)
    u = position - column
    flat = computed_apart(jnp.moveaxis(leaf.reshape((TABLE_SIZE * WINDOW_SIZE,) + leaf.shape[2:]), 0, -1))
    at = lambda r, c: flat[..., r * WINDOW_SIZE + c]
    return ((1 - t) * ((1 - u) * at(row, column) + u * at(row, column + 1))
            + t * ((1 - u) * at(row + 1, column) + u * at(row + 1, column + 1)))


def window_intervals(centre):
    """The window of azimuths within pi/2 of an outgoing azimuth ``centre`` = |phi| in [0, pi], as three
    intervals [a, b] of |phi'| in [0, pi] (empty ones have a = b), for a lobe that depends on |phi'|:

        [0, max(pi/2 - c, 0)]      the part of the window across phi' = 0,
        [max(c - pi/2, 0), min(c + pi/2, pi)],
        [min(3 pi/2 - c, pi), pi]  the part across phi' = pi.

    At c = 0 they cover the back half twice over |phi'|, at c = pi the front half: the window's
    mass at the two ends is the back and front mass of the lobe."""
    half = math.pi / 2
    return ((jnp.zeros_like(centre), jnp.maximum(half - centre, 0.0)),
            (jnp.maximum(centre - half, 0.0), jnp.minimum(centre + half, math.pi)),
            (jnp.minimum(3 * half - centre, math.pi), jnp.full_like(centre, math.pi)))


class PathToLight(eqx.Module):
    """What the hairs between a point and the light do to the light (Zinke et al. 2008, 4.1)."""

    direct_fraction: Float[Array, "..."]  # share of the light arriving unscattered
    transmittance: Float[Array, "3 ..."]  # T_f = a_f^n
    variance: Float[Array, "3 ..."]  # sigma_f^2 = n beta_f^2


def direct_fraction(hair_count):
    """directFraction: 1 for a point lit directly (n = 0), blending to 0 at n >= 1 (the real-time
    form of the model's shadow ray, so that images vary continuously with the counts)."""
    return jnp.clip(1.0 - hair_count, 0.0, 1.0)


def path_to_light(hair_count, a_f, beta_f2) -> PathToLight:
    """T_f, sigma_f^2 and directFraction (:func:`direct_fraction`) for n = hair_count fibres in the way."""
    n = hair_count
    log_a_f = jnp.log(jnp.maximum(a_f, 1e-30))  # a_f = 0: T_f = 0 for n > 0, 1 for n = 0
    return PathToLight(
        direct_fraction=direct_fraction(n),
        transmittance=jnp.exp(n * log_a_f),
        variance=n * beta_f2,
    )


def backscattering(theta_i, theta_r, A_b, delta_b, variance):
    """f_back = A_b M(theta_i - 2 Delta_b, theta_r; 4 sigma^2) / (2 pi): the light the hair beneath
    a point sends back, A_b of it, uniformly in azimuth around a longitudinal lobe of shift
    Delta_b and variance sigma^2 in theta_h (Zinke et al. 2008, eq. 17, renormalised).

    Zinke et al. write f_back = 2 A_b g(theta_h - Delta_b, sigma^2) / (pi cos^2 theta_d), a Gaussian
    of unit area in theta_h. Over the directions it sends light to (cos theta_r dtheta_r dphi, the
    measure in which the fibre function and the table energies A_b are energies) that returns
    8 A_b at theta_i = 0 and 15 A_b at theta_i = 1 (dtheta_r = 2 dtheta_h, the factor 2, the full
    circle of azimuths with 1/pi, and 1/cos^2 theta_d growing toward grazing). M is d'Eon et al.'s
    lobe (lobes.deon_longitudinal), which integrates to exactly 1 over theta_r for every theta_i,
    peaks at theta_h = Delta_b when its first argument is theta_i - 2 Delta_b (folded back past
    a pole as the cuticle tilt is, lobes.fold_inclination), and has variance
    4 sigma^2 in theta_i + theta_r = 2 theta_h. So f_back returns A_b, as its definition says.
    """
    return A_b * deon_longitudinal(fold_inclination(theta_i - 2.0 * delta_b), theta_r, 4.0 * variance) * (0.5 / math.pi)


def combine_multiple(path: PathToLight, f_back_direct, f_scatter, f_back_scatter, cos_theta_i):
    """The multiple-scattering part of the model's combination (paper 5.2.3 pseudo code):

    F_direct = directFraction (f_s_direct + d_b f_back_direct)
    F_scatter = T_f (1 - directFraction) d_f (f_s_scatter + pi d_b f_back_scatter)
    result = (F_direct + F_scatter) cos(theta_i)

    less its single-scattering term directFraction f_s_direct cos(theta_i) (combine_single), so
    that the two parts can be computed, tested and switched off apart. The pseudo code weighs
    F_scatter by T_f - directFraction; with a shadow ray (directFraction 0 or 1, T_f = 1 when it
    is 1) the two are equal, and for the fractional counts of the blend T_f (1 - directFraction)
    stays >= 0 without a floor (with the floor, XLA:CPU compiled the fused loop without vector
    instructions: 4x slower, measured).
    """
    direct = path.direct_fraction
    local = direct * DENSITY_BACK * f_back_direct
    scattered = path.transmittance * (1.0 - direct) * DENSITY_FRONT * (
        f_scatter + math.pi * DENSITY_BACK * f_back_scatter
    )
    return (local + scattered) * cos_theta_i


def combine_single(f_direct, hair_count, cos_theta_i):
    """Without multiple scattering: the directly lit share of the single scattering, f_s cos(theta_i)."""
    return direct_fraction(hair_count) * f_direct * cos_theta_i


class DualScatteringShader(AbstractShader):
    """A shader whose multiple scattering is Dual Scattering: radiance = the directly lit share of
    its single scattering + its ``multiple_scattering``, the latter only where the static field
    ``multiple`` (the lobes feeding it) is not empty."""

    def radiance(self, params, geom: ShadingGeometry, table=None):
        geom = broadcast_geometry(geom)
        single = combine_single(self.single_scattering(params, geom), geom.hair_count, geom.cos_theta_i)
        return single + self.multiple_scattering(params, geom, table) if self.multiple else single

    @abc.abstractmethod
    def multiple_scattering(self, params, geom: ShadingGeometry, table=None):
        """The multiple-scattering part of the radiance (combine_multiple), channels first."""
