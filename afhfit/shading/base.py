"""What every shader offers the renderer and the fitter, and the geometry it is evaluated on.

Angles follow Marschner et al. 2003 (and CONTRACT.md, "Python API"): ``theta_i`` and ``theta_r``
are the inclinations of the directions *toward the light* and *toward the viewer* from the fibre's
normal plane (sin theta = omega . tangent); ``phi = phi_r - phi_i`` in (-pi, pi] is their relative
azimuth around the fibre, 0 back toward the light, pi straight through the fibre.

Channels first. Every RGB quantity a shader computes per point is laid out (3, ...), the colour
channel before the points. XLA:CPU vectorises a fused per-point loop across the points only when
the channel axis is outermost: with (..., 3) the three channels are interleaved in memory, LLVM
turns down the strided vector stores, and the full artist-friendly shader ran 2.7x slower
(benchmarks/bench_shading.py, 10^6 pairs: 0.068 s against 0.026 s). The renderer keeps the
layout to its per-pixel sums; only ``afhfit.scattering`` returns the CONTRACT's (..., 3).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .lobes import inverse_cos2

# Float32 matrix products at full precision on every backend (the shaders, the renderer and the
# fitter all import this module): a GPU's default would round them to TF32's 10-bit mantissa,
# in the research shader's quadratures, the fit's Jacobian-vector products and J^T J.
jax.config.update("jax_default_matmul_precision", "highest")


DEEP_VOLUME = 1e4  # fibres behind a point that make the volume beneath it semi-infinite to the light
# The fibre's width as the camera sees it (offset h in [-1, 1]) in equal parts, each lit as its own
# shadow ray finds it (render/shadow_rays.blockers_across_width, research.visibility_across). On the
# blond 100k wig, the direct light under back_left / top_back against Mitsuba's: one part 1.35x /
# 1.36x, two 1.16x / 1.23x, four 1.07x / 1.14x, eight 1.10x (back_left); four, weighed by the
# camera's rays too (render/prepare.seen_share), 0.91x / 1.04x. With the references re-rendered
# and cells covered at every sub-sample opaque (2026-12-21): four 0.93x / 1.06x, right 1.06x;
# eight 0.97x / 1.00x, right 1.02x (brown: back_left 0.92x -> 0.96x, top_back 1.04x -> 1.00x).
# Under side light the light reaching the camera leaves near the fibre's edge (|h| > 0.5 holds
# 88% of it under `right`) where the shadow changes fastest across the width, and a quarter's
# middle ray misjudged it. Eight parts cost twice the rays of four.
WIDTH_PARTS = 8


class ShadingGeometry(eqx.Module):
    """Everything a shader needs at a (fragment, light) pair; broadcastable arrays.

    Nothing here depends on the shading controls, so the renderer computes it once per scene,
    trigonometry included: a cosine costs as much as ten exponentials on a CPU, and every shader
    term needs the three below. Build one with :func:`geometry`, which keeps them consistent.
    """

    theta_i: Float[Array, "..."]
    theta_r: Float[Array, "..."]
    phi: Float[Array, "..."]
    # the mean number of fibres a ray toward the light crosses from around the point, blocked or
    # not (the light-space grid's count, render/shadows.py): the Poisson mean of the counts there
    hair_count: Float[Array, "..."]
    # the light reaching each WIDTH_PARTS-th of the fibre's width, per unit of the width the camera
    # sees there (render/prepare.seen_share: a part the camera does not see weighs 0, and the
    # parts it sees make up for it): the shaders average over the parts, and its mean is directFraction
    lit_across: Float[Array, "... parts"]
    hairs_behind: Float[Array, "..."]  # fibres beyond the point along the light (DEEP_VOLUME: the model's)
    # (d theta_i / d phi)^2 for a turn phi of the light about the first fibres its shadow rays meet
    # (mean over the blocked parts it shows; 0 where none is; render/shadow_rays.py): how much of the
    # forward-scattered light's azimuthal spread about those fibres turns into longitudinal spread
    # about this one (dual_scattering.turned_variance); sin^2 of their angle where the light crosses both squarely
    inclination_per_turn2: Float[Array, "..."]
    strand_random: Float[Array, "..."]  # uniform in [0, 1), fixed per strand (glint angles)
    cos_theta_i: Float[Array, "..."]
    inverse_cos2_theta_d: Float[Array, "..."]  # 1 / cos^2(theta_d), floored (lobes.inverse_cos2)
    cos_half_phi: Float[Array, "..."]  # max(cos(phi / 2), 0): float32 pi exceeds pi

    @property
    def lit(self):
        """The share of the fibre's width the light reaches unblocked: the model's directFraction."""
        return jnp.mean(self.lit_across, axis=-1)


def geometry(theta_i, theta_r, phi, hair_count=0.0, strand_random=0.5, hairs_behind=None, lit_across=None,
             inclination_per_turn2=None) -> ShadingGeometry:
    """A :class:`ShadingGeometry` from array-likes (defaults: lit directly, middle glint angle,
    a volume of fibres beneath as deep as Dual Scattering's semi-infinite one, the fibres in front
    parallel to this one, as the model takes them). ``lit_across`` (..., WIDTH_PARTS) defaults to
    the model's real-time blend of the count, clip(1 - n), on the whole width; ``inclination_per_turn2``
    to 0 in the count's shape."""
    hairs_behind = DEEP_VOLUME if hairs_behind is None else hairs_behind
    inclination_per_turn2 = jnp.zeros_like(jnp.asarray(hair_count)) if inclination_per_turn2 is None else inclination_per_turn2
    theta_i, theta_r, phi, hair_count, strand_random, hairs_behind, inclination_per_turn2 = (
        jnp.asarray(x) for x in (theta_i, theta_r, phi, hair_count, strand_random, hairs_behind, inclination_per_turn2)
    )
    if lit_across is None:
        lit_across = jnp.repeat(jnp.clip(1.0 - hair_count, 0.0, 1.0)[..., None], WIDTH_PARTS, axis=-1)
    return ShadingGeometry(
        theta_i=theta_i, theta_r=theta_r, phi=phi, hair_count=hair_count, lit_across=jnp.asarray(lit_across),
        hairs_behind=hairs_behind, strand_random=strand_random, inclination_per_turn2=inclination_per_turn2,
        cos_theta_i=jnp.cos(theta_i),
        inverse_cos2_theta_d=inverse_cos2(0.5 * (theta_r - theta_i)),
        cos_half_phi=jnp.maximum(jnp.cos(0.5 * phi), 0.0),
    )


