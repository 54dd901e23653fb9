"""The research shader (Marschner / pbrt HairBxDF + Dual Scattering): energy, symmetry, limits,
against independent float64 computations."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate

from afhfit.errors import InputError
from afhfit.shading.base import WIDTH_PARTS
from afhfit.shading import SHADERS, geometry, research, shader_for
from afhfit.shading import dual_scattering as ds

DEG = math.pi / 180
CLEAR = [0.0, 0.0, 0.0]


def params(**values):
    return research.params_from_values(values, "test")


def in_float64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


def geometry64(*fields):
    return geometry(*(jnp.asarray(x, jnp.float64) for x in fields))


# Compiled once per shape: eager evaluation dispatches hundreds of small operations.
single = eqx.filter_jit(lambda shader, p, g: shader.single_scattering(p, g))
radiance = eqx.filter_jit(lambda shader, p, g: shader.radiance(p, g))
multiple = eqx.filter_jit(lambda shader, p, g: shader.multiple_scattering(p, g))
components = eqx.filter_jit(research.scattering_components)
direct = eqx.filter_jit(lambda shader, p, g: shader.direct_lobes(p, g))
table_of = eqx.filter_jit(lambda shader, p: shader.multiple_scattering_table(p))


# ---------------------------------------------------------------- building blocks


@pytest.mark.parametrize("v", [4e-4, 0.02, 0.3, 5.0])
@pytest.mark.parametrize("theta_i", [-85.0, -30.0, 0.0, 60.0])
def test_longitudinal_term_integrates_to_one(v, theta_i):
    ti = theta_i * DEG
    with jax.enable_x64(True):
        m = lambda tr: float(research.longitudinal(jnp.float64(ti), jnp.float64(tr), jnp.float64(v))) * math.cos(tr)
        value = integrate.quad(m, -math.pi / 2, math.pi / 2, points=[-ti], limit=400)[0]
    assert value == pytest.approx(1.0, abs=1e-6)


def test_longitudinal_term_is_de_eons_and_reciprocal():
    """Our stable form equals d'Eon's exp(-sin sin / v) I0(cos cos / v) / (2 v sinh(1/v)), and M(i, r) = M(r, i)."""
    from scipy.special import i0

    ti, tr = np.meshgrid(np.linspace(-1.5, 1.5, 7), np.linspace(-1.5, 1.5, 7))
    for v in (0.05, 0.4, 3.0):
        direct = np.exp(-np.sin(ti) * np.sin(tr) / v) * i0(np.cos(ti) * np.cos(tr) / v) / (2 * v * np.sinh(1 / v))
        with jax.enable_x64(True):
            ours = np.asarray(research.longitudinal(jnp.asarray(ti), jnp.asarray(tr), jnp.float64(v)))
            swapped = np.asarray(research.longitudinal(jnp.asarray(tr), jnp.asarray(ti), jnp.float64(v)))
        np.testing.assert_allclose(ours, direct, rtol=1e-6)  # lobes._bessel_parts: Abramowitz and Stegun, 5e-7
        np.testing.assert_allclose(swapped, ours, rtol=1e-12)


@pytest.mark.parametrize("v", [4e-4, 0.01, 0.3, 5.0, 100.0])
def test_longitudinal_derivative_is_de_eons_exact_one(v):
    """The written-out derivative of d'Eon's lobe (lobes.deon_longitudinal's JVP, A&S Bessel
    polynomials) against central differences of the lobe written with scipy's exact i0e, in every
    argument, razor-thin to flat; and the Bessel parts against scipy's i0e and i1e."""
    from scipy import special

    from afhfit.shading import lobes

    def exact(ti, tr, v):
        a = np.maximum(np.cos(ti) * np.cos(tr), 0) / v
        return special.i0e(a) * np.exp(-2 * np.sin(0.5 * (ti + tr)) ** 2 / v) / (v * -np.expm1(-2 / v))

    rng = np.random.default_rng(3)
    ti, tr = rng.uniform(-1.5, 1.5, (2, 500))
    with jax.enable_x64(True):
        grads = jax.vmap(jax.grad(lambda a, b, c: lobes.deon_longitudinal(a, b, c), argnums=(0, 1, 2)), (0, 0, None))(ti, tr, v)
        x = np.concatenate([np.linspace(0, 10, 2001), np.geomspace(10, 1e5, 200)])
        value, slope = (np.asarray(y) for y in lobes._bessel_parts(jnp.asarray(x)))
    np.testing.assert_allclose(value, special.i0e(x), rtol=6e-7)
    np.testing.assert_allclose(slope, special.i1e(x) / special.i0e(x) - 1, rtol=2e-3, atol=5e-7)
    h = 1e-7
    numeric = [(exact(ti + h, tr, v) - exact(ti - h, tr, v)) / (2 * h), (exact(ti, tr + h, v) - exact(ti, tr - h, v)) / (2 * h),
               (exact(ti, tr, v * (1 + h)) - exact(ti, tr, v * (1 - h))) / (2 * h * v)]
    for ours, theirs in zip(grads, numeric):
        # the polynomials' I1/I0 - 1 ~ -1/2a is good to 1e-3 of itself for a ~ 1e4 (v = 4e-4): 5e-4 of the largest slope
        assert np.max(np.abs(np.asarray(ours) - theirs)) <= 1e-3 * np.max(np.abs(theirs))


