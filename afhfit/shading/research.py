"""The "research" shader of the paper's evaluation (section 7): Marschner et al. 2003 from
physically based controls, with Dual Scattering for the multiple scattering.

Single scattering is the fibre scattering function of Marschner et al. in the form of pbrt-v4's
HairBxDF (Chiang et al. 2016): d'Eon et al. 2011's longitudinal term M_p, the attenuation A_p of
the paths p = 0 (R), 1 (TT), 2 (TRT) from Fresnel and absorption, a residual p >= 3 term, and a
logistic azimuthal term N_p around Marschner's exit azimuth Phi(p, h). The renderer's fibres are
thinner than a pixel, so the shader returns the function averaged over the offset h across the
fibre (Gauss-Legendre, H_NODES nodes). It is Mitsuba 3's ``hair`` BSDF exactly (CONTRACT.md: the
controls mean what Mitsuba's mean), whose eval, for a camera ray at offset h, is
sum_p M_p A_p N_p with no cosine, the radiance per unit irradiance of a directional light
(afhfit/reference/fibre.py; checked against Mitsuba renders of a single fibre). Mitsuba
parametrises h, A_p, gamma_t and the cuticle tilt by the *camera's* direction, and the camera
samples h uniformly, so with the renderer's radiance S cos(theta_i) (base.directly_lit):

    S(theta_i, theta_r, phi) cos(theta_i)
        = 1/2 int_{-1}^{1} sum_p M_p(theta_r + k_p alpha, theta_i) A_p(h, theta_r) N_p(phi - Phi(p, h, theta_r)) dh,

S per unit solid angle. This function is not reciprocal: it is normalised over the *light's*
directions, int S cos(theta_i) domega_i = the h-average of sum_p A_p(h, theta_r), 1 without
absorption for every view (the white furnace Mitsuba's path tracer conserves; every M_p
integrates to 1 over theta_i), while int S cos(theta_r) domega_r is ~1/cos(theta_i).

- The cuticle tilt rotates the camera's inclination by k_p alpha = -2 alpha, alpha, 4 alpha for R,
  TT, TRT (Mitsuba's reframe_with_scales, pbrt's sin2kAlpha / cos2kAlpha rotation, written with
  angles, cos folded to |cos|), so the lobes peak at theta_h = alpha, -alpha/2, -2 alpha with
  Mitsuba's sign of ``scale_tilt``: a positive tilt moves R toward the tip (theta > 0).
- ``absorption`` is pbrt's sigma_a: the transmittance of one crossing is
  exp(-sigma_a 2 cos(gamma_t) / cos(theta_t)), i.e. per unit fibre radius as the chord is written
  (pbrt's documentation calls the value "with respect to the diameter"); the same numbers as pbrt
  and Mitsuba take, and as the pigment formula of MODEL-NOTES.md gives.

Multiple scattering is dual_scattering.py driven by this function's own lobe energies (the front
and back halves of each p, in the normalisation above: what a fibre passes on of what reaches it
along a path at inclination theta, as Mitsuba's path tracer carries it), shifts (above) and
variances (v_p / 4 in theta_h), computed in the traced graph on dual_scattering.TABLE_THETA_I;
the combination is the plain model's (no adjusts, no normalisation: the energies conserve).
"""

from __future__ import annotations

import functools
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import dual_scattering as ds
from .base import ShadingGeometry, broadcast_geometry
from .lobes import deon_longitudinal as longitudinal  # M_p: d'Eon et al. 2011's lobe
from .lobes import fold_inclination
from .controls import Control, fields_from_values, reject_unknown, values_from_fields

LOBES = ("r", "tt", "trt", "residual")  # p = 0, 1, 2 and the sum over p >= 3: the lobe axis P
TILT_ROTATION = (-2.0, 1.0, 4.0, 0.0)  # theta_r' = theta_r + k_p alpha (Mitsuba's reframe_with_scales)
H_NODES = 32  # Gauss-Legendre nodes over the camera's offset h in [-1, 1] (16: up to 15% off Mitsuba at grazing views, 24: 2%, 32: 0.5%)
_H, _H_WEIGHTS = np.polynomial.legendre.leggauss(H_NODES)


