"""Mitsuba 3's ``hair`` BSDF as the fibre function a sub-pixel fibre shows, in afhfit's angles.

A camera ray hits a fibre at offset h = sin(gamma) across its width, uniformly in h for a fibre
thinner than a pixel, and Mitsuba's path integrator returns there, for a directional light of
irradiance E, E times the BSDF's ``eval(si, wo)`` with ``si.wi`` the camera's direction and ``wo``
the light's, both in the local frame of the hit (y along the fibre, root to tip; z the normal at
the hit; x = y x z). The hair BSDF's eval is sum_p M_p 2 pi A_p N_p with no cosine (Mitsuba's
eval includes the cosine, and the hair model's S already is that product: pbrt divides its f
by |cos| and multiplies it back, Mitsuba does neither). So a pixel covered by a fraction c of
fibre shows

    c E F(theta_i, theta_r, phi),   F = 1/2 int_{-1}^{1} eval(omega_r(h), omega_i) dh,

which is what afhfit's renderer forms as c E S(theta_i, theta_r, phi) cos(theta_i): F is the
reference for S cos(theta_i). The average runs over the camera's offset only: h, A_p and the
cuticle tilt are parametrised by the camera's direction in Mitsuba's eval.

Angles are afhfit's (CONTRACT.md, "Python API"): theta = asin(omega . t) for the light (theta_i)
and the camera (theta_r), t the tangent root to tip; phi = phi_r - phi_i, the angle from the
light's projection on the normal plane to the camera's, counter-clockwise about t (0 back
toward the light, pi straight through). In Mitsuba's frame the azimuth atan2(z, x) turns the
other way about y, so phi is Mitsuba's phi_o - phi_i (light minus camera).

The integral over h is taken in gamma (h = sin gamma, dh = cos gamma dgamma), where the
integrand is smooth up to the fibre's edges (A_p and Phi(p, h) have a square-root singularity
in h there), with Gauss-Legendre nodes.
"""

from __future__ import annotations

import math

import numpy as np

from ..shading.research import EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A
from .mitsuba import select_variant

AIR_IOR = 1.000277  # Mitsuba's "air", the hair BSDF's default ext_ior
DEFAULT_NODES = 64


def camera_offset_nodes(nodes: int):
    """(gamma_j, w_j): the h-average 1/2 int f(h) dh = sum_j w_j f(sin gamma_j), Gauss-Legendre in gamma
    with the Jacobian cos(gamma) / 2 folded into the weights."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    gamma = 0.5 * math.pi * x
    return gamma, 0.25 * math.pi * w * np.cos(gamma)


def local_directions(theta_i, theta_r, phi, gamma):
    """(camera, light): unit vectors (..., 3) in the hair BSDF's local frame for a camera ray at
    offset angle gamma (h = sin gamma).

    camera = (-cos theta_r sin gamma, sin theta_r, cos theta_r cos gamma), whose Mitsuba gamma()
    is gamma and azimuth atan2(z, x) = pi/2 + gamma; the light's azimuth is that plus phi.
    """
    theta_i, theta_r, phi, gamma = np.broadcast_arrays(theta_i, theta_r, phi, gamma)
    phi_light = 0.5 * math.pi + gamma + phi
    camera = np.stack([-np.cos(theta_r) * np.sin(gamma), np.sin(theta_r), np.cos(theta_r) * np.cos(gamma)], axis=-1)
    light = np.stack([np.cos(theta_i) * np.cos(phi_light), np.sin(theta_i), np.cos(theta_i) * np.sin(phi_light)], axis=-1)
    return camera, light


def _eval_scalar(mi, bsdf, camera, light):
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    out = np.empty(camera.shape[:-1] + (3,))
    for k, (wi, wo) in enumerate(zip(camera, light)):
        si.wi = mi.Vector3f(*wi)
        out[k] = bsdf.eval(ctx, si, mi.Vector3f(*wo))
    return out


def _eval_vectorised(mi, bsdf, camera, light):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, camera.shape[0])
    si.wi = mi.Vector3f(*(np.ascontiguousarray(camera[:, k], np.float32) for k in range(3)))
    wo = mi.Vector3f(*(np.ascontiguousarray(light[:, k], np.float32) for k in range(3)))
    return np.asarray(bsdf.eval(mi.BSDFContext(), si, wo), np.float64).T


def hair_eval(bsdf: dict, camera, light, *, variant: str | None = None) -> np.ndarray:
    """Mitsuba's ``hair`` ``eval`` for local directions camera (si.wi) and light (wo), (N, 3) each:
    RGB (N, 3). ``bsdf``: the hair BSDF's dictionary ("type" may be left out)."""
    import mitsuba as mi

    if variant is not None or mi.variant() is None:
        select_variant(variant)
    plugin = mi.load_dict({**bsdf, "type": "hair"})
    camera, light = np.asarray(camera, np.float64), np.asarray(light, np.float64)
    evaluate = _eval_scalar if mi.variant().startswith("scalar") else _eval_vectorised
    return evaluate(mi, plugin, camera, light)