def test_fresnel_limits():
    for eta in (1.1, 1.55, 3.0):
        f0, t0 = research.fresnel(jnp.float32(1.0), eta)
        assert float(f0) == pytest.approx(((eta - 1) / (eta + 1)) ** 2, rel=1e-5)
        f90, t90 = research.fresnel(jnp.float32(0.0), eta)
        assert float(f90) == pytest.approx(1.0) and float(t90) == 0.0
        c = jnp.linspace(0.0, 1.0, 101)
        f, t = research.fresnel(c, eta)
        np.testing.assert_allclose(f + t, 1.0, atol=1e-6)
        assert np.all(np.diff(np.asarray(f)) <= 1e-7)  # less reflection toward normal incidence
    # against Snell and the Fresnel equations at 45 degrees, eta 1.55
    ci = math.cos(math.pi / 4)
    ct = math.sqrt(1 - (math.sin(math.pi / 4) / 1.55) ** 2)
    rs = ((ci - 1.55 * ct) / (ci + 1.55 * ct)) ** 2
    rp = ((1.55 * ci - ct) / (1.55 * ci + ct)) ** 2
    assert float(research.fresnel(jnp.float32(ci), 1.55)[0]) == pytest.approx((rs + rp) / 2, rel=1e-5)


def test_attenuations_sum_to_one_with_absorbed():
    rng = np.random.default_rng(0)
    f = jnp.asarray(rng.uniform(0, 1, 50))
    T = jnp.asarray(rng.uniform(0, 1, (50, 3)))
    a, absorbed = research.attenuations(f, 1 - f, T, 1 - T)
    np.testing.assert_allclose(jnp.sum(a, axis=-2) + absorbed, 1.0, atol=1e-6)
    # Marschner's series, summed far: A_p = (1 - f)^2 f^(p-1) T^p for p >= 1
    fp, Tp = np.asarray(f)[:, None], np.asarray(T)
    series = sum((1 - fp) ** 2 * fp ** (p - 1) * Tp**p for p in range(3, 400))
    np.testing.assert_allclose(a[:, 3], series, rtol=1e-4, atol=1e-7)
    # lossless and grazing: no 0/0
    a, absorbed = research.attenuations(jnp.ones(1), jnp.zeros(1), jnp.ones((1, 3)), jnp.zeros((1, 3)))
    assert np.all(np.isfinite(a)) and float(jnp.sum(a)) == pytest.approx(3.0) and float(jnp.sum(absorbed)) == 0.0


@pytest.mark.parametrize("beta_n", [0.05, 0.3, 1.0])
def test_azimuthal_term_normalised_and_its_back_mass(beta_n):
    s = float(research.logistic_scale(jnp.float32(beta_n)))
    for exit_phi in (-7.0, -2.0, 0.3, 2.9, 9.0):
        with jax.enable_x64(True):
            n = lambda x: float(research.azimuthal(jnp.float64(x), jnp.float64(exit_phi), jnp.float64(s)))
            peak = float(research.wrap_angle(jnp.float64(exit_phi)))
            mass = lambda a, b: integrate.quad(n, a, b, points=[p for p in (peak,) if a < p < b] or None, limit=400)[0]
            total = mass(-math.pi, math.pi)
            back = mass(-math.pi / 2, math.pi / 2)
            ours = float(research.azimuthal_back_mass(jnp.float64(exit_phi), jnp.float64(s)))
        assert total == pytest.approx(1.0, abs=1e-6)
        assert ours == pytest.approx(back, abs=1e-6)


