"""The artist-friendly hair shader of Sadeghi et al. 2010 ("afc").

Single scattering (section 5.1) is the pseudo scattering function f'_s built from unit-height
lobes whose colour, intensity, shift and width are the artist-friendly controls (AFCs); multiple
scattering (5.2) is Dual Scattering driven by the normalised f'_s (eq. 13), with the forward- and
back-scattering adjusts of 5.2.2 and the single/multiple link of 5.3.

Normalisation (eq. 13) and colour. f'_s is divided, per light inclination, by the energy of the
same function with every colour set to white. The colours then act as albedos (they lie in
[0, 1]): the normalised function keeps the hair's colour, conserves energy in every channel, and
is independent of the intensities, so intensities of 100 cannot make the multiple scattering blow
up nor intensities near 0 make it vanish (paper Fig. 4). Normalising each channel to one instead
would bleach the multiple scattering white.
"""

from __future__ import annotations

import functools
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from . import dual_scattering as ds
from .base import ShadingGeometry, broadcast_geometry, channels, computed_apart, directly_lit
from ..errors import InputError
from .controls import Control, fields_from_values, reject_unknown, values_from_fields
from .lobes import (
    inverse_cos2,
    integrate_around_lobe,
    unit_height_gaussian,
    unit_height_gaussian_mass,
)

LOBES = ("r", "tt", "trt")  # the order of the lobe axis in every per-lobe array
INTENSITY_FLOOR = 1e-12  # below this every lobe counts as off in the normalisation
ENERGY_FLOOR = 1e-20  # a white energy below this (a lobe outside the directions) normalises to 0
SQRT2 = math.sqrt(2.0)


class LobeControls(eqx.Module):
    """The single-scattering AFCs of section 5.1.3 (angles in radians, colours linear RGB)."""

    r_color: jnp.ndarray
    r_intensity: jnp.ndarray
    r_shift: jnp.ndarray
    r_width: jnp.ndarray
    tt_color: jnp.ndarray
    tt_intensity: jnp.ndarray
    tt_shift: jnp.ndarray
    tt_width: jnp.ndarray
    tt_azimuthal_width: jnp.ndarray
    trt_color: jnp.ndarray
    trt_intensity: jnp.ndarray
    trt_shift: jnp.ndarray
    trt_width: jnp.ndarray
    glint_intensity: jnp.ndarray
    glint_width: jnp.ndarray
    glint_angle_range: jnp.ndarray

    # Defaults follow Marschner et al.'s relations (alpha_TT = -alpha_R/2, alpha_TRT = -3 alpha_R/2,
    # beta_TT = beta_R/2, beta_TRT = 2 beta_R) with a blond colour; glint angles from the paper.
    CONTROLS: ClassVar[dict[str, Control]] = {
        "r_color": Control((1.0, 1.0, 1.0), 0.0, 1.0, "rgb", "colour of the primary highlight"),
        "r_intensity": Control(0.25, 0.0, 1000.0, "", "peak of the primary highlight"),
        "r_shift": Control(-5.0, -45.0, 45.0, "deg", "longitudinal shift alpha_R"),
        "r_width": Control(5.0, 0.1, 90.0, "deg", "longitudinal width beta_R"),
        "tt_color": Control((0.95, 0.75, 0.45), 0.0, 1.0, "rgb", "colour of the transmission"),
        "tt_intensity": Control(0.6, 0.0, 1000.0, "", "peak of the transmission"),
        "tt_shift": Control(2.5, -45.0, 45.0, "deg", "longitudinal shift alpha_TT"),
        "tt_width": Control(2.5, 0.1, 90.0, "deg", "longitudinal width beta_TT"),
        "tt_azimuthal_width": Control(15.0, 0.1, 180.0, "deg", "azimuthal width gamma_TT"),
        "trt_color": Control((0.9, 0.65, 0.35), 0.0, 1.0, "rgb", "colour of the secondary highlight"),
        "trt_intensity": Control(0.3, 0.0, 1000.0, "", "peak of the secondary highlight"),
        "trt_shift": Control(7.5, -45.0, 45.0, "deg", "longitudinal shift alpha_TRT"),
        "trt_width": Control(10.0, 0.1, 90.0, "deg", "longitudinal width beta_TRT"),
        "glint_intensity": Control(0.5, 0.0, 1000.0, "", "glint peak relative to the TRT peak, I_g"),
        "glint_width": Control(3.0, 0.1, 90.0, "deg", "azimuthal width of the glints gamma_g"),
        "glint_angle_range": Control((30.0, 45.0), 0.0, 90.0, "deg", "range of the per-strand G_angle"),
    }


