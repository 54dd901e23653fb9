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
- T_f = a_f^n, the light forward-scattered through n hairs, is averaged over the counts that
  occur (Poisson about the grid's mean count), and the parts of the width lit through gaps
  receive it too (path_to_light, why there); the density factor d_f is applied once, in F_scatter;
- the backscattering spread is the A1/A3-weighted mean of the two spreads,
  sigma_b = (1 + d_b a_f^2) (a_b s1 + a_b^3 s3) / (a_b + a_b^3); the published denominator
  a_b + a_b^3 (2 beta_f + 3 beta_b) adds radians to a pure number;
- the fibres in the way are not taken parallel to the point's: a turn about their axis changes
  the light's inclination to the point's fibre, and that share of the forward scattering's
  azimuthal spread is added to sigma_f^2 (turned_variance, why there);
- the forward-scattered light arriving at a blocked point is sent back as direct light is,
  d_b T_blocked f_back, without the pseudo code's factor pi (combine_multiple, why there);
- (1 - a_f^2) is computed as (1 - a_f)(1 + a_f) with 1 - a_f = a_b + absorbed supplied exactly by
  the shader (no cancellation as absorption goes to zero) and floored at DENOMINATOR_FLOOR;
- the backscattering attenuation A_b is not Zinke et al.'s A_1 + A_3 but the light the volume of
  fibres behind the point (as many as the renderer counts there, not a semi-infinite stack),
  entered between the fibres, returns to the point in a two-stream model whose
  turning-around fraction is that of *diffuse* light (semi_infinite_reflectance and
  backscattering_attenuation, why there). Zinke et al.'s series is the same model with the
  turning-around fraction of the light's own direction, a_b, entered through the point's fibre:
  light that a fibre sends sideways into the front half never comes back in it, and on the
  bundled blond wig under a light beside the camera its local backscattering was 1/8 of
  Mitsuba's multiple scattering.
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

# d_f, d_b: Zinke et al.'s hair density factors (0.7 for human hair, from their path tracer), which
# make up for a volume that is not everywhere as dense as the model's stack of fibres. Here the
# counts n come from rays against the real fibres and A_b from the whole volume beneath
# (backscattering_attenuation); measured against Mitsuba on both bundled wigs (research shader at
# the references' material, benchmarks/bench_transport.py), 0.7 left the multiple scattering at
# 0.26-0.58x Mitsuba's for every light, 1 at 0.41-1.16x (before A_b counted the light entering
# between the fibres): they stay in the formulas, at 1.
DENSITY_FRONT = 1.0
DENSITY_BACK = 1.0
WEIGHT_FLOOR = 1e-12  # energy fractions below this do not weight the averaged shifts and widths
DENOMINATOR_FLOOR = 1e-4  # floor of 1 - a_f^2: a lossless, purely forward-scattering fibre
ABSORPTION_FLOOR = 1e-6  # a lossless volume returns all light with an infinite slope in the absorption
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
    reversal: Float[Array, "T X 3"]  # int E(phi) (1 - |phi|/pi) dphi: what turns diffuse light around
    front_spread: Float[Array, "T X 3"]  # int_{|phi| > pi/2} E(phi) (pi - |phi|)^2 dphi: the front energy's spread about straight through
    window: Float[Array, "T W X 3"] | None = None  # energy into |phi' - phi| < pi/2, phi = WINDOW_CENTRES


class BackscatteringVolume(eqx.Module):
    """What :func:`backscattering_attenuation` computes before it knows m, the fibres behind the
    point, per light inclination and channel (T, 3): with it, A_b at a point costs two expm1 and
    a few products (:func:`attenuation_behind`), not the square root and logarithms of R.

    With R = semi_infinite_reflectance(r, t), kappa = t^2 / (1 - r R)^2 and u_m = 1 - kappa^m,
    stack_reflectance is R_m = R u_m / ((1 - R^2) + R^2 u_m) and 1 - r R_m = ((1 - R^2) + R (R - r) u_m)
    / ((1 - R^2) + R^2 u_m), so

        A_b = min(m, 1) t (a_b + a_f t R u_{m-1} / ((1 - R^2) + R (R - r) u_{m-1}))
              ((1 - R^2) + R^2 u_m) / ((1 - R^2) + R (R - r) u_m).
    """

    log_kappa: Float[Array, "T 3"]  # log kappa, the per-layer factor of (R_m - R) / (R_m - 1 / R)
    not_reflected: Float[Array, "T 3"]  # 1 - R^2
    reflected2: Float[Array, "T 3"]  # R^2
    turned: Float[Array, "T 3"]  # R (R - r) >= 0 (R >= r: the stack turns around at least the first fibre's share)
    passed: Float[Array, "T 3"]  # t = a_f + a_b - r
    passed_back: Float[Array, "T 3"]  # a_f t R


class DualScatteringTable(eqx.Module):
    """The model's averaged quantities on the theta_i grid TABLE_THETA_I, per channel (T, 3)."""

    a_f: Float[Array, "T 3"]  # average forward attenuation
    a_b: Float[Array, "T 3"]  # average backward attenuation
    beta_f2: Float[Array, "T 3"]  # average forward variance
    azimuthal_f2: Float[Array, "T 3"]  # the forward-scattered light's azimuthal variance about straight through
    delta_b: Float[Array, "T 3"]  # average backscattering shift
    sigma_b2: Float[Array, "T 3"]  # average backscattering variance
    volume: BackscatteringVolume  # A_b's parts independent of the fibres behind (backscattering_volume)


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
    delta_b = alpha_b * (1.0 - 2.0 * a_b2 / d**2) + alpha_f * (2.0 * d**2 + 4.0 * a_f2 * a_b2) / d**3
    delta_b = jnp.clip(delta_b, -math.pi / 2, math.pi / 2)  # a longitudinal angle, whatever d is
    spread_1 = jnp.sqrt(2.0 * beta_f2 + beta_b2)
    spread_3 = jnp.sqrt(2.0 * beta_f2 + 3.0 * beta_b2)
    sigma_b = (1.0 + DENSITY_BACK * a_f2) * (spread_1 + a_b2 * spread_3) / (1.0 + a_b2)  # a_b cancelled
    volume = backscattering_volume(a_f, a_b, jnp.sum(energies.reversal, axis=1), energies.absorbed)
    forward = a_f > WEIGHT_FLOOR
    azimuthal_f2 = jnp.where(forward, jnp.sum(energies.front_spread, axis=1) / jnp.where(forward, a_f, 1.0), 0.0)
    return DualScatteringTable(a_f, a_b, beta_f2, azimuthal_f2, delta_b, sigma_b**2, volume)


def turned_variance(at: DualScatteringTable, inclination_per_turn2):
    """The spread the fibres in the way add to the forward-scattered light as the point's fibre
    sees it, in theta_h: (d theta_i / d phi)^2 sigma_phi^2 / 4, the table ``at`` looked up at the
    point's theta_i, d theta_i / d phi the change in the light's inclination to the point's fibre
    per radian of turn about the first fibres in the way (ShadingGeometry.inclination_per_turn2).

    Zinke et al. take the fibres in front parallel to the point's: a fibre's forward scattering
    then spreads the light in azimuth about an axis the point shares, which leaves its inclination
    to the point's fibre, and the longitudinal spread beta_f^2 is all that reaches M. A fibre at an
    angle spreads it about its own axis (by sigma_phi^2, mostly TT's azimuthal spread: about
    0.4 rad^2 for the blond reference material), and a turn about that axis changes the light's
    inclination theta_i to the point's fibre by (d theta_i / d phi) d phi: a variance
    (d theta_i / d phi)^2 sigma_phi^2 in theta_i, a quarter of it in theta_h = (theta_i + theta_r) / 2,
    whose variance sigma_f^2 is. Only the first fibres' axes are known (the shadow rays stop
    there), so it is added once, not once per fibre crossed.

    Measured against Mitsuba (research shader at the references' material,
    benchmarks/bench_transport.py): with sin^2 of the angle between the fibres for
    (d theta_i / d phi)^2 and without the quarter (a variance in theta_i counted as one in
    theta_h), the sparse wig's (rung 1) multiple scattering under the lights from above was
    4-14x Mitsuba's in its blocks behind 1-3 fibres and 0.6x on the lit crown, appearance error
    0.083 / 0.078 (blond top, top_back) and 0.082 / 0.047 (brown); as here 0.057 / 0.037 and
    0.028 / 0.017, the dense wigs' within 0.002 of what they were."""
    return 0.25 * inclination_per_turn2 * at.azimuthal_f2


def semi_infinite_reflectance(r, t, absorbed):
    """R, the share of diffuse light a semi-infinite stack of fibres sends back, each fibre turning
    r of the light around, passing t on and absorbing 1 - r - t (a two-stream model: R = r + t^2 R /
    (1 - r R), layer on layer):

        R = 2 r / (b + sqrt(b^2 - 4 r^2)),  b = 1 + r^2 - t^2,
        b^2 - 4 r^2 = (1 - r - t)(1 - r + t)(1 + r - t)(1 + r + t),

    the root that stays finite as r -> 0, with 1 - r - t the shader's exact ``absorbed`` (floored at
    ABSORPTION_FLOOR: R -> 1 with an infinite slope as absorption vanishes; b from it too, so that a
    lossless fibre passing all light straight on returns none, not 0 / 0). For diffuse light,
    whose directions are spread over the half circle it travels into, a fibre deflecting it by
    pi - |phi| sends it back into the other half with probability 1 - |phi| / pi, so r is the
    shader's ``reversal`` (in 2D, across fibres, where hair scatters: the longitudinal spread is
    small)."""
    absorbed = jnp.maximum(absorbed, ABSORPTION_FLOOR)
    b = (absorbed + r) * (1.0 + t) + r * r  # 1 - t = absorbed + r: b > 0 also for r = 0, t = 1
    discriminant = absorbed * (1.0 - r + t) * (1.0 + r - t) * (1.0 + r + t)
    return 2.0 * r / (b + jnp.sqrt(jnp.maximum(discriminant, ABSORPTION_FLOOR**2)))  # finite slope at t = 1


def stack_reflectance(r, t, absorbed, layers):
    """R_m, the share of diffuse light a stack of m = ``layers`` fibres (real, >= 0; a tuple of
    them gives a tuple) sends back, each turning r around, passing t on and absorbing the rest:
    the layer recursion R_{m+1} = r + t^2 R_m / (1 - r R_m) from R_0 = 0 is a Moebius map with
    fixed points R and 1 / R (R = semi_infinite_reflectance), multiplying (R_m - R) / (R_m - 1/R)
    by kappa = t^2 / (1 - r R)^2 per layer, so

        R_m = R (1 - kappa^m) / (1 - R^2 kappa^m),

    with 1 - kappa^m = -expm1(m log kappa) (exact for thin stacks, and lossless ones with
    ABSORPTION_FLOOR: R_m = m r / (1 + (m - 1) r) there), R_0 = 0 and R_m -> R as m grows."""
    R = semi_infinite_reflectance(r, t, absorbed)
    log_kappa = _log_kappa(r, t, R)
    not_reflected = (1.0 - R) * (1.0 + R)

    def of(m):
        unreturned = -jnp.expm1(m * log_kappa)  # 1 - kappa^m
        return R * unreturned / (not_reflected + R * R * unreturned)

    return tuple(of(m) for m in layers) if isinstance(layers, tuple) else of(layers)


def backscattering_attenuation(a_f, a_b, reversal, absorbed, hairs_behind):
    """A_b: the light a lit point's hair volume returns to it from beneath, per unit arriving; the
    volume is the m = ``hairs_behind`` fibres beyond the point along the light.

    The light enters the volume between the fibres, not through the point's own (a fibre's width
    of shadow is nothing to a diffusion several fibres wide), and meets its first fibre collimated:
    that one sends a_b back and a_f on, diffuse from then on, to the m - 1 fibres beneath (R_{m-1}
    = stack_reflectance for r = reversal, t = a_f + a_b - r), which return it through the first:
    R_collimated = a_b + a_f R_{m-1} t / (1 - r R_{m-1}). The point's fibre passes t of what arrives
    from below on toward the light's side, with the reflections between it and the m fibres:
    A_b = t R_collimated / (1 - r R_m), times m for m < 1 (the share of columns holding a fibre).
    Lossless and deep, A_b = 1: all the light comes back; with nothing beneath, none.

    Zinke et al.'s volume is semi-infinite everywhere (m -> infinity here). Measured against
    Mitsuba (research shader at the references' material): on a sparse wig whose lit fibres have a
    fibre or two behind them, the semi-infinite volume put the multiple scattering under lights
    beside the camera at 1.9-2.9x Mitsuba's. And Zinke et al. send the light through the point's
    fibre first (A_1 + A_3 is, with r = a_b, the one- and three-reversal part of a_f (R_inf - a_b)):
    on the dense brown wig the multiple scattering under the light beside the camera was then
    0.60x Mitsuba's, 1.05x between the fibres (blond 1.16x and 1.22x).

    This is the definition; the shaders evaluate it per point rearranged (:func:`attenuation_behind`,
    its m-independent part tabulated once per evaluation in :class:`BackscatteringVolume`)."""
    r = reversal
    t = _passed_on(a_f, a_b, r)
    beneath_first, beneath_point = stack_reflectance(r, t, absorbed, (jnp.maximum(hairs_behind - 1.0, 0.0), hairs_behind))
    returned_between_fibres = a_b + a_f * beneath_first * t / (1.0 - r * beneath_first)
    return jnp.minimum(hairs_behind, 1.0) * t * returned_between_fibres / (1.0 - r * beneath_point)


def _passed_on(a_f, a_b, reversal):
    """t = a_f + a_b - r, what a fibre passes on of diffuse light: int E(phi) |phi| / pi dphi >= 0."""
    return jnp.maximum(a_f + a_b - reversal, 0.0)


def _log_kappa(r, t, R):
    """log kappa = 2 (log t - log(1 - r R)); t = 0 gives kappa^m = 0 for m > 0."""
    return 2.0 * (jnp.log(jnp.maximum(t, 1e-30)) - jnp.log1p(-r * R))


def backscattering_volume(a_f, a_b, reversal, absorbed) -> BackscatteringVolume:
    """:class:`BackscatteringVolume` of fibres with these energies (as :func:`backscattering_attenuation`)."""
    r = reversal
    t = _passed_on(a_f, a_b, r)
    R = semi_infinite_reflectance(r, t, absorbed)
    return BackscatteringVolume(_log_kappa(r, t, R), (1.0 - R) * (1.0 + R), R * R, R * jnp.maximum(R - r, 0.0), t, a_f * t * R)


def attenuation_behind(at: DualScatteringTable, hairs_behind):
    """A_b at points with ``hairs_behind`` fibres beyond them, from a table looked up there
    (:func:`lookup`): :func:`backscattering_attenuation` in the form of BackscatteringVolume."""
    v, m = at.volume, hairs_behind
    beneath_first = -jnp.expm1(jnp.maximum(m - 1.0, 0.0) * v.log_kappa)  # u_{m-1}
    beneath_point = -jnp.expm1(m * v.log_kappa)  # u_m
    returned = at.a_b + v.passed_back * beneath_first / (v.not_reflected + v.turned * beneath_first)
    through_point = (v.not_reflected + v.reflected2 * beneath_point) / (v.not_reflected + v.turned * beneath_point)
    return jnp.minimum(m, 1.0) * v.passed * returned * through_point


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


class PathToLight(eqx.Module):
    """What the hairs between a point and the light do to the light (Zinke et al. 2008, 4.1)."""

    direct_fraction: Float[Array, "..."]  # share of the light arriving unscattered (directFraction)
    scattered: Float[Array, "3 ..."]  # T_f: share arriving forward-scattered (F_scatter's f_s_scatter)
    crossed: Float[Array, "3 ..."]  # E[a_f^n | n >= 1]: what a blocked ray brings
    variance: Float[Array, "3 ..."]  # sigma_f^2 = E[n | n >= 1] beta_f^2: the spread of the forward-scattered light

    @property
    def scattered_blocked(self):
        """The forward-scattered light on the blocked share of the width (f_back_scatter's weight)."""
        return (1.0 - self.direct_fraction) * self.crossed

    @property
    def back_variance(self):
        """sigma_f^2 on the blocked share: f_back's added spread."""
        return (1.0 - self.direct_fraction) * self.variance


def path_to_light(hair_count, lit, a_f, beta_f2, turned=0.0) -> PathToLight:
    """directFraction = ``lit`` (ShadingGeometry.lit, the share of the fibre the light reaches
    unblocked, from shadow rays), and T_f = a_f^n and sigma_f^2 = n beta_f^2 averaged over the
    counts n that occur about their mean lambda = ``hair_count``, plus the ``turned`` variance of
    the fibres in the way that are not parallel to the point's (turned_variance).

    The grid deposits each fibre's projected area, so the fibres a ray toward the light crosses
    are a Poisson process along it, of mean lambda around the point. A ray the shadow rays find
    blocked crossed n >= 1 of them, and on average

        T_blocked = E[a_f^n | n >= 1] = (exp(-lambda (1 - a_f)) - exp(-lambda)) / (1 - exp(-lambda))

    of its light arrives, forward-scattered by every one (the Poisson generating function less
    its n = 0 term), a_f as lambda -> 0 (one fibre in the way). Zinke et al. take a_f^n at the
    mean: a_f^n is convex in n, so that is less wherever the counts vary, most deep in the hair,
    where light from behind reaches the camera's side.

    The forward-scattered light spreads around the light's direction, so a part of the width lit
    through a gap receives what the rays around it bring, the average E[a_f^n; n >= 1] =
    (1 - exp(-lambda)) T_blocked: T_f = T_blocked (1 - directFraction exp(-lambda)) for f_s_scatter.
    Its backscattering is another matter: at a lit part, A_b already returns what enters the
    volume around it, forward-scattered light included, so only the blocked share's
    (1 - directFraction) T_blocked weighs f_back_scatter.

    Measured against Mitsuba on the bundled wigs (research shader at the references' material,
    benchmarks/bench_transport.py, rung 3), the multiple scattering came to 0.40-1.09x Mitsuba's
    with a_f^n at the mean on the blocked share, 0.52-1.07x with the Poisson average there, and
    0.84-1.26x as here. Giving the average to every part, f_back included, put the blond wig's
    at 0.74-1.58x (1.58x: the light beside the camera).
    """
    lam = jnp.maximum(hair_count, 1e-6)  # as lambda -> 0, n | n >= 1 is one fibre
    a_f = jnp.clip(a_f, 0.0, 1.0)
    some = -jnp.expm1(-lam)  # P(n >= 1)
    crossed = jnp.exp(-lam * (1.0 - a_f)) * -jnp.expm1(-lam * a_f) / some
    return PathToLight(
        direct_fraction=lit,
        scattered=crossed * ((1.0 - lit) + lit * -jnp.expm1(-hair_count)),  # none around: none through the gaps
        crossed=crossed,
        variance=(lam / some) * beta_f2 + turned,
    )


def backscattering(theta_i, theta_r, cos_half_phi, A_b, delta_b, variance):
    """f_back = A_b M(theta_i - 2 Delta_b, theta_r; 4 sigma^2) (1 + cos phi) / (2 pi): the light the
    hair beneath a point sends back, A_b of it, around a longitudinal lobe of shift Delta_b and
    variance sigma^2 in theta_h, toward the light's side (Zinke et al. 2008, eq. 17, renormalised).

    Zinke et al. write f_back = 2 A_b g(theta_h - Delta_b, sigma^2) / (pi cos^2 theta_d), a Gaussian
    of unit area in theta_h. Over the directions it sends light to (cos theta_r dtheta_r dphi, the
    measure in which the fibre function and the table energies A_b are energies) that returns
    8 A_b at theta_i = 0 and 15 A_b at theta_i = 1 (dtheta_r = 2 dtheta_h, the factor 2, the full
    circle of azimuths with 1/pi, and 1/cos^2 theta_d growing toward grazing). M is d'Eon et al.'s
    lobe (lobes.deon_longitudinal), which integrates to exactly 1 over theta_r for every theta_i,
    peaks at theta_h = Delta_b when its first argument is theta_i - 2 Delta_b (folded back past
    a pole as the cuticle tilt is, lobes.fold_inclination), and has variance
    4 sigma^2 in theta_i + theta_r = 2 theta_h. So f_back returns A_b, as its definition says.

    In azimuth the returned light leaves the volume on the side it came in from: a cardioid
    (1 + cos phi) / (2 pi) = cos^2(phi/2) / pi of mass 1, twice the uniform 1 / (2 pi) toward the
    light (phi = 0), none straight through. Measured on the bundled blond wig (research shader at
    Mitsuba's material): uniform in azimuth, the multiple scattering under the light beside the
    camera was 0.41x Mitsuba's, 0.73x as a cardioid.
    """
    longitudinal = deon_longitudinal(fold_inclination(theta_i - 2.0 * delta_b), theta_r, 4.0 * variance)
    return A_b * longitudinal * (jnp.square(cos_half_phi) / math.pi)


def combine_multiple(path: PathToLight, f_back, f_scatter, cos_theta_i):
    """The multiple-scattering part of the model's combination (paper 5.2.3 pseudo code, with
    the backscattering of the forward-scattered light weighed as that of the direct light):

    F_direct = directFraction (f_s_direct + d_b f_back_direct)
    F_scatter = d_f (T_f f_s_scatter + d_b T_blocked f_back_scatter)
    result = (F_direct + F_scatter) cos(theta_i)

    less its single-scattering term directFraction f_s_direct cos(theta_i) (base.directly_lit), so
    that the two parts can be computed, tested and switched off apart. T_f and T_blocked are
    PathToLight's ``scattered`` and ``scattered_blocked``: the forward-scattered light alone (the
    pseudo code's T_f - directFraction takes the light arriving unscattered out of a T_f that
    holds it), >= 0 without a floor (with a floor, XLA:CPU compiled the fused loop without
    vector instructions: 4x slower, measured).

    The pseudo code weighs f_back_scatter by pi d_b. Here f_back returns A_b of the light arriving
    (:func:`backscattering`) and f_s_scatter averages N over the incoming azimuths within pi/2 of
    the light's ((1/pi) int, forward_scattering), so light that arrives forward-scattered, T_blocked
    of it, is sent back as light arriving directly is: T_blocked f_back; the pi counts the width of
    the incoming spread a second time. Measured against Mitsuba (research shader at the
    references' material, benchmarks/bench_transport.py), with pi the multiple scattering of the
    blond wig came to 1.16-1.24x Mitsuba's under the lights from the camera's side and that of
    the sparse wig to 1.48-1.67x; a least-squares fit of the three terms' scales to Mitsuba's 4x4
    blocks gave this one 0.0-0.2 where it was large.

    ``f_back`` is f_back_direct where the point is lit and f_back_scatter where it is blocked:
    one lobe of variance sigma_b^2 + PathToLight.back_variance (sigma_f^2 on the blocked share,
    none where all of the width is lit) serves both. One evaluation, not two: the lobe is most of
    the model's cost.
    """
    back_weight = DENSITY_BACK * (path.direct_fraction + path.scattered_blocked * DENSITY_FRONT)
    scattered = path.scattered * DENSITY_FRONT * f_scatter
    return (back_weight * f_back + scattered) * cos_theta_i


class DualScatteringShader(AbstractShader):
    """A shader whose multiple scattering is Dual Scattering: radiance = the directly lit share of
    its single scattering + its ``multiple_scattering``, the latter only where the static field
    ``multiple`` (the lobes feeding it) is not empty."""

    def radiance(self, params, geom: ShadingGeometry, table=None):
        single = self.direct_single(params, geom)
        return single + self.multiple_scattering(params, geom, table) if self.multiple else single

    @abc.abstractmethod
    def multiple_scattering(self, params, geom: ShadingGeometry, table=None):
        """The multiple-scattering part of the radiance (combine_multiple), channels first."""