def reference_scattering(theta_i, theta_r, phi, eta, sigma_a, alpha, beta_m, beta_n):
    """S written out as Mitsuba's hair eval (pbrt-v4's HairBxDF::f loop), in float64 numpy,
    independent of our code: the camera's side (theta_r, h) parametrises A_p and N_p and carries
    the tilt rotation (reframe_with_scales: -2 alpha, alpha, 4 alpha), the sum has no cosine and
    is S cos(theta_i); averaged over h by the same Gauss-Legendre rule."""
    from scipy.special import i0

    v0 = (0.726 * beta_m + 0.812 * beta_m**2 + 3.7 * beta_m**20) ** 2
    v = [v0, v0 / 4, 4 * v0, 4 * v0]
    s = math.sqrt(math.pi / 8) * (0.265 * beta_n + 1.194 * beta_n**2 + 5.372 * beta_n**22)
    # Mitsuba's eval with si.wi the camera: its "incident" side is theta_r, its wo the light
    sin_i, cos_i, sin_r, cos_r = math.sin(theta_r), math.cos(theta_r), math.sin(theta_i), math.cos(theta_i)

    def mp(sin_a, cos_a, var):
        return math.exp(-sin_a * sin_r / var) * i0(cos_a * cos_r / var) / (2 * var * math.sinh(1 / var))

    def fr_dielectric(c):
        ct = math.sqrt(1 - (1 - c * c) / eta**2)
        return 0.5 * (((c - eta * ct) / (c + eta * ct)) ** 2 + ((eta * c - ct) / (eta * c + ct)) ** 2)

    def trimmed_logistic(x):
        cdf = lambda y: 1 / (1 + math.exp(-y / s))
        return math.exp(-abs(x) / s) / (s * (1 + math.exp(-abs(x) / s)) ** 2) / (cdf(math.pi) - cdf(-math.pi))

    nodes, weights = np.polynomial.legendre.leggauss(research.H_NODES)
    total = np.zeros(3)
    for h, w in zip(nodes, weights):
        gamma_i = math.asin(h)
        eta_p = math.sqrt(eta**2 - sin_i**2) / cos_i
        gamma_t = math.asin(h / eta_p)
        cos_t = math.sqrt(1 - (sin_i / eta) ** 2)
        T = np.exp(-np.asarray(sigma_a) * 2 * math.cos(gamma_t) / cos_t)
        f = fr_dielectric(cos_i * math.cos(gamma_i))
        a = [f * np.ones(3), (1 - f) ** 2 * T, (1 - f) ** 2 * T**2 * f]
        a.append(a[2] * f * T / (1 - T * f))
        for p, k in zip(range(3), (-2, 1, 4)):
            sin_a = sin_i * math.cos(k * alpha) + cos_i * math.sin(k * alpha)
            cos_a = abs(cos_i * math.cos(k * alpha) - sin_i * math.sin(k * alpha))
            dphi = phi - (2 * p * gamma_t - 2 * gamma_i + p * math.pi)
            while dphi > math.pi:
                dphi -= 2 * math.pi
            while dphi < -math.pi:
                dphi += 2 * math.pi
            total += 0.5 * w * mp(sin_a, cos_a, v[p]) * a[p] * trimmed_logistic(dphi)
        total += 0.5 * w * mp(sin_i, cos_i, v[3]) * a[3] / (2 * math.pi)
    return total / cos_r


def test_single_scattering_is_pbrts_hair_function_averaged_over_h():
    rng = np.random.default_rng(1)
    shader = research.ResearchShader()
    for _ in range(12):
        c = dict(ior=rng.uniform(1.3, 2.0), absorption=list(rng.uniform(0, 3, 3)), cuticle_tilt=rng.uniform(-8, 8),
                 longitudinal_roughness=rng.uniform(0.15, 0.8), azimuthal_roughness=rng.uniform(0.1, 0.9))
        stored = params(**c)  # float32, as presets store them
        c = {name: np.asarray(getattr(stored, name), np.float64) / control.scale
             for name, control in research.ResearchParams.CONTROLS.items()}
        ti, tr, ph = rng.uniform(-1.4, 1.4), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi)
        with jax.enable_x64(True):
            ours = np.asarray(single(shader, in_float64(stored), geometry64(ti, tr, ph)))
        reference = reference_scattering(ti, tr, ph, float(c["ior"]), c["absorption"], float(c["cuticle_tilt"]) * DEG,
                                         float(c["longitudinal_roughness"]), float(c["azimuthal_roughness"]))
        np.testing.assert_allclose(ours, reference, rtol=1e-6, atol=1e-14)  # lobes._bessel_parts: 5e-7


# ---------------------------------------------------------------- energy: the white furnace


@pytest.mark.parametrize("values", [{}, {"longitudinal_roughness": 0.05, "azimuthal_roughness": 0.05},
                                    {"longitudinal_roughness": 1.0, "azimuthal_roughness": 1.0, "ior": 2.5, "cuticle_tilt": -8.0}])