class AFCParams(eqx.Module):
    """All controls of the artist-friendly shader.

    ``multiple`` is None while single and multiple scattering are linked (the default, 5.3);
    otherwise it is the second set of single-scattering controls that feeds the multiple
    scattering in place of ``single``.
    """

    single: LobeControls
    forward_color: jnp.ndarray
    forward_intensity: jnp.ndarray
    back_color: jnp.ndarray
    back_intensity: jnp.ndarray
    back_shift: jnp.ndarray
    back_width: jnp.ndarray
    multiple: LobeControls | None = None

    CONTROLS: ClassVar[dict[str, Control]] = {
        "forward_color": Control((1.0, 1.0, 1.0), 0.0, 1.0, "rgb", "colour adjust of F.S."),
        "forward_intensity": Control(1.0, 0.0, 1000.0, "", "intensity adjust of F.S."),
        "back_color": Control((1.0, 1.0, 1.0), 0.0, 1.0, "rgb", "colour adjust of B.S."),
        "back_intensity": Control(1.0, 0.0, 1000.0, "", "intensity adjust of B.S."),
        "back_shift": Control(0.0, -45.0, 45.0, "deg", "added to the B.S. longitudinal shift"),
        "back_width": Control(0.0, 0.0, 90.0, "deg", "added in quadrature to the B.S. width"),
    }

    @property
    def multiple_scattering_lobes(self) -> LobeControls:
        return self.single if self.multiple is None else self.multiple


# ---------------------------------------------------------------- single scattering (5.1.4)


def longitudinal(theta_h, shift, width):
    """M'_X = g'(beta_X^2, theta_h - alpha_X), unit height (eq. 5)."""
    return unit_height_gaussian(theta_h - shift, width)


def azimuthal_r(geom: ShadingGeometry):
    """N'_R = cos(phi / 2) (eq. 6), computed with the geometry: once per scene."""
    return geom.cos_half_phi


def azimuthal_tt(phi, azimuthal_width):
    """N'_TT = g'(gamma_TT^2, pi - phi) (eq. 7), a unit-height lobe straight through the fibre."""
    return unit_height_gaussian(math.pi - jnp.abs(phi), azimuthal_width)


def azimuthal_trt_minus_glints(geom: ShadingGeometry):
    """N'_TRT-G = cos(phi / 2) (eq. 8)."""
    return geom.cos_half_phi


def azimuthal_glints(phi, glint_angle, glint_intensity, glint_width):
    """N'_G = I_g g'(gamma_g^2, G_angle - phi) (eq. 9): two peaks at phi = +-G_angle."""
    return glint_intensity * unit_height_gaussian(glint_angle - jnp.abs(phi), glint_width)


def glint_angle(glint_angle_range, strand_random):
    """G_angle of a strand: uniform in glint_angle_range, drawn from the strand's fixed random number."""
    return glint_angle_range[0] + strand_random * (glint_angle_range[1] - glint_angle_range[0])


def component(color, intensity, longitudinal_term, azimuthal_term):
    """f'_X = C_X I_X M'_X N'_X (eq. 11), channels first."""
    term = intensity * longitudinal_term * azimuthal_term
    return channels(color, term) * term


def half_angles(theta_i, theta_r):
    """theta_h = (theta_i + theta_r) / 2, theta_d = (theta_r - theta_i) / 2."""
    return 0.5 * (theta_i + theta_r), 0.5 * (theta_r - theta_i)


def single_scattering_components(c: LobeControls, geom: ShadingGeometry, lobes=frozenset(LOBES + ("glints",))):
    """{X: f'_X} for the lobes asked for (eq. 11; 10 for TRT with glints), without the 1/cos^2."""
    theta_h, _ = half_angles(geom.theta_i, geom.theta_r)
    phi = geom.phi
    out = {}
    if "r" in lobes:
        out["r"] = component(c.r_color, c.r_intensity, longitudinal(theta_h, c.r_shift, c.r_width), azimuthal_r(geom))
    if "tt" in lobes:
        n_tt = azimuthal_tt(phi, c.tt_azimuthal_width)
        out["tt"] = component(c.tt_color, c.tt_intensity, longitudinal(theta_h, c.tt_shift, c.tt_width), n_tt)
    if "trt" in lobes:
        n_trt = azimuthal_trt_minus_glints(geom)
        if "glints" in lobes:  # eq. 10
            g_angle = glint_angle(c.glint_angle_range, geom.strand_random)
            n_trt = n_trt + azimuthal_glints(phi, g_angle, c.glint_intensity, c.glint_width)
        out["trt"] = component(c.trt_color, c.trt_intensity, longitudinal(theta_h, c.trt_shift, c.trt_width), n_trt)
    return out