def node_shares_of_parts(weights: np.ndarray, parts: int) -> np.ndarray:
    """(parts, H): the share of each quadrature node's weight that lies in each of ``parts`` equal
    parts of [-1, 1]. Node j stands for the cell [c_{j-1}, c_j] of [-1, 1], c_j = -1 + w_1 + ... + w_j,
    which holds it (Stieltjes' separation theorem for Gauss-Legendre nodes); a cell across a part's
    edge is shared by overlap. So each part weighs exactly its width, and lit everywhere the rule
    is Gauss-Legendre's."""
    cells = np.concatenate([[-1.0], -1.0 + np.cumsum(weights)])
    edges = np.linspace(-1.0, 1.0, parts + 1)
    overlap = np.clip(np.minimum(cells[None, 1:], edges[1:, None]) - np.maximum(cells[None, :-1], edges[:-1, None]), 0.0, None)
    return overlap / weights[None, :]


# Each node wholly in the part it lies in weighed the eight parts 0.94, 1.20, 0.72, 1.14, 1.14,
# 0.72, 1.20, 0.94 times their width: a fibre lit on some parts was shaded as if they were up to
# 28% wider or narrower. (Gauss-Legendre per part instead needs 12 nodes a part, 96 in all, to
# match Mitsuba as these 32 do: 4 a part gave 0.71-1.20x at rung 0, 8 a part 0.985-1.008x.)
@functools.cache
def part_of_node(parts: int) -> np.ndarray:
    """(parts, H): node_shares_of_parts of the quadrature's nodes, once per number of parts."""
    return node_shares_of_parts(_H_WEIGHTS, parts)


SQRT_PI_OVER_8 = math.sqrt(math.pi / 8.0)
RATIO_FLOOR = 1e-18  # of 1 - T f in attenuations (its square stays a normal float32)
COS_THETA_I_FLOOR = 1e-6  # S = (S cos theta_i) / cos theta_i: finite at exact grazing (float32 cos(pi/2) < 0)

# Blond hair: eumelanin 0.3, pheomelanin 0.1 through the pigment formula of MODEL-NOTES.md.
EUMELANIN_SIGMA_A = (0.419, 0.697, 1.37)
PHEOMELANIN_SIGMA_A = (0.187, 0.4, 1.05)


def sigma_a_from_pigments(eumelanin: float, pheomelanin: float) -> tuple[float, float, float]:
    """sigma_a = eumelanin (0.419, 0.697, 1.37) + pheomelanin (0.187, 0.4, 1.05) (pbrt, Mitsuba)."""
    return tuple(round(eumelanin * e + pheomelanin * p, 4) for e, p in zip(EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A))


class ResearchParams(eqx.Module):
    """The physically based controls (angles in radians, absorption per channel)."""

    ior: jnp.ndarray
    absorption: jnp.ndarray
    cuticle_tilt: jnp.ndarray
    longitudinal_roughness: jnp.ndarray
    azimuthal_roughness: jnp.ndarray
    intensity: jnp.ndarray

    # Defaults: Mitsuba's hair BSDF (eta 1.55, roughness 0.3 / 0.3, scale tilt 2 degrees) with a
    # blond absorption.
    CONTROLS: ClassVar[dict[str, Control]] = {
        "ior": Control(1.55, 1.1, 3.0, "", "index of refraction of the fibre, eta"),
        "absorption": Control(sigma_a_from_pigments(0.3, 0.1), 0.0, 20.0, "rgb",
                              "sigma_a per channel, pbrt's units (see the module docstring)"),
        "cuticle_tilt": Control(2.0, -10.0, 10.0, "deg", "tilt alpha of the cuticle scales"),
        "longitudinal_roughness": Control(0.3, 0.05, 1.0, "", "beta_m, pbrt's longitudinal roughness"),
        "azimuthal_roughness": Control(0.3, 0.05, 1.0, "", "beta_n, pbrt's azimuthal roughness"),
        "intensity": Control(1.0, 0.0, 1000.0, "", "overall scale of the radiance (exposure)"),
    }


# ---------------------------------------------------------------- roughness maps