def test_white_furnace_table(values):
    p = params(absorption=CLEAR, **values)
    energies, table = table_of(research.ResearchShader(), p)
    np.testing.assert_allclose(table.a_f + table.a_b, 1.0, atol=0.05)
    np.testing.assert_allclose(table.a_f + table.a_b, 1.0, atol=1e-5)  # in fact exact
    np.testing.assert_allclose(energies.absorbed, 0.0, atol=1e-7)


def brute_force_energies(shader, p, theta, n_theta=361, n_phi=721):
    """(total, front) = int S cos(theta_i) domega_i = int S cos^2(theta_i) dtheta_i dphi over all /
    over |phi| > pi/2, the view at inclination theta, float64 Simpson: the function's energy in
    its (Mitsuba's) normalisation, over the light's directions."""
    theta_i = np.linspace(-math.pi / 2, math.pi / 2, n_theta)
    phi = np.linspace(-math.pi, math.pi, n_phi)
    TI, PH = np.meshgrid(theta_i, phi, indexing="ij")
    with jax.enable_x64(True):
        s = np.asarray(single(shader, in_float64(p), geometry64(TI, theta, PH)))  # (3, theta_i, phi)
    weighted = s * np.cos(TI) ** 2
    total = integrate.simpson(integrate.simpson(weighted, x=phi, axis=2), x=theta_i, axis=1)
    front_phi = np.where(np.abs(phi) > math.pi / 2, 1.0, 0.0)
    front_phi[np.isclose(np.abs(phi), math.pi / 2)] = 0.5
    front = integrate.simpson(integrate.trapezoid(weighted * front_phi[None, None, :], x=phi, axis=2), x=theta_i, axis=1)
    return total, front


@pytest.mark.parametrize("theta_r", [-60.0, 0.0, 30.0, 84.0])
def test_brute_force_energy_of_single_scattering_is_one_without_absorption(theta_r):
    p = params(absorption=CLEAR)
    total, _ = brute_force_energies(research.ResearchShader(), p, theta_r * DEG)
    np.testing.assert_allclose(total, 1.0, atol=0.05)
    np.testing.assert_allclose(total, 1.0, atol=1e-3)


@pytest.mark.parametrize("k", [30, 45, 60])  # table nodes: theta = -30, 0, 30 degrees
def test_table_energies_are_those_of_the_single_scattering(k):
    """With absorption: a_f + a_b and a_f from the closed forms = the brute-force integrals of S
    over the light's directions for a view at the table's inclination."""
    p = params(cuticle_tilt=5.0)
    shader = research.ResearchShader()
    with jax.enable_x64(True):
        _, table = table_of(shader, in_float64(p))
    theta = float(ds.TABLE_THETA_I[k])
    total, front = brute_force_energies(shader, p, theta, n_phi=1441)
    np.testing.assert_allclose(total, table.a_f[k] + table.a_b[k], rtol=2e-3)
    np.testing.assert_allclose(front, table.a_f[k], rtol=5e-3)


# ---------------------------------------------------------------- symmetry and shape


def test_symmetric_in_phi():
    p = params(cuticle_tilt=4.0)
    ti, tr, ph = np.meshgrid(np.linspace(-1.4, 1.4, 5), np.linspace(-1.4, 1.4, 5), np.linspace(0.1, 3.1, 7))
    shader = research.ResearchShader()
    np.testing.assert_allclose(single(shader, p, geometry(ti, tr, ph)),
                               single(shader, p, geometry(ti, tr, -ph)), rtol=1e-5, atol=1e-9)


