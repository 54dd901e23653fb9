"""The "production" shader of the paper's evaluation (section 7): an ad hoc Kajiya-Kay hair shader
with the controls such shaders grew over the years.

Written in fibre angles (base.py): theta_i, theta_r the inclinations toward the light and the
viewer, phi their relative azimuth (0: viewer on the light's side, front lit; pi: back lit).

    f = D(phi) (f_diffuse + f_specular + f_secondary) + f_rim,    radiance = directFraction f cos(theta_i)

- Kajiya-Kay diffuse (Kajiya and Kay 1989): radiance K_d sin(T, L) = K_d cos(theta_i), so
  f_diffuse = C_d I_d and the cos(theta_i) is the one every term gets from base.directly_lit.
- Kajiya-Kay specular: cos^p of the angle between the view and the mirror cone theta_r = -theta_i
  of the light, cos(theta_i + theta_r) = sin(T,L) sin(T,E) - (T.L)(T.E) in fibre angles; a shifted
  tangent (the production "specular shift") moves the cone to theta_h = shift:
  f_specular = C_s I_s max(0, cos(2 (theta_h - shift)))^p. The secondary highlight is a second
  such lobe, coloured and shifted the other way, standing in for TRT.
- Goldman's fake fur (1997) directionality D(phi) = g_front (1 + cos phi)/2 + g_back (1 - cos phi)/2,
  cos phi = (T x L).(T x E) / (|T x L| |T x E|), mixing front-lit and back-lit gains.
- A back-lit rim in the same manner: f_rim = C_rim I_rim ((1 - cos phi)/2)^e, zero in front light.

No multiple scattering: hairs between the point and the light only shadow it (directFraction).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .base import AbstractShader, ShadingGeometry, broadcast_geometry, channels
from .controls import Control, fields_from_values, reject_unknown, values_from_fields

COMPONENTS = ("diffuse", "specular", "secondary", "rim")


class ProductionParams(eqx.Module):
    """The Kajiya-Kay controls (angles in radians, colours linear RGB)."""

    diffuse_color: jnp.ndarray
    diffuse_intensity: jnp.ndarray
    specular_color: jnp.ndarray
    specular_intensity: jnp.ndarray
    specular_shift: jnp.ndarray
    specular_exponent: jnp.ndarray
    secondary_color: jnp.ndarray
    secondary_intensity: jnp.ndarray
    secondary_shift: jnp.ndarray
    secondary_exponent: jnp.ndarray
    rim_color: jnp.ndarray
    rim_intensity: jnp.ndarray
    rim_exponent: jnp.ndarray
    frontlit_gain: jnp.ndarray
    backlit_gain: jnp.ndarray

    # Blond: a warm diffuse, a white primary highlight shifted toward the root (as Marschner's
    # alpha_R), a golden secondary highlight shifted toward the tip, a warm rim. An exponent p
    # gives a lobe of about 1 / (2 sqrt(p)) radians in theta_h: 30 -> 5 degrees, 8 -> 10 degrees.
    CONTROLS: ClassVar[dict[str, Control]] = {
        "diffuse_color": Control((0.85, 0.65, 0.4), 0.0, 1.0, "rgb", "Kajiya-Kay diffuse colour"),
        "diffuse_intensity": Control(0.25, 0.0, 1000.0, "", "Kajiya-Kay diffuse intensity"),
        "specular_color": Control((1.0, 1.0, 1.0), 0.0, 1.0, "rgb", "primary highlight colour"),
        "specular_intensity": Control(0.3, 0.0, 1000.0, "", "primary highlight peak"),
        "specular_shift": Control(-5.0, -45.0, 45.0, "deg", "primary highlight cone shift, in theta_h"),
        "specular_exponent": Control(30.0, 1.0, 1000.0, "", "primary highlight exponent"),
        "secondary_color": Control((0.9, 0.65, 0.35), 0.0, 1.0, "rgb", "secondary highlight colour"),
        "secondary_intensity": Control(0.2, 0.0, 1000.0, "", "secondary highlight peak"),
        "secondary_shift": Control(7.5, -45.0, 45.0, "deg", "secondary highlight cone shift, in theta_h"),
        "secondary_exponent": Control(8.0, 1.0, 1000.0, "", "secondary highlight exponent"),
        "rim_color": Control((1.0, 0.85, 0.6), 0.0, 1.0, "rgb", "back-lit rim colour"),
        "rim_intensity": Control(0.4, 0.0, 1000.0, "", "back-lit rim peak"),
        "rim_exponent": Control(8.0, 1.0, 1000.0, "", "directionality exponent of the rim"),
        "frontlit_gain": Control(1.0, 0.0, 100.0, "", "Goldman's gain for front light"),
        "backlit_gain": Control(0.6, 0.0, 100.0, "", "Goldman's gain for back light"),
    }


# ---------------------------------------------------------------- terms


def positive_power(x, p):
    """max(x, 0)^p with finite gradients in x and p everywhere (0 where x <= 0)."""
    positive = x > 0
    safe = jnp.where(positive, x, 1.0)
    return jnp.where(positive, safe**p, 0.0)


def kajiya_kay_diffuse(color, intensity):
    """f_diffuse = C_d I_d: Kajiya-Kay's K_d sin(T, L) once base.directly_lit applies cos(theta_i)."""
    return color * intensity