def longitudinal_variance(beta_m):
    """v_p of M_p: v = (0.726 b + 0.812 b^2 + 3.7 b^20)^2, v_TT = v/4, v_TRT = v_p>=3 = 4 v
    (Chiang et al. 2016's roughness fit; pbrt-v4 HairBxDF constructor)."""
    v = jnp.square(0.726 * beta_m + 0.812 * beta_m**2 + 3.7 * beta_m**20)
    return jnp.stack([v, 0.25 * v, 4.0 * v, 4.0 * v])


def logistic_scale(beta_n):
    """s = sqrt(pi/8) (0.265 b + 1.194 b^2 + 5.372 b^22) (Chiang et al. 2016; pbrt-v4 HairBxDF constructor)."""
    return SQRT_PI_OVER_8 * (0.265 * beta_n + 1.194 * beta_n**2 + 5.372 * beta_n**22)


# ---------------------------------------------------------------- longitudinal term M_p


def tilted_inclination(theta, k, alpha):
    """theta' = theta + k alpha, folded back into [-pi/2, pi/2] (lobes.fold_inclination):
    Mitsuba's (pbrt's) rotation sin theta' = sin theta cos(k alpha) + cos theta sin(k alpha)."""
    return fold_inclination(theta + k * alpha)


def lobe_longitudinals(theta_i, theta_r, alpha, variance):
    """M_p(theta_r + k_p alpha, theta_i) for every lobe, the camera's inclination tilted per lobe
    (Mitsuba's eval): (..., P)."""
    k = jnp.asarray(TILT_ROTATION, dtype=jnp.result_type(alpha))
    tilted = tilted_inclination(jnp.asarray(theta_r)[..., None], k, alpha)
    return longitudinal(tilted, jnp.asarray(theta_i)[..., None], variance)


# ---------------------------------------------------------------- attenuation A_p


def fresnel(cos_theta, eta):
    """(F, 1 - F): unpolarised Fresnel reflectance of a dielectric of index eta > 1 from outside
    (pbrt's FrDielectric); 1 - F = 2 eta c c_t (1/(c + eta c_t)^2 + 1/(eta c + c_t)^2) exactly,
    without cancellation at grazing incidence."""
    c = jnp.clip(cos_theta, 0.0, 1.0)
    c_t = jnp.sqrt(1.0 - (1.0 - c**2) / eta**2)
    r_perp = (c - eta * c_t) / (c + eta * c_t)
    r_par = (eta * c - c_t) / (eta * c + c_t)
    reflectance = 0.5 * (r_perp**2 + r_par**2)
    transmittance = 2.0 * eta * c * c_t * (1.0 / (c + eta * c_t) ** 2 + 1.0 / (eta * c + c_t) ** 2)
    return reflectance, transmittance


def refraction(theta_i, h, eta):
    """(gamma_i, gamma_t, cos theta_t): the offset angle gamma_i = asin h and its refracted angle
    in the normal plane, sin gamma_t = h / eta' with Bravais' eta' = sqrt(eta^2 - sin^2 theta) /
    cos theta (Marschner et al. 2003, Bravais index; written h cos theta / sqrt(eta^2 - sin^2 theta),
    finite at grazing), and the refracted inclination, sin theta_t = sin theta_i / eta."""
    sin_i, cos_i = jnp.sin(theta_i), jnp.cos(theta_i)
    sin_gamma_t = h * (cos_i / jnp.sqrt(eta**2 - sin_i**2))[..., None]
    cos_theta_t = jnp.sqrt(1.0 - (sin_i / eta) ** 2)
    return jnp.arcsin(h), jnp.arcsin(sin_gamma_t), cos_theta_t


def crossing_transmittance(sigma_a, gamma_t, cos_theta_t):
    """(T, 1 - T) of one crossing: T = exp(-sigma_a 2 cos(gamma_t) / cos(theta_t)) (Beer; pbrt)."""
    optical_depth = sigma_a * (2.0 * jnp.cos(gamma_t) / cos_theta_t[..., None])[..., None]
    return jnp.exp(-optical_depth), -jnp.expm1(-optical_depth)