def test_a_camera_ray_shared_by_its_lights_shades_as_one_per_light():
    """theta_r at size 1 on the light axis (the renderer's layout: the crossing computed once a
    camera ray) gives the radiance, lobe by lobe and with Dual Scattering, of theta_r repeated
    for every light."""
    rng = np.random.default_rng(3)
    ti, ph = rng.uniform(-1.4, 1.4, (6, 5)), rng.uniform(-3.1, 3.1, (6, 5))
    tr = rng.uniform(-1.4, 1.4, (6, 1))
    lit = rng.uniform(0.0, 1.0, (6, 5, WIDTH_PARTS))
    shader, p = research.ResearchShader(), params(cuticle_tilt=3.0)
    shared = geometry(ti, tr, ph, hair_count=1.5, lit_across=lit)
    repeated = geometry(ti, np.repeat(tr, 5, axis=1), ph, hair_count=1.5, lit_across=lit)
    np.testing.assert_allclose(radiance(shader, p, shared), radiance(shader, p, repeated), rtol=1e-6, atol=1e-9)
    for name in research.LOBES:
        np.testing.assert_allclose(direct(shader, p, shared)[name], direct(shader, p, repeated)[name], rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------- lit across the fibre's width


def width_grid():
    return np.meshgrid(np.linspace(-1.2, 1.2, 4), np.linspace(-1.2, 1.2, 4), np.linspace(-3.0, 3.0, 7), indexing="ij")


def test_lit_evenly_the_direct_light_is_that_share_of_the_fibre_function():
    """Every part of the width lit alike (share c): the direct lobes are c S_p cos(theta_i); a
    visibility and its complement light together what the whole width lit does."""
    ti, tr, ph = width_grid()
    shader, p = research.ResearchShader(), params(cuticle_tilt=3.0)
    whole = direct(shader, p, geometry(ti, tr, ph))
    lobes = {name: np.moveaxis(np.asarray(f), -1, 0) * np.cos(ti) for name, f in components(p, geometry(ti, tr, ph)).items()}
    even = direct(shader, p, geometry(ti, tr, ph, lit_across=np.full(ti.shape + (WIDTH_PARTS,), 0.3)))
    edges = np.zeros(WIDTH_PARTS)
    edges[[0, -1]] = 1.0  # the two outermost parts lit
    mask = np.broadcast_to(edges, ti.shape + (WIDTH_PARTS,))
    part, rest = (direct(shader, p, geometry(ti, tr, ph, lit_across=m)) for m in (mask, 1.0 - mask))
    for name in research.LOBES:
        np.testing.assert_allclose(whole[name], lobes[name], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(even[name], 0.3 * lobes[name], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(part[name] + rest[name], lobes[name], rtol=1e-5, atol=1e-8)
    assert float(jnp.max(jnp.abs(part["r"] - rest["r"]))) > 0.1 * float(jnp.max(lobes["r"]))  # the parts differ


def test_mirroring_the_view_mirrors_the_width():
    """Mirroring the scene in the plane of the fibre and the camera negates phi and swaps the
    two sides of the width (h -> -h): the direct light is the same."""
    ti, tr, ph = width_grid()
    lit = np.random.default_rng(3).uniform(size=ti.shape + (WIDTH_PARTS,))
    shader, p = research.ResearchShader(), params()
    a = sum(direct(shader, p, geometry(ti, tr, ph, lit_across=lit)).values())
    b = sum(direct(shader, p, geometry(ti, tr, -ph, lit_across=lit[..., ::-1])).values())
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-9)


def test_the_primary_highlight_leaves_from_the_light_s_side_of_the_fibre():
    """A fibre along x seen from +z, lit from the +y side: the mirror reflection is where the
    normal halves the directions, on the fibre's +y half. The renderer's angles (render.geometry)
    and shadow-ray origins (render.shadow_rays.seen_surface) put that half at h < 0 for the
    shader: with only it lit, R keeps nearly all of its light; with the other, nearly none."""
    from afhfit.render.geometry import shading_geometry
    from afhfit.render.shadow_rays import seen_surface

    tangent, to_camera = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    a = 1.0  # the light 57 degrees toward +y from the camera's direction
    to_light = np.array([[0.0, np.sin(a), np.cos(a)]])
    assert seen_surface(np.zeros((1, 3)), tangent, np.array([2.0]), to_camera, -0.5)[0, 1] > 0  # h < 0: +y
    g = shading_geometry(tangent, to_camera, to_light, np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1, int))
    shader, p = research.ResearchShader(), params(azimuthal_roughness=0.2, cuticle_tilt=0.0)
    r = lambda lit: float(direct(shader, p, geometry(g.theta_i, g.theta_r, g.phi, lit_across=np.asarray(lit)[None, None]))["r"][1, 0, 0])  # noqa: E731
    half = WIDTH_PARTS // 2
    whole = r([1.0] * WIDTH_PARTS)
    assert r([1.0] * half + [0.0] * half) > 0.95 * whole
    assert r([0.0] * half + [1.0] * half) < 0.05 * whole


def test_flipping_the_fibre_flips_the_tilt():
    """Reversing the tangent negates both inclinations and the cuticle tilt: S is unchanged."""
    ti, tr, ph = np.meshgrid(np.linspace(-1.4, 1.4, 5), np.linspace(-1.4, 1.4, 5), np.linspace(-3.1, 3.1, 5))
    shader = research.ResearchShader()
    a = radiance(shader, params(cuticle_tilt=4.0), geometry(ti, tr, ph, 2.0))
    b = radiance(shader, params(cuticle_tilt=-4.0), geometry(-ti, -tr, ph, 2.0))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-9)