def glints_component(c: LobeControls, geom: ShadingGeometry):
    """f'_G = C_TRT I_TRT M'_TRT N'_G: the glints' share of f'_TRT (eq. 10 split at its sum)."""
    theta_h, _ = half_angles(geom.theta_i, geom.theta_r)
    n_g = azimuthal_glints(geom.phi, glint_angle(c.glint_angle_range, geom.strand_random), c.glint_intensity, c.glint_width)
    return component(c.trt_color, c.trt_intensity, longitudinal(theta_h, c.trt_shift, c.trt_width), n_g)


def pseudo_scattering_lobes(c: LobeControls, geom: ShadingGeometry, lobes=frozenset(LOBES + ("glints",))):
    """{X: f'_X / cos^2(theta_d)}, eq. 12 term by term with the glints apart from TRT (eq. 10
    split at its sum): r, tt, trt, glints, those asked for. They sum to :func:`pseudo_scattering`."""
    parts = single_scattering_components(c, geom, lobes - {"glints"})
    if "trt" in lobes and "glints" in lobes:
        parts["glints"] = glints_component(c, geom)
    return {name: f * geom.inverse_cos2_theta_d for name, f in parts.items()}


def pseudo_scattering(c: LobeControls, geom: ShadingGeometry, lobes=frozenset(LOBES + ("glints",))):
    """f'_s = sum_X f'_X / cos^2(theta_d) (eq. 12), the cosine floored (lobes.COS2_THETA_D_FLOOR)."""
    parts = single_scattering_components(c, geom, lobes)
    total = sum(parts.values()) if parts else jnp.zeros((3,) + jnp.shape(geom.inverse_cos2_theta_d))
    return total * geom.inverse_cos2_theta_d


def pseudo_scattering_tangent(c: LobeControls, dc: LobeControls, geom: ShadingGeometry, lobes=frozenset(LOBES + ("glints",))):
    """The tangent of f'_s (eq. 12) for the tangent ``dc`` of the controls, written out (why:
    AFCShader.radiance).

    f'_s = sum_X C_X I_X h_X with h_X = M'_X N'_X / cos^2(theta_d), and for x = theta_h - alpha_X
        dM'_X/dalpha_X = M'_X x / beta_X^2,   dM'_X/dbeta_X = M'_X x^2 / beta_X^3     (eq. 5)
        dN'_TT/dgamma_TT = N'_TT (pi - |phi|)^2 / gamma_TT^3                          (eq. 7)
    and, with u = G_angle - |phi| and G = g'(gamma_g^2, u) (eq. 9; N'_TRT = N'_TRT-G + I_g G),
        dG/dgamma_g = G u^2 / gamma_g^3,   dG/dG_angle = -G u / gamma_g^2,
    G_angle moving with the ends of glint_angle_range by (1 - r, r) for the strand's random r.
    Every term is a channel-free feature times a (3,) tangent coefficient, summed as one matrix
    product.
    """
    theta_h, _ = half_angles(geom.theta_i, geom.theta_r)
    abs_phi = jnp.abs(geom.phi)
    features, coefficients = [], []  # (S) features, (3,) coefficients

    def lobe(name, azimuthal):
        """The rows of C_X I_X, alpha_X and beta_X; returns C_X I_X and M'_X / cos^2(theta_d)."""
        color, intensity, shift, width = (getattr(c, f"{name}_{k}") for k in ("color", "intensity", "shift", "width"))
        d_color, d_intensity, d_shift, d_width = (getattr(dc, f"{name}_{k}") for k in ("color", "intensity", "shift", "width"))
        weight = color * intensity
        x = theta_h - shift
        m = longitudinal(theta_h, shift, width) * geom.inverse_cos2_theta_d
        h = m * azimuthal
        features.extend([h, h * x / width**2, h * (x / width) ** 2 / width])
        coefficients.extend([d_color * intensity + color * d_intensity, weight * d_shift, weight * d_width])
        return weight, m

    if "r" in lobes:
        lobe("r", azimuthal_r(geom))
    if "tt" in lobes:
        gamma = c.tt_azimuthal_width
        n_tt = azimuthal_tt(geom.phi, gamma)
        weight, m = lobe("tt", n_tt)
        features.append(m * n_tt * ((math.pi - abs_phi) / gamma) ** 2 / gamma)
        coefficients.append(weight * dc.tt_azimuthal_width)
    if "trt" in lobes:
        n_trt = azimuthal_trt_minus_glints(geom)
        if "glints" not in lobes:
            lobe("trt", n_trt)
        else:
            g_angle = glint_angle(c.glint_angle_range, geom.strand_random)
            glint = unit_height_gaussian(g_angle - abs_phi, c.glint_width)
            weight, m = lobe("trt", n_trt + c.glint_intensity * glint)
            u, gamma, r = g_angle - abs_phi, c.glint_width, geom.strand_random
            m_glint = m * glint
            per_angle = -c.glint_intensity * m_glint * u / gamma**2
            features.extend([m_glint, c.glint_intensity * m_glint * (u / gamma) ** 2 / gamma, per_angle * (1.0 - r), per_angle * r])
            coefficients.extend([weight * dc.glint_intensity, weight * dc.glint_width,
                                 weight * dc.glint_angle_range[0], weight * dc.glint_angle_range[1]])
    if not features:
        return jnp.zeros((3,) + jnp.shape(theta_h))
    stacked = jnp.stack([jnp.reshape(f, -1) for f in features])  # (K, points)
    tangent = jnp.einsum("kp,kc->cp", stacked, jnp.stack(coefficients))
    return tangent.reshape((3,) + jnp.shape(theta_h))