def attenuations(f, one_minus_f, T, one_minus_T):
    """A_p of pbrt's Ap and the fraction absorbed, on (..., H) offsets and 3 channels.

    A_0 = f, A_1 = (1 - f)^2 T, A_2 = A_1 T f, A_>=3 = A_2 T f / (1 - T f) (Marschner et al. 2003's
    circular fibre; pbrt-v4 Ap), and absorbed = 1 - sum_p A_p = (1 - f)(1 - T) / (1 - T f). With
    r = (1 - f) / (1 - T f), 1 - T f = (1 - T) + T (1 - f), both exactly: no cancellation as
    absorption vanishes (r -> 1) and no 0/0 at f = 1, T = 1 (r = 1 there, its limit along T = 1).
    Below RATIO_FLOOR (only reached with f = 1 at exact grazing and almost no absorption, where r
    multiplies a vanishing 1 - f or 1 - T) r is also set to 1, so that the gradient of g / d never
    squares a denormal d. Returns A (..., H, P, 3) and absorbed (..., H, 3).
    """
    f, g = f[..., None], one_minus_f[..., None]
    denominator = one_minus_T + T * g
    ok = denominator > RATIO_FLOOR
    r = jnp.where(ok, g / jnp.where(ok, denominator, 1.0), 1.0)
    a_0 = jnp.broadcast_to(f, T.shape)
    a_1 = g**2 * T
    a_2 = a_1 * T * f
    a_3 = g * r * T**3 * f**2
    return jnp.stack([a_0, a_1, a_2, a_3], axis=-2), one_minus_T * r


# ---------------------------------------------------------------- azimuthal term N_p


def exit_azimuth(p, gamma_i, gamma_t):
    """Phi(p, h) = 2 p gamma_t - 2 gamma_i + p pi (Marschner et al. 2003's circular fibre; pbrt-v4 Phi)."""
    return 2.0 * p * gamma_t - 2.0 * gamma_i + p * math.pi


def wrap_angle(x):
    """x moved by a multiple of 2 pi into [-pi, pi)."""
    return x - 2.0 * math.pi * jnp.floor((x + math.pi) / (2.0 * math.pi))


def trimmed_logistic(x, s):
    """The logistic density e^{-|x|/s} / (s (1 + e^{-|x|/s})^2) normalised over [-pi, pi]
    (pbrt's TrimmedLogistic; its CDF mass there is tanh(pi / (2 s)))."""
    e = jnp.exp(-jnp.abs(x) / s)
    return e / (s * jnp.square(1.0 + e)) / jnp.tanh(math.pi / (2.0 * s))


def trimmed_logistic_cdf(x, s):
    """int_{-pi}^{x} trimmed_logistic, x in [-pi, pi]: (tanh(x/2s) + tanh(pi/2s)) / (2 tanh(pi/2s))."""
    t = jnp.tanh(math.pi / (2.0 * s))
    return 0.5 * (jnp.tanh(x / (2.0 * s)) + t) / t


def periodic_cdf(x, s):
    """int_{-pi}^{x} of the 2 pi-periodic trimmed logistic, for any x: k + CDF(x - 2 pi k)."""
    k = jnp.floor((x + math.pi) / (2.0 * math.pi))
    return k + trimmed_logistic_cdf(x - 2.0 * math.pi * k, s)


def azimuthal(phi, exit_phi, s):
    """N_p(phi) = TrimmedLogistic(phi - Phi(p, h) wrapped into [-pi, pi], s) (pbrt's Np)."""
    return trimmed_logistic(wrap_angle(phi - exit_phi), s)


def azimuthal_back_mass(exit_phi, s):
    """int_{|phi| < pi/2} N_p dphi = C(pi/2 - Phi) - C(-pi/2 - Phi), C the periodic CDF (closed form)."""
    return periodic_cdf(math.pi / 2 - exit_phi, s) - periodic_cdf(-math.pi / 2 - exit_phi, s)


def periodic_cdf_integral(x, s):
    """Q(x) = int_{-pi}^{x} periodic_cdf, for any x: pi k^2 + k (x' + pi) + H(x'), x' = x - 2 pi k in
    [-pi, pi), H = int_{-pi}^{x'} trimmed_logistic_cdf (log cosh in softplus form: exact as s -> 0,
    where H(x') -> max(x', 0))."""
    k = jnp.floor((x + math.pi) / (2.0 * math.pi))
    x = x - 2.0 * math.pi * k
    t = jnp.tanh(math.pi / (2.0 * s))
    log_cosh_ratio = jnp.abs(x) - math.pi + 2.0 * s * (jax.nn.softplus(-jnp.abs(x) / s) - jax.nn.softplus(-math.pi / s))
    return math.pi * k**2 + k * (x + math.pi) + 0.5 * log_cosh_ratio / t + 0.5 * (x + math.pi)