def test_reciprocal_on_the_mirror_cone_without_tilt():
    theta = jnp.linspace(-1.4, 1.4, 9)
    phi = jnp.linspace(-3.0, 3.0, 9)
    shader = research.ResearchShader()
    p = params(cuticle_tilt=0.0)
    np.testing.assert_allclose(single(shader, p, geometry(theta, -theta, phi)),
                               single(shader, p, geometry(-theta, theta, phi)), rtol=1e-5)


def test_lobes_peak_at_their_tilted_cones():
    """Low roughness: R, TT, TRT peak at theta_h = alpha, -alpha/2, -2 alpha (Mitsuba's sign), the
    residual at 0. Scanned over the light's inclination for a fixed view, where A_p stays put (it
    is the camera's), on the radiance S cos(theta_i) (Mitsuba's eval)."""
    alpha = 5.0
    p = params(cuticle_tilt=alpha, longitudinal_roughness=0.05)
    theta_r = 0.2
    theta_i = jnp.linspace(-1.0, 0.6, 16001)
    parts = components(p, geometry(theta_i, theta_r, 1.0))
    expected = {"r": alpha, "tt": -alpha / 2, "trt": -2 * alpha, "residual": 0.0}
    for name, part in parts.items():
        theta_h = (theta_r + float(theta_i[int(jnp.argmax(part[:, 0] * jnp.cos(theta_i)))])) / 2
        assert theta_h / DEG == pytest.approx(expected[name], abs=0.1), name
    np.testing.assert_allclose(research.lobe_shifts(jnp.float32(alpha * DEG)) / DEG, [5, -2.5, -10, 0], rtol=1e-6)


def test_r_lobe_is_colourless_and_absorption_darkens_the_others():
    g = geometry(jnp.array([0.3, -0.2]), jnp.array([-0.35, 0.1]), jnp.array([0.5, 2.9]))
    light, dark = params(absorption=[0.1, 0.1, 0.1]), params(absorption=[3.0, 3.0, 3.0])
    pl, pd = components(light, g), components(dark, g)
    np.testing.assert_array_equal(pl["r"], pd["r"])
    for name in ("tt", "trt", "residual"):
        assert np.all(np.asarray(pd[name]) < np.asarray(pl[name]))
    blond = np.asarray(components(params(), g)["tt"])
    assert np.all(blond[:, 0] > blond[:, 1]) and np.all(blond[:, 1] > blond[:, 2])


def test_each_control_changes_only_its_own_component():
    """Jacobian structure: absorption leaves R alone; tilt and azimuthal roughness the residual."""
    g = geometry(jnp.array([0.2, -0.4]), jnp.array([-0.1, 0.5]), jnp.array([0.6, 2.8]))
    p = params(cuticle_tilt=3.0)
    jac = jax.jit(jax.jacfwd(lambda q: research.scattering_components(q, g)))(p)
    untouched = {("r", "absorption"), ("residual", "cuticle_tilt"), ("residual", "azimuthal_roughness")}
    for lobe, grads in jac.items():
        for name in research.ResearchParams.CONTROLS:
            norm = float(jnp.max(jnp.abs(getattr(grads, name))))
            assert (norm == 0) == ((lobe, name) in untouched), (lobe, name)


def test_intensity_scales_everything_and_nothing_else():
    shader = research.ResearchShader()
    g = geometry(jnp.array([0.3, -0.2]), jnp.array([-0.35, 0.1]), jnp.array([0.5, 2.9]), jnp.array([4.0, 0.0]))
    np.testing.assert_allclose(radiance(shader, params(intensity=2.5), g), 2.5 * radiance(shader, params(), g), rtol=1e-6)
    _, t1 = table_of(shader, params(intensity=2.5))
    _, t2 = table_of(shader, params())
    np.testing.assert_array_equal(t1.a_f, t2.a_f)


# ---------------------------------------------------------------- multiple scattering


def test_forward_scattering_keeps_the_front_energy_when_spread():
    """int f_s^scatter cos(theta_r) dtheta_r = a_f / pi, whatever the forward spread sigma_f^2."""
    shader = research.ResearchShader()
    k = 55
    theta_i = float(ds.TABLE_THETA_I[k])
    with jax.enable_x64(True):
        p = in_float64(params())
        energies, table = table_of(shader, p)
    for sigma_f2 in (0.0, 0.01, 0.5, 50.0):
        with jax.enable_x64(True):
            spread = jnp.full(3, sigma_f2, jnp.float64)
            f = lambda tr: np.asarray(research.forward_scattering(p, energies.front[k], jnp.float64(theta_i), jnp.float64(tr), spread))
            value = [integrate.quad(lambda tr: float(f(tr)[c]) * math.cos(tr), -math.pi / 2, math.pi / 2, limit=200)[0]
                     for c in range(3)]
        np.testing.assert_allclose(value, np.asarray(table.a_f[k]) / math.pi, rtol=1e-6)