def broadcast_geometry(geom: ShadingGeometry) -> ShadingGeometry:
    """Every field of ``geom`` broadcast to their common shape (``lit_across`` to it and its
    parts), so that :func:`channels` lines the channel axis up in front of all of them."""
    fields = {f.name: getattr(geom, f.name) for f in dataclasses.fields(geom)}
    across = fields.pop("lit_across")
    shape = jnp.broadcast_shapes(jnp.shape(across)[:-1], *(jnp.shape(a) for a in fields.values()))
    return ShadingGeometry(lit_across=jnp.broadcast_to(across, shape + jnp.shape(across)[-1:]),
                           **{name: jnp.broadcast_to(a, shape) for name, a in fields.items()})


def channels(rgb, points):
    """An RGB triple (3,) shaped (3, 1, ..., 1) to broadcast against per-point arrays like ``points``."""
    return jnp.reshape(rgb, (3,) + (1,) * jnp.ndim(points))


def computed_apart(table):
    """``table`` itself, but computed before and apart from what uses it.

    XLA:CPU fuses cheap elementwise producers into their consumers, so what a shader computes
    once per evaluation (tables, per-lobe weights) would be redone for every point that uses
    it. It never fuses a matrix product into its consumers, and a product with the identity is
    exact at full precision (HIGHEST: a GPU's default float32 matmul would round to TF32). (An
    optimisation barrier is removed before fusion on the CPU.)
    """
    rows = table.reshape(table.shape[0], -1)
    identity = jnp.eye(rows.shape[1], dtype=rows.dtype)
    return jnp.matmul(rows, identity, precision=jax.lax.Precision.HIGHEST).reshape(table.shape)


def directly_lit(f, geom: ShadingGeometry):
    """f cos(theta_i) lit: the single scattering ``f`` (channels first) as the light reaching
    the share ``lit`` of the fibre unblocked makes it shine (the model's directFraction)."""
    return geom.lit * f * geom.cos_theta_i


class AbstractShader(eqx.Module):
    """A hair shader: a static configuration (fields) evaluated with a parameter pytree.

    Concrete shaders are small: they hold only static switches (which components are computed),
    and their parameters are a separate pytree so that the fitter can differentiate through them.
    """

    name: ClassVar[str]

    @abc.abstractmethod
    def single_scattering(self, params, geom: ShadingGeometry) -> Float[Array, "3 ..."]:
        """The fibre scattering function f_s(theta_i, theta_r, phi) (per unit solid angle), RGB
        channels first."""

    def multiple_scattering_table(self, params):
        """What the shader computes once per evaluation rather than per point (Dual Scattering's
        tables), or None. The renderer computes it once and hands it to every chunk of points."""
        return None

    @abc.abstractmethod
    def radiance(self, params, geom: ShadingGeometry, table=None) -> Float[Array, "3 ..."]:
        """Outgoing radiance per unit irradiance of a directional light: f cos(theta_i), with
        self-shadowing and multiple scattering where the shader has them; channels first.
        ``table``: ``multiple_scattering_table(params)``, computed here when not given."""

    def single_scattering_lobes(self, params, geom: ShadingGeometry) -> dict[str, Float[Array, "3 ..."]]:
        """f_s lobe by lobe, {lobe name: its term}, channels first: the terms whose sum is
        ``single_scattering`` (the render passes' per-lobe images). Default: one lobe, "single"."""
        return {"single": self.single_scattering(params, geom)}

    def direct_lobes(self, params, geom: ShadingGeometry) -> dict[str, Float[Array, "3 ..."]]:
        """Each lobe of ``single_scattering_lobes`` lit directly by the light: f_s cos(theta_i)
        times the share of the fibre the light reaches (``geom.lit``). They sum to
        :meth:`direct_single`, the directly lit part of ``radiance``. A shader that resolves where
        across the fibre's width its light leaves (the research shader) weighs each part of the
        width by its own visibility instead, and overrides both."""
        geom = broadcast_geometry(geom)
        lobes = self.single_scattering_lobes(params, geom)
        return {name: directly_lit(f, geom) for name, f in lobes.items()}

    def direct_single(self, params, geom: ShadingGeometry) -> Float[Array, "3 ..."]:
        """The single scattering lit directly by the light, f_s cos(theta_i) lit: the sum of
        :meth:`direct_lobes`."""
        geom = broadcast_geometry(geom)
        return directly_lit(self.single_scattering(params, geom), geom)

    def multiple_radiance(self, params, geom: ShadingGeometry, table=None) -> Float[Array, "3 ..."] | None:
        """The rest of ``radiance`` beside the directly lit single scattering (``direct_lobes``),
        or None where the shader has none (the default): not computed, zero."""
        return None