def azimuthal_reversal_mass(exit_phi, s):
    """int N_p (1 - |phi| / pi) dphi: the share of N_p that turns diffuse light around
    (dual_scattering.semi_infinite_reflectance). With F(a) = C(a - Phi) - C(-a - Phi) the mass within
    |phi| < a, it is (1/pi) int_0^pi F(a) da = (Q(pi - Phi) - 2 Q(-Phi) + Q(-pi - Phi)) / pi (closed form)."""
    e = wrap_angle(exit_phi)
    q = lambda x: periodic_cdf_integral(x, s)
    return (q(math.pi - e) - 2.0 * q(-e) + q(-math.pi - e)) / math.pi


_FRONT_NODES, _FRONT_WEIGHTS = np.polynomial.legendre.leggauss(16)


def azimuthal_front_spread(exit_phi, s):
    """int_{|phi| > pi/2} N_p (pi - |phi|)^2 dphi: the spread of N_p's front half about straight
    through (dual_scattering.turned_variance). On phi in [pi/2, pi], by parts twice with the CDF
    C and its integral Q (periodic_cdf_integral), both closed form:

        int (pi - phi)^2 N = -(pi/2)^2 C(pi/2) + 2 (-(pi/2) Q(pi/2) + int_{pi/2}^{pi} Q dphi),

    the last by Gauss-Legendre on either side of the lobe's centre (Q's slope is C, a step there
    for a razor-thin lobe: smooth on each side); the half phi < 0 is the same with the lobe
    mirrored, Phi -> -Phi."""
    half_pi = 0.5 * math.pi
    dtype = jnp.result_type(exit_phi)
    nodes, weights = (0.5 * (1.0 + jnp.asarray(_FRONT_NODES, dtype)), 0.5 * jnp.asarray(_FRONT_WEIGHTS, dtype))

    def integral(lower, upper, centre):  # int_lower^upper Q(phi - centre) dphi
        phi = lower[..., None] + (upper - lower)[..., None] * nodes
        return (upper - lower) * jnp.sum(weights * periodic_cdf_integral(phi - centre[..., None], s), axis=-1)

    def one_side(centre):
        bend = jnp.clip(wrap_angle(centre), half_pi, math.pi)  # where Q bends, if in the half
        integral_q = integral(jnp.full_like(bend, half_pi), bend, centre) + integral(bend, jnp.full_like(bend, math.pi), centre)
        return (-(half_pi**2) * periodic_cdf(half_pi - centre, s)
                + 2.0 * (-half_pi * periodic_cdf_integral(half_pi - centre, s) + integral_q))

    return one_side(exit_phi) + one_side(-exit_phi)


# ---------------------------------------------------------------- the fibre across its width


class FibreCrossing(eqx.Module):
    """What a path at inclination theta (the camera's, Mitsuba's parametrisation) does at each
    Gauss-Legendre offset h_j (..., H)."""

    weight: jnp.ndarray  # (H,) w_j / 2: the h-average
    attenuation: jnp.ndarray  # (..., H, P, 3) A_p(h_j)
    absorbed: jnp.ndarray  # (..., H, 3)
    exit_azimuth: jnp.ndarray  # (..., H, P - 1) Phi(p, h_j) for p = 0, 1, 2


def fibre_crossing(params: ResearchParams, theta) -> FibreCrossing:
    dtype = jnp.result_type(params.ior, jnp.asarray(theta))
    h = jnp.asarray(_H, dtype)
    theta = jnp.asarray(theta, dtype)
    gamma_i, gamma_t, cos_theta_t = refraction(theta, h, params.ior)
    f, one_minus_f = fresnel(jnp.cos(theta)[..., None] * jnp.cos(gamma_i), params.ior)
    T, one_minus_T = crossing_transmittance(params.absorption, gamma_t, cos_theta_t)
    attenuation, absorbed = attenuations(f, one_minus_f, T, one_minus_T)
    exits = jnp.stack([exit_azimuth(p, gamma_i, gamma_t) for p in range(3)], axis=-1)
    return FibreCrossing(jnp.asarray(0.5 * _H_WEIGHTS, dtype), attenuation, absorbed, exits)


