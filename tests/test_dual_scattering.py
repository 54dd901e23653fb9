"""Dual Scattering's distribution functions return the energies their definitions give them."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special

from afhfit.io.presets import default_preset
from afhfit.shading import afc, research
from afhfit.shading import dual_scattering as ds
from afhfit.shading.base import geometry


@pytest.mark.parametrize("theta_i", [0.0, 0.7, -1.2, 1.5])
@pytest.mark.parametrize("delta_b, variance", [(0.0, 0.002), (0.15, 0.05), (-0.3, 0.6), (0.05, 25.0)])
def test_backscattering_returns_A_b(theta_i, delta_b, variance):
    """int f_back cos(theta_r) dtheta_r dphi = A_b, razor-thin to very spread: a longitudinal lobe of
    unit energy times the cardioid (1 + cos phi) / 2 pi, none of it straight through (phi = pi)."""
    with jax.enable_x64(True):
        f = lambda tr, cos_half_phi=1.0: float(ds.backscattering(jnp.float64(theta_i), jnp.float64(tr), jnp.float64(cos_half_phi), 0.37, delta_b, variance))
        peak = float(np.clip(2 * delta_b - theta_i, -math.pi / 2, math.pi / 2))
        longitudinal = integrate.quad(lambda tr: f(tr) * math.cos(tr), -math.pi / 2, math.pi / 2, points=[peak], limit=400)[0]
        azimuthal = integrate.quad(lambda phi: f(peak, math.cos(phi / 2)) / f(peak), -math.pi, math.pi)[0]
        assert f(peak, math.cos(math.pi / 2)) == pytest.approx(0.0, abs=1e-20)
    assert longitudinal * azimuthal == pytest.approx(0.37, rel=1e-6)


def test_backscattering_peaks_at_its_shift():
    with jax.enable_x64(True):
        theta_r = jnp.linspace(-1.5, 1.5, 30001)
        f = ds.backscattering(jnp.float64(0.4), theta_r, 1.0, 1.0, 0.1, 0.003)
        theta_h = 0.5 * (0.4 + theta_r[int(jnp.argmax(f))])
    assert float(theta_h) == pytest.approx(0.1, abs=2e-3)


@pytest.mark.parametrize("widths", [{}, dict(tt_azimuthal_width=0.5, glint_width=0.5, glint_intensity=2.0)],
                         ids=["default", "razor-thin"])
def test_afc_azimuthal_window_spreads_the_lobes_without_changing_their_energy(widths):
    """N^G(phi) = window mass / pi: at phi = 0 and pi the back and front masses, and over the whole
    circle the lobe's total mass (Zinke et al.'s constant front average gives twice the front)."""
    values = {k: v for k, v in default_preset("afc").values.items() if not isinstance(v, dict)}
    c = afc.params_from_values({**values, **widths}, "test").single
    lobes = frozenset(afc.LOBES + ("glints",))
    front, back = afc.azimuthal_masses(c, lobes)
    with jax.enable_x64(True):
        ends = afc.azimuthal_window_masses(c, lobes, jnp.asarray([0.0, math.pi]), jnp.asarray([1.0, 0.0]))
        np.testing.assert_allclose(ends[:, 0], back, rtol=1e-6, atol=1e-8)  # float32 erf tails
        np.testing.assert_allclose(ends[:, 1], front, rtol=1e-6, atol=1e-8)
        for k in range(3):
            window = lambda phi: float(afc.azimuthal_window_masses(c, lobes, jnp.float64(abs(phi)), jnp.float64(math.cos(phi / 2)))[k]) / math.pi
            total = integrate.quad(window, -math.pi, math.pi, points=[-1.6, -0.9, 0.0, 0.9, 1.6], limit=400)[0]
            assert total == pytest.approx(float(front[k] + back[k]), rel=1e-5)


def test_research_window_energies_conserve_and_meet_the_halves():
    p = research.params_from_values({}, "test")
    with jax.enable_x64(True):
        energies = research.lobe_energies(research.ResearchParams(*(jnp.asarray(x, jnp.float64) for x in jax.tree.leaves(p))))
    window = np.asarray(energies.window)  # (T, W, P, 3)
    np.testing.assert_allclose(window[:, 0], energies.back, atol=1e-12)
    np.testing.assert_allclose(window[:, -1], energies.front, atol=1e-12)
    phi = np.asarray(ds.WINDOW_CENTRES)
    total = 2 * np.trapezoid(window, phi, axis=1) / math.pi  # over the circle, both signs of phi
    np.testing.assert_allclose(total, np.asarray(energies.front + energies.back), rtol=5e-3)


@pytest.mark.parametrize("s", [0.002, 0.05, 0.3, 2.0, 50.0])
def test_research_reversal_mass_is_the_diffuse_turning_around_share(s):
    """azimuthal_reversal_mass = int N_p (1 - |phi|/pi) dphi (closed form) against quadrature,
    razor-thin to flat, for exit azimuths anywhere on the circle and beyond it."""
    with jax.enable_x64(True):
        for exit_phi in (-7.0, -3.0, -1.0, 0.0, 0.4, 2.5, math.pi, 5.0, 9.0):
            density = lambda phi: float(research.azimuthal(jnp.float64(phi), exit_phi, s))
            centre = (exit_phi + math.pi) % (2 * math.pi) - math.pi
            points = [x for x in (centre, -centre) if -math.pi < x < math.pi] or None
            expected = integrate.quad(lambda phi: density(phi) * (1 - abs(phi) / math.pi), -math.pi, math.pi,
                                      points=points, limit=400, epsabs=1e-12)[0]
            ours = float(research.azimuthal_reversal_mass(jnp.float64(exit_phi), s))
            assert ours == pytest.approx(expected, abs=1e-7)


def afc_lobes_of_width(width):
    """The AFC default lobes with TT and glints ``width`` degrees wide (glints twice as bright):
    (controls, glint angle, N'_X as functions of phi for R, TT and TRT with glints)."""
    values = {k: v for k, v in default_preset("afc").values.items() if not isinstance(v, dict)}
    c = afc.params_from_values({**values, "tt_azimuthal_width": width, "glint_width": width, "glint_intensity": 2.0}, "test").single
    g, w = float(afc.glint_angle(c.glint_angle_range, 0.5)), math.radians(width)
    gauss = lambda x: math.exp(-0.5 * (x / w) ** 2)
    lobes = [lambda phi: math.cos(phi / 2), lambda phi: gauss(math.pi - abs(phi)),
             lambda phi: math.cos(phi / 2) + 2.0 * gauss(g - abs(phi))]
    return c, g, lobes


@pytest.mark.parametrize("width", [0.5, 20.0, 80.0])
def test_afc_reversal_masses_are_the_diffuse_turning_around_share(width):
    c, g, lobes = afc_lobes_of_width(width)
    with jax.enable_x64(True):
        ours = np.asarray(afc.azimuthal_reversal_masses(c, frozenset(afc.LOBES + ("glints",))))
    for k, lobe in enumerate(lobes):
        expected = integrate.quad(lambda phi: lobe(phi) * (1 - abs(phi) / math.pi), -math.pi, math.pi,
                                  points=[-g, 0.0, g], limit=400, epsabs=1e-12)[0]
        assert ours[k] == pytest.approx(expected, rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("width", [0.5, 20.0, 80.0])
def test_afc_front_spreads_are_the_front_halfs_second_moment(width):
    """azimuthal_front_spreads = int_{|phi| > pi/2} N'_X (pi - |phi|)^2 dphi (closed form) against
    quadrature, razor-thin to flat lobes, glints included."""
    c, g, lobes = afc_lobes_of_width(width)
    with jax.enable_x64(True):
        ours = np.asarray(afc.azimuthal_front_spreads(c, frozenset(afc.LOBES + ("glints",))))
    for k, lobe in enumerate(lobes):  # both halves of the front: twice the integral over phi in [pi/2, pi]
        expected = 2 * integrate.quad(lambda phi: lobe(phi) * (math.pi - phi) ** 2, math.pi / 2, math.pi,
                                      points=[g] if math.pi / 2 < g < math.pi else None, limit=400, epsabs=1e-12)[0]
        assert ours[k] == pytest.approx(expected, rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("s", [0.002, 0.05, 0.3, 2.0, 50.0])
def test_research_front_spread_is_the_front_halfs_second_moment(s):
    """azimuthal_front_spread = int_{|phi| > pi/2} N_p (pi - |phi|)^2 dphi against quadrature,
    razor-thin to flat, for exit azimuths anywhere on the circle and beyond it."""
    with jax.enable_x64(True):
        for exit_phi in (-7.0, -3.0, -1.0, 0.0, 0.4, 1.6, 2.5, math.pi, 5.0, 9.0):
            density = lambda phi: float(research.azimuthal(jnp.float64(phi), exit_phi, s))
            centre = (exit_phi + math.pi) % (2 * math.pi) - math.pi
            expected = sum(integrate.quad(lambda phi: density(phi) * (math.pi - abs(phi)) ** 2, a, b,
                                          points=[x for x in (centre,) if a < x < b] or None, limit=400, epsabs=1e-12)[0]
                           for a, b in ((-math.pi, -math.pi / 2), (math.pi / 2, math.pi)))
            ours = float(research.azimuthal_front_spread(jnp.float64(exit_phi), s))
            assert ours == pytest.approx(expected, abs=2e-5)


@pytest.mark.parametrize("azimuthal_roughness", [0.1, 0.3, 0.8])
def test_research_forward_azimuthal_variance_is_the_fibre_functions(azimuthal_roughness):
    """The table's azimuthal_f2 (the front spread over a_f) against the variance about phi = pi of
    the research S, integrated over theta_r, over the front half: the spread of the light a fibre
    scatters forward, within 5% (the table's energies take A_p at the light's inclination, S at
    the camera's: lobe_energies)."""
    p = research.params_from_values({"azimuthal_roughness": azimuthal_roughness}, "test")
    table = ds.dual_scattering_table(research.lobe_energies(p))
    phi = np.linspace(math.pi / 2, math.pi, 721)
    x, w = np.polynomial.legendre.leggauss(96)
    theta_r = 0.5 * math.pi * x
    for theta_i in (0.0, 0.5, 1.0):
        T, P = np.meshgrid(theta_r, phi, indexing="ij")
        points = geometry(np.full(T.size, theta_i, np.float32), T.ravel().astype(np.float32), P.ravel().astype(np.float32))
        s = np.asarray(research.ResearchShader.for_params(p).single_scattering(p, points))
        s = s.reshape(3, *T.shape) * (np.cos(T) * w[:, None])[None]
        azimuthal = s.sum(axis=1)  # (3, phi)
        expected = np.trapezoid(azimuthal * (math.pi - phi) ** 2, phi, axis=-1) / np.trapezoid(azimuthal, phi, axis=-1)
        k = int(np.argmin(np.abs(np.asarray(ds.TABLE_THETA_I) - theta_i)))
        np.testing.assert_allclose(np.asarray(table.azimuthal_f2)[k], expected, rtol=0.05)


def test_turned_variance_is_that_of_theta_h_under_random_turns_about_the_fibre_in_the_way():
    """Light crossing the point's fibre t and a fibre b at psi to it squarely (along t x b) turned
    about b by random angles of the table's azimuthal variance (scaled small, where the variance
    is linear in the turn's): the variance of theta_h = (theta_i + theta_r) / 2 that the turns give
    is turned_variance(sin^2 psi), and nothing where the fibres are parallel; it is added once to
    the n beta_f^2 of the counts and leaves the light's amount as it is."""
    table = ds.dual_scattering_table(research.lobe_energies(research.params_from_values({}, "test")))
    at = ds.lookup(table, jnp.asarray([0.0, 0.0]))
    sigma2 = float(np.asarray(at.azimuthal_f2)[1, 0])
    assert 0.1 < sigma2 < (math.pi / 2) ** 2
    scale = 1e-3  # turns of standard deviation scale * sigma_phi
    turns = np.random.default_rng(0).normal(0.0, scale * math.sqrt(sigma2), 200_000)
    t = np.array([1.0, 0.0, 0.0])
    for psi in (0.0, 0.4, 1.1, math.pi / 2):
        b = np.array([math.cos(psi), math.sin(psi), 0.0])
        w = np.array([0.0, 0.0, 1.0])  # across both fibres
        rotated = w[None] * np.cos(turns)[:, None] + np.cross(b, w)[None] * np.sin(turns)[:, None]  # Rodrigues, w . b = 0
        theta_i = np.arcsin(rotated @ t)
        expected = float(np.asarray(ds.turned_variance(at, jnp.asarray([math.sin(psi) ** 2] * 2)))[1, 0]) * scale**2
        np.testing.assert_allclose(np.var(theta_i / 2.0), expected, rtol=0.02, atol=1e-14)
    sin2 = jnp.asarray([0.25, 1.0])
    count = jnp.asarray([3.0, 40.0])
    plain = ds.path_to_light(count, 0.0, at.a_f, at.beta_f2)
    turned = ds.path_to_light(count, 0.0, at.a_f, at.beta_f2, ds.turned_variance(at, sin2))
    np.testing.assert_allclose(turned.variance - plain.variance, ds.turned_variance(at, sin2), rtol=1e-5)
    np.testing.assert_array_equal(turned.scattered, plain.scattered)


def test_semi_infinite_reflectance_is_the_layer_recursion_and_its_limits():
    """R against R = r + t^2 R / (1 - r R) iterated; lossless it returns everything, with no
    turning around nothing, and its gradients stay finite at zero absorption."""
    with jax.enable_x64(True):
        for r, t in [(0.1, 0.6), (0.3, 0.5), (0.02, 0.9), (0.5, 0.1)]:
            R = 0.0
            for _ in range(20000):
                R = r + t * t * R / (1 - r * R)
            ours = float(ds.semi_infinite_reflectance(jnp.float64(r), jnp.float64(t), jnp.float64(1 - r - t)))
            assert ours == pytest.approx(R, rel=1e-9)
        assert float(ds.semi_infinite_reflectance(jnp.float64(0.2), jnp.float64(0.8), jnp.float64(0.0))) == pytest.approx(1.0, abs=3e-3)
        assert float(ds.semi_infinite_reflectance(jnp.float64(0.0), jnp.float64(1.0), jnp.float64(0.0))) == 0.0
    for absorbed in (0.0, 1e-9):
        for behind in (0.0, 0.5, 3.0, 1e4):
            # a fibre passing 1 - r - absorbed on, turning r around (all of it in its front half)
            grads = jax.grad(lambda r, a, m: ds.backscattering_attenuation(1.0 - a, 0.0, r, a, m), argnums=(0, 1, 2))(
                jnp.float32(0.1), jnp.float32(absorbed), jnp.float32(behind))
            assert all(np.isfinite(np.asarray(g)) for g in grads)


@pytest.mark.parametrize("r, t", [(0.1, 0.6), (0.3, 0.5), (0.02, 0.9), (0.5, 0.1), (0.2, 0.8 - 1e-6)])
def test_a_stack_of_m_fibres_is_the_layer_recursion_m_times(r, t):
    """R_m in closed form against R_{k+1} = r + t^2 R_k / (1 - r R_k) from R_0 = 0, in float64 and
    float32; 0 for no fibre, the semi-infinite R for many, m r / (1 + (m - 1) r) lossless."""
    absorbed = 1.0 - r - t
    with jax.enable_x64(True):
        R = 0.0
        for m in range(0, 41):
            ours = float(ds.stack_reflectance(jnp.float64(r), jnp.float64(t), jnp.float64(absorbed), jnp.float64(m)))
            assert ours == pytest.approx(R, rel=1e-9 if absorbed > 1e-5 else 1e-4, abs=1e-15)
            R = r + t * t * R / (1 - r * R)
        deep = float(ds.stack_reflectance(jnp.float64(r), jnp.float64(t), jnp.float64(absorbed), jnp.float64(1e4)))
        assert deep == pytest.approx(float(ds.semi_infinite_reflectance(jnp.float64(r), jnp.float64(t), jnp.float64(absorbed))), rel=1e-6)
    f32 = [float(ds.stack_reflectance(jnp.float32(r), jnp.float32(t), jnp.float32(absorbed), jnp.float32(m))) for m in (0.5, 2.0, 7.0)]
    f64 = [float(ds.stack_reflectance(jnp.float64(r), jnp.float64(t), jnp.float64(absorbed), jnp.float64(m))) for m in (0.5, 2.0, 7.0)]
    np.testing.assert_allclose(f32, f64, rtol=1e-4)


def test_a_lossless_stack_returns_m_r_over_1_plus_m_minus_1_r():
    r = 0.2
    for m in (1.0, 2.0, 5.0, 30.0):
        ours = float(ds.stack_reflectance(jnp.float32(r), jnp.float32(1 - r), jnp.float32(0.0), jnp.float32(m)))
        assert ours == pytest.approx(m * r / (1 + (m - 1) * r), rel=2e-3)  # the absorption floor's share


def test_backscattering_attenuation_grows_with_the_volume_behind_from_none_to_the_deep_one():
    a_f, a_b, r, absorbed = 0.55, 0.15, 0.2, 0.3
    values = [float(ds.backscattering_attenuation(a_f, a_b, r, absorbed, m)) for m in (0.0, 0.5, 1.0, 2.0, 5.0, 20.0, 1e4)]
    assert values[0] == 0.0
    # one fibre: its a_b, through the point's t, with the reflections between the two
    assert values[2] == pytest.approx((a_f + a_b - r) * a_b / (1 - r * r), rel=1e-6)
    assert all(b > a for a, b in zip(values, values[1:-1])) and values[-1] >= values[-2]
    t = a_f + a_b - r
    R = float(ds.semi_infinite_reflectance(r, t, absorbed))
    assert values[-1] == pytest.approx(t * (a_b + a_f * R * t / (1 - r * R)) / (1 - r * R), rel=1e-5)


def test_attenuation_behind_from_the_table_is_the_backscattering_attenuation():
    """A_b from the per-inclination BackscatteringVolume (two expm1 per point) equals the formula
    it was rearranged from, for every count of fibres behind, lossless and opaque fibres too."""
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        absorbed = np.array([1e-7, 1e-3, 0.05, 0.3, 0.7, 0.999])
        a_b = rng.uniform(0, 1, 6) * (1 - absorbed)
        a_f = 1 - absorbed - a_b
        reversal = rng.uniform(0, 1, 6) * (a_f + a_b)
        volume = ds.backscattering_volume(a_f, a_b, reversal, absorbed)
        at = ds.DualScatteringTable(a_f, a_b, a_f, a_f, a_f, a_f, volume)  # only a_b and the volume are read
        for m in (0.0, 0.01, 0.5, 1.0, 1.001, 2.5, 40.0, 1e5):
            ours = np.asarray(ds.attenuation_behind(at, jnp.float64(m)))
            np.testing.assert_allclose(ours, np.asarray(ds.backscattering_attenuation(a_f, a_b, reversal, absorbed, m)),
                                       rtol=1e-9, atol=1e-15)
    for m in (0.0, 0.5, 3.0, 1e4):  # float32, lossless: finite values and slopes
        slope = jax.grad(lambda r, m: ds.attenuation_behind(ds.lookup(table_for(r), 0.3), m)[0], argnums=(0, 1))(
            jnp.float32(0.1), jnp.float32(m))
        assert all(np.isfinite(np.asarray(g)) for g in slope)


def table_for(reversal):
    """A table of a lossless fibre that turns ``reversal`` of diffuse light around (all channels)."""
    ones = jnp.ones((ds.TABLE_SIZE, 3))
    a_f, a_b, absorbed = 0.8 * ones, 0.2 * ones, 0.0 * ones
    return ds.DualScatteringTable(a_f, a_b, ones, ones, ones, ones, ds.backscattering_volume(a_f, a_b, reversal * ones, absorbed))


@pytest.mark.parametrize("a_f", [0.0, 0.3, 0.9, 1.0])
def test_forward_scattered_light_averages_a_f_to_the_n_over_poisson_counts(a_f):
    """T_f at a blocked point is E[a_f^n | n >= 1] for Poisson n about the grid's mean count:
    a_f for a count near 0 (one fibre in the way), at least a_f^E[n | n >= 1] (convexity), 1 for a lossless
    forward-scattering fibre, and finite in value and slope in float32 from no fibres to thousands."""
    blocked = lambda lam, a: ds.path_to_light(lam, 0.0, a, 0.01).scattered  # noqa: E731
    for lam in (0.0, 1e-3, 0.7, 4.0, 40.0, 5000.0):
        value = float(blocked(jnp.float32(lam), jnp.float32(a_f)))
        slope = float(jax.grad(lambda a: blocked(jnp.float32(lam), a))(jnp.float32(a_f)))
        assert np.isfinite(value) and np.isfinite(slope)
        k = np.arange(1, 20000)
        with np.errstate(divide="ignore"):
            poisson = np.exp(k * np.log(max(lam, 1e-6)) - max(lam, 1e-6) - special.gammaln(k + 1)) / -np.expm1(-max(lam, 1e-6))
            expected = np.sum(poisson * np.float64(a_f) ** k)
        np.testing.assert_allclose(value, expected, rtol=2e-4, atol=1e-30)
        mean_blocked = max(lam, 1e-6) / -np.expm1(-max(lam, 1e-6))  # E[n | n >= 1]
        assert value >= a_f**mean_blocked * (1 - 1e-4) or expected < 1e-30  # Jensen: a_f^n is convex in n
    assert float(blocked(jnp.float32(5000.0), jnp.float32(1.0))) == pytest.approx(1.0)