# ---------------------------------------------------------------- normalisation (eq. 13)


def _lobe_shifts_and_widths(c: LobeControls):
    shift = jnp.stack([c.r_shift, c.tt_shift, c.trt_shift])
    width = jnp.stack([c.r_width, c.tt_width, c.trt_width])
    color = jnp.stack([c.r_color, c.tt_color, c.trt_color])
    intensity = jnp.stack([c.r_intensity, c.tt_intensity, c.trt_intensity])
    return shift, width, color, intensity


def longitudinal_energy(theta_i, shift, width):
    """int M'_X(theta_h) cos(theta_r) / cos^2(theta_d) dtheta_r over theta_r in [-pi/2, pi/2].

    In theta_h (theta_r = 2 theta_h - theta_i, dtheta_r = 2 dtheta_h), by Gauss-Legendre on a
    window around the lobe: exact to float precision for any width.
    """
    theta_i = jnp.asarray(theta_i)[..., None]  # broadcast against the quadrature nodes

    def integrand(theta_h):
        theta_r = 2.0 * theta_h - theta_i
        return 2.0 * longitudinal(theta_h, shift[..., None], width[..., None]) * jnp.cos(theta_r) * inverse_cos2(theta_h - theta_i)

    lower = 0.5 * (theta_i[..., 0] - math.pi / 2)
    upper = 0.5 * (theta_i[..., 0] + math.pi / 2)
    return integrate_around_lobe(integrand, shift, width, lower, upper)