def test_multiple_scattering_vanishes_for_a_lit_point_only_locally():
    """n = 0: no forward scattering, only the local backscattering d_b f_back cos(theta_i)."""
    p = params()
    shader = research.ResearchShader()
    g = geometry(0.3, -0.1, 2.0, 0.0)
    energies, table = table_of(shader, p)
    at = ds.lookup(table, g.theta_i)
    A_b = ds.attenuation_behind(at, g.hairs_behind)
    f_back = ds.backscattering(jnp.asarray(0.3), jnp.asarray(-0.1), g.cos_half_phi, A_b, at.delta_b, at.sigma_b2)
    np.testing.assert_allclose(multiple(shader, p, g), ds.DENSITY_BACK * f_back * math.cos(0.3), rtol=1e-5)


def test_more_absorption_less_multiple_scattering():
    shader = research.ResearchShader()
    g = geometry(jnp.array([0.2, -0.3]), jnp.array([-0.4, 0.1]), jnp.array([0.3, 2.5]), jnp.array([5.0, 20.0]))
    light = np.asarray(multiple(shader, params(absorption=[0.1, 0.2, 0.4]), g))
    dark = np.asarray(multiple(shader, params(absorption=[1.0, 2.0, 4.0]), g))
    assert np.all(dark < light) and np.all(light[0] > light[2])  # (3, points)


# ---------------------------------------------------------------- extremes, precision, gradients

controls = st.fixed_dictionaries({
    "ior": st.floats(1.1, 3.0),
    "absorption": st.lists(st.floats(0, 10), min_size=3, max_size=3),
    "cuticle_tilt": st.floats(-10, 10),
    "longitudinal_roughness": st.floats(0.05, 1.0),
    "azimuthal_roughness": st.floats(0.05, 1.0),
    "intensity": st.floats(0, 100),
})
angles = st.floats(-89.9, 89.9).map(lambda d: d * DEG)


@eqx.filter_jit
def radiance_and_gradient(p, g):
    shader = research.ResearchShader()
    return jax.value_and_grad(lambda q: jnp.sum(shader.radiance(q, g)))(p)


@settings(max_examples=30, deadline=None)
@given(controls, angles, angles, st.floats(-math.pi, math.pi), st.floats(0, 1e4), st.floats(0, 1))
def test_values_and_gradients_finite_at_extremes(values, theta_i, theta_r, phi, n, inclination_per_turn2):
    p = params(**values)
    value, grads = radiance_and_gradient(p, geometry(theta_i, theta_r, phi, n, 0.5, inclination_per_turn2=inclination_per_turn2))
    assert np.isfinite(value) and value >= 0
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


@pytest.mark.parametrize("corner", [
    dict(absorption=CLEAR, longitudinal_roughness=0.05, azimuthal_roughness=0.05),
    dict(absorption=[10.0, 10.0, 10.0], longitudinal_roughness=1.0, azimuthal_roughness=1.0, ior=3.0),
    dict(absorption=CLEAR, cuticle_tilt=10.0, ior=1.1, longitudinal_roughness=0.05),
])
def test_corners_finite_on_a_grid(corner):
    a = jnp.array([-89.9, -45.0, 0.0, 30.0, 89.9]) * DEG
    ti, tr, ph, n = jnp.meshgrid(a, a, jnp.linspace(-math.pi, math.pi, 5), jnp.array([0.0, 0.5, 1.0, 1e4]), indexing="ij")
    value, grads = radiance_and_gradient(params(**corner), geometry(ti, tr, ph, n, 0.5))
    assert np.isfinite(value)
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


@settings(max_examples=20, deadline=None)
@given(controls, st.floats(-80, 80).map(lambda d: d * DEG), st.floats(-80, 80).map(lambda d: d * DEG),
       st.floats(-math.pi, math.pi), st.floats(0, 100))
def test_float32_agrees_with_float64(values, theta_i, theta_r, phi, n):
    p = params(**values)
    shader = research.ResearchShader()
    f32 = np.asarray(radiance(shader, p, geometry(theta_i, theta_r, phi, n, 0.5)))
    with jax.enable_x64(True):
        f64 = np.asarray(radiance(shader, in_float64(p), geometry64(theta_i, theta_r, phi, n, 0.5)))
    scale = max(float(np.max(f64)), 1e-30)
    np.testing.assert_allclose(f32, f64, rtol=1e-3, atol=1e-5 * scale)