def fibre_function(bsdf: dict, theta_i, theta_r, phi, *, nodes: int = DEFAULT_NODES,
                   variant: str | None = None) -> np.ndarray:
    """F(theta_i, theta_r, phi) = 1/2 int_{-1}^{1} eval(omega_r(h), omega_i) dh of Mitsuba's ``hair``
    BSDF ``bsdf`` (its dictionary): the radiance per unit irradiance of a sub-pixel fibre, the
    reference for afhfit's S cos(theta_i). Angles in radians in afhfit's convention (module
    docstring), arrays that broadcast together; returns RGB (..., 3) float64.

    ``nodes`` Gauss-Legendre nodes in the offset angle gamma; ``variant``: a Mitsuba variant, else
    the current one, else :func:`select_variant`'s (llvm_ad_rgb if it runs: thousands of angles
    x 64 nodes in about a second; scalar_rgb: about 5 us per evaluation).
    """
    theta_i, theta_r, phi = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (theta_i, theta_r, phi)))
    gamma, weights = camera_offset_nodes(nodes)
    camera, light = local_directions(theta_i[..., None], theta_r[..., None], phi[..., None], gamma)
    values = hair_eval(bsdf, camera.reshape(-1, 3), light.reshape(-1, 3), variant=variant)
    return np.einsum("...hc,h->...c", values.reshape(theta_i.shape + (nodes, 3)), weights)


def research_controls(bsdf: dict) -> dict:
    """The research shader's controls (CONTRACT.md) equal to Mitsuba's ``hair`` dictionary ``bsdf``:
    ior = int_ior / ext_ior (Mitsuba's eta; ext_ior defaults to air, 1.000277), absorption =
    sigma_a * scale, or eumelanin (0.419, 0.697, 1.37) + pheomelanin (0.187, 0.4, 1.05), in
    linear RGB; cuticle_tilt = scale_tilt (degrees); the two roughnesses. Indices must be numbers."""
    eta = float(bsdf.get("int_ior", 1.55)) / float(bsdf.get("ext_ior", AIR_IOR))
    if "sigma_a" in bsdf:
        sigma_a = bsdf["sigma_a"]
        value = sigma_a["value"] if isinstance(sigma_a, dict) else sigma_a
        absorption = list(float(bsdf.get("scale", 1.0)) * np.broadcast_to(np.asarray(value, np.float64), (3,)))
    else:
        eumelanin, pheomelanin = float(bsdf.get("eumelanin", 1.3)), float(bsdf.get("pheomelanin", 0.2))
        absorption = [eumelanin * e + pheomelanin * p for e, p in zip(EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A)]
    return {
        "ior": eta,
        "absorption": [float(a) for a in absorption],
        "cuticle_tilt": float(bsdf.get("scale_tilt", 2.0)),
        "longitudinal_roughness": float(bsdf.get("longitudinal_roughness", 0.3)),
        "azimuthal_roughness": float(bsdf.get("azimuthal_roughness", 0.3)),
    }