def kajiya_kay_specular(theta_i, theta_r, shift, exponent):
    """max(0, cos(theta_i + theta_r - 2 shift))^p: Kajiya-Kay's (cone angle) cosine power about the
    shifted mirror cone theta_r = 2 shift - theta_i, i.e. theta_h = shift (Kajiya and Kay 1989)."""
    return positive_power(jnp.cos(theta_i + theta_r - 2.0 * shift), exponent)


def front_lit(phi):
    """(1 + cos phi) / 2 = cos^2(phi / 2): 1 with the viewer on the light's side, 0 behind the fibre."""
    return jnp.square(jnp.cos(0.5 * phi))


def back_lit(phi):
    """(1 - cos phi) / 2 = sin^2(phi / 2): Goldman's (1 - kappa) / 2."""
    return jnp.square(jnp.sin(0.5 * phi))


def goldman_directionality(phi, frontlit_gain, backlit_gain):
    """D = g_front (1 + kappa)/2 + g_back (1 - kappa)/2, kappa = cos phi (Goldman 1997, f_dir)."""
    return frontlit_gain * front_lit(phi) + backlit_gain * back_lit(phi)


def rim(phi, exponent):
    """((1 - cos phi) / 2)^e: Goldman's back-lit directionality sharpened by the rim exponent."""
    return positive_power(back_lit(phi), exponent)


def components(c: ProductionParams, geom: ShadingGeometry, present=frozenset(COMPONENTS)):
    """{component: its term of f}, RGB channels first (3, ...), for the components asked for."""
    geom = broadcast_geometry(geom)
    theta_i, theta_r, phi = geom.theta_i, geom.theta_r, geom.phi
    direction = goldman_directionality(phi, c.frontlit_gain, c.backlit_gain)
    out = {}
    if "diffuse" in present:
        out["diffuse"] = channels(kajiya_kay_diffuse(c.diffuse_color, c.diffuse_intensity), phi) * direction
    if "specular" in present:
        lobe = kajiya_kay_specular(theta_i, theta_r, c.specular_shift, c.specular_exponent)
        out["specular"] = channels(c.specular_color, phi) * (c.specular_intensity * direction * lobe)
    if "secondary" in present:
        lobe = kajiya_kay_specular(theta_i, theta_r, c.secondary_shift, c.secondary_exponent)
        out["secondary"] = channels(c.secondary_color, phi) * (c.secondary_intensity * direction * lobe)
    if "rim" in present:
        out["rim"] = channels(c.rim_color, phi) * (c.rim_intensity * rim(phi, c.rim_exponent))
    return out


# ---------------------------------------------------------------- the shader


class ProductionShader(AbstractShader):
    """The Kajiya-Kay production shader; ``components`` (static) says which terms are computed."""

    components: frozenset[str] = eqx.field(static=True, default=frozenset(COMPONENTS))
    name: ClassVar[str] = "production"

    @classmethod
    def for_params(cls, params: ProductionParams, free: frozenset[str] = frozenset()) -> "ProductionShader":
        """Leave out every component whose intensity is zero and not being fitted (``free``)."""

        def on(name):
            control = f"{name}_intensity"
            return control in free or float(getattr(params, control)) != 0.0

        return cls(components=frozenset(x for x in COMPONENTS if on(x)))

    def single_scattering(self, params: ProductionParams, geom: ShadingGeometry):
        parts = components(params, geom, self.components)
        return sum(parts.values()) if parts else jnp.zeros((3,) + broadcast_geometry(geom).phi.shape)

    def single_scattering_lobes(self, params: ProductionParams, geom: ShadingGeometry):
        """{component: its term of f}: diffuse, specular, secondary, rim, those computed."""
        return components(params, geom, self.components)

    def radiance(self, params: ProductionParams, geom: ShadingGeometry, table=None):
        geom = broadcast_geometry(geom)
        return self.direct_single(params, geom)


# ---------------------------------------------------------------- preset values


def params_from_values(values: dict, where: str) -> ProductionParams:
    """ProductionParams from a preset's ``params`` table; missing keys take the defaults."""
    reject_unknown(values, ProductionParams.CONTROLS, where)
    return ProductionParams(**fields_from_values(ProductionParams.CONTROLS, values, where))


def values_from_params(params: ProductionParams) -> dict:
    return values_from_fields(ProductionParams.CONTROLS, params)