def azimuthal_factors(params: ResearchParams, crossing: FibreCrossing, phi, visibility=None):
    """1/2 int A_p(h) N_p(phi - Phi(p, h)) V(h) dh for every p, the residual's N = 1/(2 pi):
    (..., P, 3). V(h) (..., H): the share of the light reaching the offset h (1 if None)."""
    s = logistic_scale(params.azimuthal_roughness)
    n = azimuthal(jnp.asarray(phi)[..., None, None], crossing.exit_azimuth, s)  # (..., H, 3 lobes)
    n = jnp.concatenate([n, jnp.full(n.shape[:-1] + (1,), 1.0 / (2.0 * math.pi), n.dtype)], axis=-1)
    weight = crossing.weight if visibility is None else crossing.weight * visibility
    return jnp.einsum("...h,...hp,...hpc->...pc", weight, n, crossing.attenuation)


def visibility_across(geom: ShadingGeometry):
    """V(h_j) at the quadrature's nodes (..., H): the share of the light reaching the parts of the
    fibre's width each node's cell lies in (``geom.lit_across``, by :func:`node_shares_of_parts`;
    the renderer casts a shadow ray from each part, from where the camera ray meets the fibre, as
    Mitsuba's path tracer does). Any number of parts: one (render/gather.py's neighbours) lights
    the whole width alike."""
    parts = geom.lit_across.shape[-1]
    return jnp.einsum("...q,qh->...h", geom.lit_across, jnp.asarray(part_of_node(parts), geom.lit_across.dtype))


def scattering_components(params: ResearchParams, geom: ShadingGeometry, lobes=frozenset(LOBES), lit_across=False):
    """{lobe: intensity M_p (A_p N_p h-averaged) / cos(theta_i)} for the lobes asked for: the terms
    of S, RGB (..., 3) as the quadrature over h lays them out (single_scattering moves the channels
    first). h, A_p and the tilt are the camera's (theta_r), as in Mitsuba's eval. ``lit_across``:
    each offset h weighed by the share of the light reaching it (:func:`visibility_across`), the
    single scattering lit directly."""
    crossing = fibre_crossing(params, geom.theta_r)  # before broadcasting: the lights of a camera ray share it
    geom = broadcast_geometry(geom)
    variance = longitudinal_variance(params.longitudinal_roughness)
    m = lobe_longitudinals(geom.theta_i, geom.theta_r, params.cuticle_tilt, variance)  # (..., P)
    m = m / jnp.maximum(geom.cos_theta_i, COS_THETA_I_FLOOR)[..., None]  # S, not S cos(theta_i)
    n = azimuthal_factors(params, crossing, geom.phi, visibility_across(geom) if lit_across else None)  # (..., P, 3)
    terms = params.intensity * m[..., None] * n
    return {name: terms[..., k, :] for k, name in enumerate(LOBES) if name in lobes}


# ---------------------------------------------------------------- Dual Scattering inputs


def lobe_shifts(alpha):
    """alpha_p in theta_h: -k_p alpha / 2, i.e. alpha, -alpha/2, -2 alpha, 0 (the peaks of M_p)."""
    return -0.5 * jnp.asarray(TILT_ROTATION, dtype=jnp.result_type(alpha)) * alpha