def test_gradients_match_finite_differences():
    shader = research.ResearchShader()
    with jax.enable_x64(True):
        p = in_float64(params(cuticle_tilt=3.0, longitudinal_roughness=0.2, azimuthal_roughness=0.4))
        g = geometry64([0.2, -0.5, 0.8], [-0.3, 0.1, -0.6], [0.4, 2.9, 1.0], [0.0, 4.0, 12.0], 0.4)
        loss = jax.jit(lambda q: jnp.sum(shader.radiance(q, g) * jnp.array([1.0, 0.7, 0.3])[:, None]))
        grads = jax.jit(jax.grad(loss))(p)
        leaves, treedef = jax.tree_util.tree_flatten(p)
        for k, (leaf, grad) in enumerate(zip(leaves, jax.tree_util.tree_leaves(grads))):
            for j in range(leaf.size):
                step = 1e-6 * max(1.0, abs(float(leaf.ravel()[j])))
                bump = lambda s: jax.tree_util.tree_unflatten(
                    treedef, [x if i != k else x.ravel().at[j].add(s).reshape(x.shape) for i, x in enumerate(leaves)])
                fd = (loss(bump(step)) - loss(bump(-step))) / (2 * step)
                assert float(grad.ravel()[j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-10), (k, j)


# ---------------------------------------------------------------- configuration and presets


def test_for_params_and_registry():
    assert SHADERS["research"].shader_class is research.ResearchShader
    full = shader_for("research", params())
    assert full.single == frozenset(research.LOBES) and full.multiple == frozenset(research.LOBES)
    off = shader_for("research", params(intensity=0.0))
    assert off.single == frozenset() and off.multiple == frozenset()
    g = geometry(jnp.array([0.2, 0.3]), jnp.array([0.1, -0.2]), jnp.array([0.5, 3.0]), 2.0)
    np.testing.assert_array_equal(radiance(off, params(intensity=0.0), g), 0.0)
    assert shader_for("research", params(intensity=0.0), frozenset({"intensity"})).single == frozenset(research.LOBES)
    only_r = research.ResearchShader(single=frozenset({"r"}), multiple=frozenset())
    # scattering_components keeps the quadrature's (..., 3); the shader's single scattering is (3, ...)
    np.testing.assert_allclose(single(only_r, params(), g), np.moveaxis(np.asarray(components(params(), g)["r"]), -1, 0))


def test_presets_round_trip_and_errors():
    values = {"ior": 1.6, "absorption": [0.2, 0.4, 0.8], "cuticle_tilt": 3.0, "longitudinal_roughness": 0.25,
              "azimuthal_roughness": 0.5, "intensity": 2.0}
    p = research.params_from_values(values, "preset")
    assert float(p.cuticle_tilt) == pytest.approx(3.0 * DEG)
    back = research.values_from_params(p)
    for key, value in values.items():
        np.testing.assert_allclose(back[key], value, rtol=1e-6)
    defaults = research.values_from_params(params())
    assert defaults["ior"] == pytest.approx(1.55) and defaults["cuticle_tilt"] == pytest.approx(2.0)
    np.testing.assert_allclose(defaults["absorption"], research.sigma_a_from_pigments(0.3, 0.1), rtol=1e-6)
    with pytest.raises(InputError, match="unknown control 'eumelanin'"):
        research.params_from_values({"eumelanin": 0.3}, "preset")
    with pytest.raises(InputError, match="'longitudinal_roughness'"):
        research.params_from_values({"longitudinal_roughness": 0.0}, "preset")


@pytest.mark.parametrize("parts", [1, 2, 4, 8, 16])
def test_each_part_of_the_width_weighs_its_width(parts):
    """node_shares_of_parts: every Gauss-Legendre node's weight is shared out whole, each part of
    the width gets exactly its width (2 / parts), and a node shares only with the parts its own
    cell of [-1, 1] (cumulative weights) overlaps, which holds the node."""
    nodes, weights = np.polynomial.legendre.leggauss(research.H_NODES)
    shares = research.node_shares_of_parts(weights, parts)
    np.testing.assert_allclose(shares.sum(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(shares @ weights, np.full(parts, 2.0 / parts), atol=1e-12)
    cells = np.concatenate([[-1.0], -1.0 + np.cumsum(weights)])
    assert np.all((cells[:-1] < nodes) & (nodes < cells[1:]))
    part_of_node = np.minimum(((nodes + 1.0) * parts / 2.0).astype(int), parts - 1)
    assert np.all(shares[part_of_node, np.arange(len(nodes))] > 0)  # the node's own part has a share
    assert np.all((shares > 0).sum(axis=0) <= 2)  # cells are narrower than a part here