def azimuthal_masses(c: LobeControls, lobes) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(front, back) integrals of N'_X over |phi| > pi/2 and |phi| < pi/2, per lobe (closed form).

    The glints sit at the middle of glint_angle_range: the normalisation is per scene, not per strand.
    """
    cos_back = 2.0 * SQRT2  # int cos(phi/2) over |phi| < pi/2
    cos_front = 4.0 - 2.0 * SQRT2
    half_pi, pi = math.pi / 2, math.pi
    zero = jnp.zeros(())
    front_r, back_r = (cos_front, cos_back) if "r" in lobes else (zero, zero)
    if "tt" in lobes:  # in the distance x = pi - |phi| from the lobe's centre
        front_tt = 2.0 * unit_height_gaussian_mass(0.0, half_pi, c.tt_azimuthal_width)
        back_tt = 2.0 * unit_height_gaussian_mass(half_pi, pi, c.tt_azimuthal_width)
    else:
        front_tt = back_tt = zero
    if "trt" in lobes:
        front_trt, back_trt = jnp.asarray(cos_front), jnp.asarray(cos_back)
        if "glints" in lobes:  # in u = G_angle - |phi|
            g = glint_angle(c.glint_angle_range, 0.5)
            front_trt = front_trt + 2.0 * c.glint_intensity * unit_height_gaussian_mass(g - pi, g - half_pi, c.glint_width)
            back_trt = back_trt + 2.0 * c.glint_intensity * unit_height_gaussian_mass(g - half_pi, g, c.glint_width)
    else:
        front_trt = back_trt = zero
    front = jnp.stack([jnp.asarray(front_r), front_tt, front_trt])
    back = jnp.stack([jnp.asarray(back_r), back_tt, back_trt])
    return front, back


def azimuthal_reversal_masses(c: LobeControls, lobes) -> jnp.ndarray:
    """int N'_X (1 - |phi| / pi) dphi per lobe (closed form): what of it turns diffuse light around
    (dual_scattering.semi_infinite_reflectance). cos(phi/2): 8 / pi; the TT Gaussian g'(pi - |phi|):
    (2 / pi) w^2 (1 - e^{-pi^2 / 2 w^2}); glints g'(G - |phi|), in x = G - |phi|:
    2 ((1 - G/pi) mass(G - pi, G) + (w^2 / pi) (g'(G - pi) - g'(G)))."""
    zero = jnp.zeros(())
    cos_half = 8.0 / math.pi
    r = jnp.asarray(cos_half) if "r" in lobes else zero
    if "tt" in lobes:
        w2 = c.tt_azimuthal_width**2
        tt = (2.0 / math.pi) * w2 * -jnp.expm1(-0.5 * math.pi**2 / w2)
    else:
        tt = zero
    if "trt" in lobes:
        trt = jnp.asarray(cos_half)
        if "glints" in lobes:
            g, w = glint_angle(c.glint_angle_range, 0.5), c.glint_width
            glints = ((1.0 - g / math.pi) * unit_height_gaussian_mass(g - math.pi, g, w)
                      + (w**2 / math.pi) * (unit_height_gaussian(g - math.pi, w) - unit_height_gaussian(g, w)))
            trt = trt + 2.0 * c.glint_intensity * glints
    else:
        trt = zero
    return jnp.stack([r, tt, trt])


def gaussian_second_moment(lower, upper, centre, width):
    """int_lower^upper (y + centre)^2 g'(width^2, y) dy (closed form, by parts: int y^2 g' =
    w^2 (mass - [y g']), int y g' = -w^2 [g'])."""
    mass = unit_height_gaussian_mass(lower, upper, width)
    g_lower, g_upper = unit_height_gaussian(lower, width), unit_height_gaussian(upper, width)
    w2 = width**2
    return (w2 * (mass - upper * g_upper + lower * g_lower) - 2.0 * centre * w2 * (g_upper - g_lower)
            + centre**2 * mass)


def azimuthal_front_spreads(c: LobeControls, lobes) -> jnp.ndarray:
    """int_{|phi| > pi/2} N'_X (pi - |phi|)^2 dphi per lobe (closed form): the front half's spread
    about straight through (dual_scattering.turned_variance). In x = pi - |phi|: cos(phi/2) =
    sin(x/2), 2 int_0^{pi/2} x^2 sin(x/2) dx = 2 (sqrt 2 (8 + 2 pi - pi^2/4) - 16); the TT
    Gaussian g'(x); glints g'(x - (pi - G)) (gaussian_second_moment)."""
    zero = jnp.zeros(())
    cos_half = 2.0 * (SQRT2 * (8.0 + 2.0 * math.pi - math.pi**2 / 4.0) - 16.0)
    half_pi = 0.5 * math.pi
    r = jnp.asarray(cos_half) if "r" in lobes else zero
    tt = 2.0 * gaussian_second_moment(0.0, half_pi, 0.0, c.tt_azimuthal_width) if "tt" in lobes else zero
    if "trt" in lobes:
        trt = jnp.asarray(cos_half)
        if "glints" in lobes:  # x = y + (pi - G), y = G - |phi| in [G - pi, G - pi/2]
            g = glint_angle(c.glint_angle_range, 0.5)
            trt = trt + 2.0 * c.glint_intensity * gaussian_second_moment(g - math.pi, g - half_pi, math.pi - g, c.glint_width)
    else:
        trt = zero
    return jnp.stack([r, tt, trt])


def window_mass(one_sided, total_one_sided, abs_phi):
    """The mass of a lobe that depends on |phi'| within pi/2 of the outgoing azimuth c = |phi|,
    from its one-sided mass G(x) = int_0^x N du (``one_sided``, with G(pi) = ``total_one_sided``).

    The window [c - pi/2, c + pi/2] covers |phi'| < c + pi/2 and |phi'| < pi/2 - c for c < pi/2,
    and c - pi/2 < |phi'| < pi, 3 pi/2 - c < |phi'| < pi (past pi, on the other side) beyond. With
    d = |c - pi/2| both read S = G(d) + G(pi - d): the mass is S, or 2 G(pi) - S past pi/2."""
    d = jnp.abs(abs_phi - 0.5 * math.pi)
    both = one_sided(d) + one_sided(math.pi - d)
    return jnp.where(abs_phi < 0.5 * math.pi, both, 2.0 * total_one_sided - both)


def azimuthal_window_masses(c: LobeControls, lobes, abs_phi, cos_half_phi) -> jnp.ndarray:
    """int N'_X over the azimuths within pi/2 of the outgoing azimuth |phi|, per lobe: (X, ...),
    in closed form (window_mass; at |phi| = 0 and pi: the back and front masses of
    azimuthal_masses). Per point, not tabulated: the window's edge crossing a razor-thin lobe is a
    step that no table of azimuths interpolates. Glints at the middle of glint_angle_range.

    cos(u/2) (R, TRT): 2 sqrt 2 cos(c/2) for c < pi/2, 4 - 2 sqrt 2 sin(c/2) beyond, from the
    geometry's cos(|phi|/2) without trigonometry; the Gaussians need two erfs each."""
    zero = jnp.zeros_like(abs_phi)
    sin_half_phi = jnp.sqrt(jnp.maximum(1.0 - jnp.square(cos_half_phi), 0.0))
    cos_half = jnp.where(abs_phi < 0.5 * math.pi, 2.0 * SQRT2 * cos_half_phi, 4.0 - 2.0 * SQRT2 * sin_half_phi)
    r = cos_half if "r" in lobes else zero
    if "tt" in lobes:  # g'(pi - u): G(x) = mass over [pi - x, pi]
        w = c.tt_azimuthal_width
        tt = window_mass(lambda x: unit_height_gaussian_mass(math.pi - x, math.pi, w),
                         unit_height_gaussian_mass(0.0, math.pi, w), abs_phi)
    else:
        tt = zero
    if "trt" in lobes:
        trt = cos_half
        if "glints" in lobes:  # g'(G_angle - u): G(x) = mass over [G_angle - x, G_angle]
            g, w = glint_angle(c.glint_angle_range, 0.5), c.glint_width
            glints = window_mass(lambda x: unit_height_gaussian_mass(g - x, g, w),
                                 unit_height_gaussian_mass(g - math.pi, g, w), abs_phi)
            trt = trt + c.glint_intensity * glints
    else:
        trt = zero
    return jnp.stack([r, tt, trt])


class NormalisedLobes(eqx.Module):
    """f'_s^norm on the theta_i grid: Dual Scattering's inputs plus the normaliser itself."""

    energies: ds.LobeEnergies
    inverse_energy: jnp.ndarray  # (T,) 1 / energy of f'_s with white colours; 0 if it has none


def normalised_lobes(c: LobeControls, lobes) -> NormalisedLobes:
    """Normalise f'_s per light inclination by the energy of its white version (eq. 13; see the
    module docstring for why white).

    The normalisation does not depend on the overall scale of the intensities, so they are first
    divided by their maximum (floored): vanishing intensities then stay as well conditioned, in
    value and gradient, as ordinary ones.
    """
    shift, width, color, intensity = _lobe_shifts_and_widths(c)
    front_mass, back_mass = azimuthal_masses(c, lobes)
    present = jnp.asarray([x in lobes for x in LOBES], dtype=jnp.float32)
    scale = 1.0 / jnp.maximum(jnp.max(present * intensity), INTENSITY_FLOOR)
    relative = present * intensity * scale
    energy_theta = longitudinal_energy(ds.TABLE_THETA_I[:, None], shift, width)  # (T, X)
    white_front = energy_theta * (relative * front_mass)
    white_back = energy_theta * (relative * back_mass)
    white_reversal = energy_theta * (relative * azimuthal_reversal_masses(c, lobes))
    white_spread = energy_theta * (relative * azimuthal_front_spreads(c, lobes))
    total = jnp.sum(white_front + white_back, axis=1)  # (T,)
    has_energy = total > ENERGY_FLOOR
    inverse = jnp.where(has_energy, 1.0 / jnp.where(has_energy, total, 1.0), 0.0)
    w_front = (white_front * inverse[:, None])[..., None]  # (T, X, 1)
    w_back = (white_back * inverse[:, None])[..., None]
    energies = ds.LobeEnergies(
        front=w_front * color,
        back=w_back * color,
        absorbed=jnp.sum((w_front + w_back) * (1.0 - color), axis=1),
        reversal=(white_reversal * inverse[:, None])[..., None] * color,
        front_spread=(white_spread * inverse[:, None])[..., None] * color,
        shift=shift,
        variance=width**2,
    )
    return NormalisedLobes(energies, inverse * scale)


def forward_scattering(c: LobeControls, lobes, theta_h, abs_phi, cos_half_phi, inverse_cos2_theta_d, variance_f):
    """f_s^scatter = sum_X M^G_X N^G_X / cos^2(theta_d), before normalisation and adjusts.

    M^G_X is M'_X convolved with the forward spread g(sigma_f^2): a unit-height lobe of variance
    beta_X^2 + sigma_f^2 scaled by beta_X / sqrt(beta_X^2 + sigma_f^2), so that spreading keeps
    the lobe's energy (the paper's pseudo code writes g' alone, which would brighten with n).
    N^G_X(phi) = (1/pi) int_{|phi' - phi| < pi/2} N'_X dphi' (azimuthal_window_masses; why:
    ds.WINDOW_CENTRES).
    """
    shift, width, color, intensity = _lobe_shifts_and_widths(c)
    n_g = azimuthal_window_masses(c, lobes, abs_phi, cos_half_phi) / math.pi  # (X, ...)
    weight = computed_apart(color * intensity[:, None])  # (X, 3): once, not per point
    total = 0.0
    for k, name in enumerate(LOBES):
        if name not in lobes:
            continue
        inverse_spread2 = 1.0 / (width[k] ** 2 + variance_f)  # (3, ...)
        offset = theta_h - shift[k]
        m_g = jnp.exp(-0.5 * offset**2 * inverse_spread2) * (width[k] * jnp.sqrt(inverse_spread2))
        total = total + channels(weight[k], theta_h) * (n_g[k] * m_g)
    return total * inverse_cos2_theta_d


# ---------------------------------------------------------------- the shader


def _present_lobes(c: LobeControls, free: frozenset[str]) -> frozenset[str]:
    """The lobes whose intensity is not fixed at zero."""

    def on(name):
        return f"{name}_intensity" in free or float(getattr(c, f"{name}_intensity")) != 0.0

    lobes = {x for x in LOBES if on(x)}
    if "trt" in lobes and on("glint"):
        lobes.add("glints")
    return frozenset(lobes)


class AFCShader(ds.DualScatteringShader):
    """The artist-friendly shader; the fields say which components are computed at all.

    ``single``: lobes of the single scattering; ``multiple``: lobes feeding the multiple
    scattering (empty: no multiple scattering). Both are static, so a component switched off is
    absent from the traced graph.
    """

    single: frozenset[str] = eqx.field(static=True, default=frozenset(LOBES + ("glints",)))
    multiple: frozenset[str] = eqx.field(static=True, default=frozenset(LOBES + ("glints",)))
    name: ClassVar[str] = "afc"

    @classmethod
    def for_params(cls, params: AFCParams, free: frozenset[str] = frozenset()) -> "AFCShader":
        """Leave out every component whose intensity is zero and not being fitted (``free``)."""
        single = _present_lobes(params.single, free)
        ms_on = any(
            name in free or float(getattr(params, name)) != 0.0 for name in ("forward_intensity", "back_intensity")
        )
        multiple = _present_lobes(params.multiple_scattering_lobes, free if params.multiple is None else frozenset())
        return cls(single=single, multiple=multiple if ms_on else frozenset())

    def radiance(self, params: AFCParams, geom: ShadingGeometry, table=None):
        """Dual Scattering's radiance (ds.DualScatteringShader.radiance), with the derivative of its
        single scattering written out (pseudo_scattering_tangent) rather than left to autodiff.

        Reverse-mode autodiff fans the cotangent out through every intermediate of the lobes, and
        XLA:CPU runs that as dozens of separate passes over each chunk of points; written out, the
        tangent is one matrix product of per-point features. Measured on 10^6 pairs
        (benchmarks/bench_shading.py, renderer path): the gradient of the single scattering alone
        went from 6.4 to 2 of its forward passes, that of the full model from 8.4 to 7.5. The
        multiple scattering keeps autodiff: a hand-written tangent of it was no faster (its cost
        is the table lookups' scatters and the per-channel partials). The geometry is not
        differentiated (a derivative in it is refused).
        """
        if table is None:
            table = self.multiple_scattering_table(params)
        return _radiance(self, params, table, broadcast_geometry(geom))

    def single_scattering(self, params: AFCParams, geom: ShadingGeometry):
        return pseudo_scattering(params.single, broadcast_geometry(geom), self.single)

    def single_scattering_lobes(self, params: AFCParams, geom: ShadingGeometry):
        return pseudo_scattering_lobes(params.single, broadcast_geometry(geom), self.single)

    def multiple_radiance(self, params: AFCParams, geom: ShadingGeometry, table=None):
        return self.multiple_scattering(params, geom, table) if self.multiple else None

    def multiple_scattering_table(self, params: AFCParams):
        """Dual Scattering's tables for f'_s^norm and the normaliser: once per evaluation, not per point."""
        if not self.multiple:
            return None
        normalised = normalised_lobes(params.multiple_scattering_lobes, self.multiple)
        return ds.dual_scattering_table(normalised.energies), normalised.inverse_energy

    def multiple_scattering(self, params: AFCParams, geom: ShadingGeometry, table=None):
        """Dual Scattering on f'_s^norm with the F.S. and B.S. adjusts (5.2.3), per unit irradiance."""
        geom = broadcast_geometry(geom)
        table, inverse_energy = self.multiple_scattering_table(params) if table is None else table
        at, inverse_energy = ds.lookup((table, inverse_energy), geom.theta_i)
        path = ds.path_to_light(geom.hair_count, geom.lit, at.a_f, at.beta_f2, ds.turned_variance(at, geom.inclination_per_turn2))
        theta_h, _ = half_angles(geom.theta_i, geom.theta_r)
        inverse_cos2_theta_d = geom.inverse_cos2_theta_d

        back_adjust = channels(params.back_color * params.back_intensity, theta_h)
        back_centre = at.delta_b + params.back_shift
        back_variance = at.sigma_b2 + params.back_width**2 + path.back_variance
        A_b = ds.attenuation_behind(at, geom.hairs_behind)  # the volume behind each point
        f_back = back_adjust * ds.backscattering(geom.theta_i, geom.theta_r, geom.cos_half_phi, A_b, back_centre, back_variance)
        lobes = params.multiple_scattering_lobes
        f_scatter = forward_scattering(lobes, self.multiple, theta_h, jnp.abs(geom.phi), geom.cos_half_phi, inverse_cos2_theta_d, path.variance)
        forward_adjust = channels(params.forward_color * params.forward_intensity, theta_h)
        f_scatter = forward_adjust * f_scatter * inverse_energy
        return ds.combine_multiple(path, f_back, f_scatter, geom.cos_theta_i)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _radiance(shader: AFCShader, params: AFCParams, table, geom: ShadingGeometry):
    return ds.DualScatteringShader.radiance(shader, params, geom, table)


def _radiance_jvp(shader: AFCShader, primals, tangents):
    params, table, geom = primals
    d_params, d_table, d_geom = tangents
    if not all(_is_zero(t) for t in jax.tree.leaves(d_geom, is_leaf=_is_zero)):
        raise NotImplementedError("the AFC shader's radiance is differentiable in its controls, not in its geometry")
    d_params, d_table = _instantiate(d_params, params), _instantiate(d_table, table)
    # ds.DualScatteringShader.radiance, each part computed once with its tangent
    combine = lambda f: directly_lit(f, geom)  # noqa: E731 (linear in f)
    radiance = combine(shader.single_scattering(params, geom))
    tangent = combine(pseudo_scattering_tangent(params.single, d_params.single, geom, shader.single))
    if shader.multiple:
        multiple = lambda p, t: shader.multiple_scattering(p, geom, t)  # noqa: E731
        value, d_value = jax.jvp(multiple, (params, table), (d_params, d_table))
        radiance, tangent = radiance + value, tangent + d_value
    return radiance, tangent


_radiance.defjvp(_radiance_jvp, symbolic_zeros=True)  # symbolic zeros: to see that the geometry is constant


def _is_zero(tangent) -> bool:
    return isinstance(tangent, SymbolicZero)


def _instantiate(tangents, primals):
    """``tangents`` with every symbolic zero (an input not being differentiated) made an array."""
    return jax.tree.map(lambda t, p: jnp.zeros_like(p) if _is_zero(t) else t, tangents, primals, is_leaf=_is_zero)


# ---------------------------------------------------------------- preset values


def params_from_values(values: dict, where: str) -> AFCParams:
    """AFCParams from a preset's ``params`` table (CONTRACT.md, "Preset file")."""
    known = set(LobeControls.CONTROLS) | set(AFCParams.CONTROLS) | {"multiple_scattering"}
    reject_unknown(values, known, where)
    single = LobeControls(**fields_from_values(LobeControls.CONTROLS, values, where))
    _check_glint_range(values, where)
    link = values.get("multiple_scattering", "linked")
    if link == "linked":
        multiple = None
    elif isinstance(link, dict):
        where_ms = f"{where}: 'multiple_scattering'"
        reject_unknown(link, LobeControls.CONTROLS, where_ms)
        _check_glint_range(link, where_ms)
        multiple = LobeControls(**fields_from_values(LobeControls.CONTROLS, link, where_ms, base=single))
    else:
        raise InputError(f"{where}: 'multiple_scattering' must be \"linked\" or a table, got {link!r}")
    adjusts = fields_from_values(AFCParams.CONTROLS, values, where)
    return AFCParams(single=single, multiple=multiple, **adjusts)


def values_from_params(params: AFCParams) -> dict:
    values = values_from_fields(LobeControls.CONTROLS, params.single)
    values.update(values_from_fields(AFCParams.CONTROLS, params))
    values["multiple_scattering"] = (
        "linked" if params.multiple is None else values_from_fields(LobeControls.CONTROLS, params.multiple)
    )
    return values


def _check_glint_range(values: dict, where: str):
    low_high = values.get("glint_angle_range")
    if low_high is not None and len(low_high) == 2 and low_high[0] > low_high[1]:
        raise InputError(f"{where}: 'glint_angle_range' must be [min, max], got {low_high!r}")