def lobe_energies(params: ResearchParams, lobes=frozenset(LOBES)) -> ds.LobeEnergies:
    """Front (|phi| > pi/2) and back energies of each p on TABLE_THETA_I, in the function's own
    normalisation (module docstring): for a path at inclination theta, int S cos(theta_i) domega_i
    over the half. M_p integrates to 1 over theta_i, so E_p = 1/2 int A_p(h, theta) m_p(h) dh with
    m_p Np's mass in the half (closed form; the residual's is 1/2), and the reversal energy with
    azimuthal_reversal_mass (the residual's is 1/2), and the front spread with
    azimuthal_front_spread (the residual's is pi^2 / 24). Lobes left out count as absorbed, so
    front + back + absorbed = 1."""
    crossing = fibre_crossing(params, ds.TABLE_THETA_I)
    s = logistic_scale(params.azimuthal_roughness)

    def energy(mass, residual=0.5):  # (T, H, 3 lobes) masses of N_p, the residual's appended: (T, P, 3)
        mass = jnp.concatenate([mass, jnp.full(mass.shape[:-1] + (1,), residual, mass.dtype)], axis=-1)
        return jnp.einsum("h,thp,thpc->tpc", crossing.weight, mass, crossing.attenuation)

    back_mass = azimuthal_back_mass(crossing.exit_azimuth, s)
    back, front = energy(back_mass), energy(1.0 - back_mass)
    reversal = energy(azimuthal_reversal_mass(crossing.exit_azimuth, s))
    front_spread = energy(azimuthal_front_spread(crossing.exit_azimuth, s), math.pi**2 / 24.0)
    absorbed = jnp.einsum("h,thc->tc", crossing.weight, crossing.absorbed)
    present = jnp.asarray([x in lobes for x in LOBES], dtype=front.dtype)[None, :, None]
    absorbed = absorbed + jnp.sum((1.0 - present) * (front + back), axis=1)
    return ds.LobeEnergies(
        front=front * present,
        back=back * present,
        absorbed=absorbed,
        reversal=reversal * present,
        front_spread=front_spread * present,
        shift=lobe_shifts(params.cuticle_tilt),
        variance=0.25 * longitudinal_variance(params.longitudinal_roughness),  # v_p is in theta_i + theta_r = 2 theta_h
        window=window_energies(crossing, s) * present[:, None],
    )


def window_energies(crossing: FibreCrossing, s):
    """E_p(theta, phi) = 1/2 int A_p(h) (mass of N_p within pi/2 of phi) dh on TABLE_THETA_I x
    WINDOW_CENTRES, (T, W, P, 3): the closed-form CDF at the window's ends (the residual's mass is
    1/2). At phi = pi it is the front energy, at phi = 0 the back energy."""
    centres = ds.WINDOW_CENTRES.astype(crossing.exit_azimuth.dtype)[None, :, None, None]
    exits = crossing.exit_azimuth[:, None]  # (T, 1, H, 3 lobes)
    mass = periodic_cdf(centres + math.pi / 2 - exits, s) - periodic_cdf(centres - math.pi / 2 - exits, s)
    mass = jnp.concatenate([mass, jnp.full(mass.shape[:-1] + (1,), 0.5, mass.dtype)], axis=-1)
    return jnp.einsum("h,twhp,thpc->twpc", crossing.weight, mass, crossing.attenuation)


def forward_scattering(params: ResearchParams, window_energy, theta_i, theta_r, variance_f):
    """f_s^scatter = sum_p M^G_p N^G_p (Zinke et al. 2008's global multiple scattering, with M_p
    for its Gaussians).

    N^G_p(phi) = E_p(theta_i, |phi|) / pi (window_energies), A_p N_p averaged over incoming
    azimuths spread uniformly within pi/2 of the light's, Zinke et al.'s premise for the forward
    scattered light, taken exactly (dual_scattering.WINDOW_CENTRES: why);
    M^G_p = M_p convolved with the forward spread sigma_f^2 (theta_h): the d'Eon lobe of variance
    v_p + 4 sigma_f^2 (its variance in theta_i + theta_r), which keeps integrating to 1.
    Channels first: window_energy (P, 3, ...), variance_f (3, ...), the angles (...).
    """
    per_lobe = (-1, 1) + (1,) * jnp.ndim(theta_i)  # (P, 1, ...) against (3, ...)
    variance = longitudinal_variance(params.longitudinal_roughness).reshape(per_lobe)
    spread = variance + 4.0 * variance_f  # (P, 3, ...)
    k = jnp.asarray(TILT_ROTATION, dtype=spread.dtype).reshape(per_lobe)
    m_g = longitudinal(tilted_inclination(theta_i, k, params.cuticle_tilt), theta_r, spread)
    return jnp.sum(m_g * window_energy, axis=0) / math.pi


# ---------------------------------------------------------------- the shader


class ResearchShader(ds.DualScatteringShader):
    """Marschner single scattering plus Dual Scattering; the fields say which lobes are computed.

    ``single``: lobes of the single scattering; ``multiple``: lobes feeding Dual Scattering
    (empty: none). Both are static, so a component left out is absent from the traced graph.
    """

    single: frozenset[str] = eqx.field(static=True, default=frozenset(LOBES))
    multiple: frozenset[str] = eqx.field(static=True, default=frozenset(LOBES))
    name: ClassVar[str] = "research"

    @classmethod
    def for_params(cls, params: ResearchParams, free: frozenset[str] = frozenset()) -> "ResearchShader":
        """Every lobe is physically on; all are left out only when ``intensity`` is fixed at zero."""
        if "intensity" not in free and float(params.intensity) == 0.0:
            return cls(single=frozenset(), multiple=frozenset())
        return cls()

    def single_scattering(self, params: ResearchParams, geom: ShadingGeometry):
        if not self.single:
            return jnp.zeros((3,) + broadcast_geometry(geom).theta_i.shape)
        return jnp.moveaxis(sum(scattering_components(params, geom, self.single).values()), -1, 0)

    def single_scattering_lobes(self, params: ResearchParams, geom: ShadingGeometry):
        """{p: its term of S} for r, tt, trt and residual (p >= 3), channels first."""
        if not self.single:
            return {}
        return {name: jnp.moveaxis(f, -1, 0) for name, f in scattering_components(params, geom, self.single).items()}

    def direct_lobes(self, params: ResearchParams, geom: ShadingGeometry):
        """Each lobe lit directly, each part of the fibre's width by its own shadow ray
        (:func:`visibility_across`): under light from behind and beside, the light a fibre passes
        on leaves from one side of it more than the other, and that side's shadow differs (on the
        100k wig under ``back_left``, one visibility for the whole width made the direct light
        1.35x Mitsuba's; base.WIDTH_PARTS)."""
        if not self.single:
            return {}
        terms = scattering_components(params, geom, self.single, lit_across=True)
        return {name: jnp.moveaxis(f, -1, 0) * geom.cos_theta_i for name, f in terms.items()}

    def direct_single(self, params: ResearchParams, geom: ShadingGeometry):
        lobes = self.direct_lobes(params, geom)
        return sum(lobes.values()) if lobes else jnp.zeros((3,) + broadcast_geometry(geom).theta_i.shape)

    def multiple_radiance(self, params: ResearchParams, geom: ShadingGeometry, table=None):
        return self.multiple_scattering(params, geom, table) if self.multiple else None

    def multiple_scattering_table(self, params: ResearchParams):
        """The lobe energies and Dual Scattering's tables: once per evaluation, not per point."""
        if not self.multiple:
            return None
        energies = lobe_energies(params, self.multiple)
        return energies, ds.dual_scattering_table(energies)

    def multiple_scattering(self, params: ResearchParams, geom: ShadingGeometry, table=None):
        """Plain Dual Scattering (Zinke et al. 2008) on S, per unit irradiance, times ``intensity``."""
        geom = broadcast_geometry(geom)
        energies, table = self.multiple_scattering_table(params) if table is None else table
        at = ds.lookup(table, geom.theta_i)
        window = ds.lookup_window(energies.window, geom.theta_i, jnp.abs(geom.phi))  # (P, 3, ...)
        path = ds.path_to_light(geom.hair_count, geom.lit, at.a_f, at.beta_f2, ds.turned_variance(at, geom.inclination_per_turn2))
        A_b = ds.attenuation_behind(at, geom.hairs_behind)  # the volume behind each point
        f_back = ds.backscattering(geom.theta_i, geom.theta_r, geom.cos_half_phi, A_b, at.delta_b, at.sigma_b2 + path.back_variance)
        f_scatter = forward_scattering(params, window, geom.theta_i, geom.theta_r, path.variance)
        return params.intensity * ds.combine_multiple(path, f_back, f_scatter, geom.cos_theta_i)


# ---------------------------------------------------------------- preset values


def params_from_values(values: dict, where: str) -> ResearchParams:
    """ResearchParams from a preset's ``params`` table; missing keys take the defaults."""
    reject_unknown(values, ResearchParams.CONTROLS, where)
    return ResearchParams(**fields_from_values(ResearchParams.CONTROLS, values, where))


def values_from_params(params: ResearchParams) -> dict:
    return values_from_fields(ResearchParams.CONTROLS, params)
