"""The artist-friendly shader: the paper's properties, against independent float64 computations."""

import math

import equinox as eqx
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, special

from afhfit.shading import afc, geometry
from afhfit.shading import dual_scattering as ds
from afhfit.shading.lobes import COS2_THETA_D_FLOOR

DEG = math.pi / 180


def params(**values):
    return afc.params_from_values(values, "test")


def in_float64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


def ms_part(shader, p, g):
    return shader.multiple_scattering(p, g)


@eqx.filter_jit
def radiance_and_gradient(p, g):
    shader = afc.AFCShader()
    return jax.value_and_grad(lambda q: jnp.sum(shader.radiance(q, g)))(p)


# ---------------------------------------------------------------- single scattering


def test_r_lobe_peaks_at_r_shift_with_unit_height():
    """theta_h = r_shift is the peak of R, of height C_R I_R whatever the width (Fig. 3, bottom row)."""
    shader = afc.AFCShader(single=frozenset({"r"}), multiple=frozenset())
    theta_i = 0.3
    for width in (0.5, 5.0, 30.0):
        p = params(r_shift=-6.0, r_width=width, r_intensity=0.7, r_color=[1.0, 0.5, 0.25])
        offsets = np.array([-0.5, 0.0, 0.5]) * width * DEG
        theta_r = 2 * (-6.0 * DEG + offsets) - theta_i  # theta_h = r_shift + offset
        f = np.asarray(shader.single_scattering(p, geometry(theta_i, theta_r, 0.0)))
        f = f * np.cos(0.5 * (theta_r - theta_i)) ** 2  # undo eq. 12's 1/cos^2; f is (3, offsets)
        np.testing.assert_allclose(f[:, 1], [0.7, 0.35, 0.175], rtol=1e-6)
        np.testing.assert_allclose(f[:, [0, 2]], np.exp(-0.125) * f[:, [1, 1]], rtol=1e-5)


def test_azimuthal_terms_match_equations():
    p = params(tt_azimuthal_width=20.0, glint_intensity=2.0, glint_width=4.0, glint_angle_range=[30.0, 40.0])
    phi = jnp.linspace(-math.pi, math.pi, 9)
    np.testing.assert_allclose(afc.azimuthal_r(geometry(0.0, 0.0, phi)), np.cos(np.asarray(phi) / 2), atol=1e-6)
    tt = afc.azimuthal_tt(phi, p.single.tt_azimuthal_width)
    np.testing.assert_allclose(tt, np.exp(-0.5 * ((np.pi - np.abs(phi)) / (20 * DEG)) ** 2), rtol=1e-5, atol=1e-7)
    g_angle = afc.glint_angle(p.single.glint_angle_range, 0.5)
    assert float(g_angle) == pytest.approx(35 * DEG)
    peak = afc.azimuthal_glints(jnp.array([35 * DEG, -35 * DEG]), g_angle, 2.0, 4 * DEG)
    np.testing.assert_allclose(peak, [2.0, 2.0], rtol=1e-6)


def test_glint_angle_per_strand_within_range():
    from afhfit.groom.strands import strand_random

    u = strand_random(np.arange(10000))
    g = afc.glint_angle(jnp.array([30.0, 45.0]) * DEG, jnp.asarray(u))
    assert float(g.min()) >= 30 * DEG and float(g.max()) <= 45 * DEG
    assert np.std(np.asarray(g)) > 3 * DEG  # spread, not constant
    np.testing.assert_array_equal(u, strand_random(np.arange(10000)))  # deterministic


def test_each_control_changes_only_its_own_component():
    """Jacobian structure: d f'_X / d control is zero unless the control belongs to X."""
    p = params(glint_intensity=1.0, glint_width=20.0)
    g = geometry(jnp.array([0.2, -0.4]), jnp.array([-0.1, 0.5]), jnp.array([0.6, 2.8]), 0.0, jnp.array([0.3, 0.8]))
    jac = jax.jacfwd(lambda c: afc.single_scattering_components(c, g))(p.single)
    for lobe, grads in jac.items():
        for name in afc.LobeControls.CONTROLS:
            owner = "trt" if name.startswith("glint") else name.split("_")[0]
            norm = float(jnp.max(jnp.abs(getattr(grads, name))))
            if owner == lobe:
                assert norm > 0, (lobe, name)
            else:
                assert norm == 0, (lobe, name)


def test_adjusts_change_only_multiple_scattering_terms():
    shader = afc.AFCShader()
    g = geometry(jnp.array([0.3, -0.2]), jnp.array([0.1, 0.4]), jnp.array([0.5, 2.9]), jnp.array([3.0, 0.0]))
    base = params()
    for name, value in [("forward_intensity", 3.0), ("back_shift", 5.0), ("back_width", 4.0), ("back_color", [1, 0.5, 0.2])]:
        changed = params(**{name: value})
        np.testing.assert_array_equal(shader.single_scattering(changed, g), shader.single_scattering(base, g))
        assert not np.allclose(ms_part(shader, changed, g), ms_part(shader, base, g))


def test_grazing_angles_finite():
    p = params()
    angles = jnp.array([-89.9, -60.0, 0.0, 60.0, 89.9]) * DEG
    ti, tr, ph = jnp.meshgrid(angles, angles, jnp.linspace(-math.pi, math.pi, 5), indexing="ij")
    g = geometry(ti, tr, ph, 10.0)
    shader = afc.AFCShader()
    assert np.all(np.isfinite(shader.radiance(p, g)))
    # eq. 12's 1/cos^2 is bounded by the floor, not infinite
    f = shader.single_scattering(p, g)
    assert float(jnp.max(f)) <= (0.6 + 0.3 * 1.5 + 0.25) / COS2_THETA_D_FLOOR


# ---------------------------------------------------------------- normalisation integrals


def brute_force_longitudinal(theta_i, shift, width):
    """int g'(theta_h - shift) cos(theta_r) / cos^2(theta_d) dtheta_r by adaptive float64 quadrature."""

    def integrand(theta_r):
        theta_h, theta_d = 0.5 * (theta_i + theta_r), 0.5 * (theta_r - theta_i)
        m = math.exp(-0.5 * ((theta_h - shift) / width) ** 2)
        return m * math.cos(theta_r) / max(math.cos(theta_d) ** 2, COS2_THETA_D_FLOOR)

    peak = 2 * shift - theta_i
    points = [p for p in (peak - 3 * width, peak, peak + 3 * width) if -math.pi / 2 < p < math.pi / 2]
    value, _ = integrate.quad(integrand, -math.pi / 2, math.pi / 2, points=points or None, limit=400, epsabs=1e-13, epsrel=1e-11)
    return value


@pytest.mark.parametrize("width", [0.5, 2.0, 10.0, 60.0])
@pytest.mark.parametrize("shift", [-20.0, 0.0, 20.0])
def test_longitudinal_energy_matches_brute_force(width, shift):
    theta_i = np.array([-80.0, -35.0, 0.0, 12.0, 60.0, 86.0]) * DEG
    with jax.enable_x64(True):
        ours = np.asarray(afc.longitudinal_energy(jnp.asarray(theta_i), jnp.float64(shift * DEG), jnp.float64(width * DEG)))
    ours32 = np.asarray(afc.longitudinal_energy(jnp.asarray(theta_i, jnp.float32), jnp.float32(shift * DEG), jnp.float32(width * DEG)))
    reference = np.array([brute_force_longitudinal(t, shift * DEG, width * DEG) for t in theta_i])
    scale = np.max(np.abs(reference))
    np.testing.assert_allclose(ours, reference, rtol=1e-3, atol=1e-6 * scale)
    np.testing.assert_allclose(ours32, reference, rtol=1e-3, atol=1e-5 * scale)


@pytest.mark.parametrize("width", [0.5, 5.0, 60.0])
def test_azimuthal_masses_match_brute_force(width):
    p = params(tt_azimuthal_width=width, glint_width=width, glint_intensity=1.5, glint_angle_range=[30.0, 40.0])
    front, back = afc.azimuthal_masses(p.single, frozenset(afc.LOBES + ("glints",)))
    w, g = width * DEG, 35 * DEG
    n_tt = lambda x: math.exp(-0.5 * ((math.pi - abs(x)) / w) ** 2)
    n_trt = lambda x: math.cos(x / 2) + 1.5 * math.exp(-0.5 * ((g - abs(x)) / w) ** 2)
    quad = lambda f, a, b: integrate.quad(f, a, b, points=[x for x in (-math.pi, -g, g, math.pi) if a < x < b] or None, limit=400)[0]
    for k, n in enumerate([lambda x: math.cos(x / 2), n_tt, n_trt]):
        b = quad(n, -math.pi / 2, math.pi / 2)
        f = quad(n, -math.pi, -math.pi / 2) + quad(n, math.pi / 2, math.pi)
        assert float(back[k]) == pytest.approx(b, rel=1e-4, abs=1e-7)
        assert float(front[k]) == pytest.approx(f, rel=1e-4, abs=1e-7)


def test_white_normalised_function_conserves_energy():
    """With white colours f'_s^norm scatters all the light: a_f + a_b = 1 (the white furnace)."""
    white = [1.0, 1.0, 1.0]
    p = params(tt_color=white, trt_color=white, r_intensity=7.0, tt_intensity=100.0, trt_intensity=0.01)
    table, _ = afc.AFCShader().multiple_scattering_table(p)
    np.testing.assert_allclose(table.a_f + table.a_b, 1.0, rtol=1e-5)


# ---------------------------------------------------------------- multiple scattering


def independent_dual_scattering(p, theta_i, theta_r, phi, n):
    """Plain Dual Scattering (Zinke et al. 2008) on f'_s^norm, from scratch in float64 numpy with
    scipy quadrature: the choices of dual_scattering's docstring, none of its code."""
    c = p.single
    lobes = [
        (np.asarray(c.r_color), float(c.r_intensity), float(c.r_shift), float(c.r_width), lambda x: math.cos(x / 2)),
        (np.asarray(c.tt_color), float(c.tt_intensity), float(c.tt_shift), float(c.tt_width),
         lambda x: math.exp(-0.5 * ((math.pi - abs(x)) / float(c.tt_azimuthal_width)) ** 2)),
        (np.asarray(c.trt_color), float(c.trt_intensity), float(c.trt_shift), float(c.trt_width),
         lambda x: math.cos(x / 2) + float(c.glint_intensity) * math.exp(-0.5 * ((float(np.mean(c.glint_angle_range)) - abs(x)) / float(c.glint_width)) ** 2)),
    ]
    quad = lambda f, a, b: integrate.quad(f, a, b, limit=400, epsabs=1e-12)[0]
    glint = float(np.mean(c.glint_angle_range))
    peaks = [-math.pi + 1e-9, -glint, 0.0, glint, math.pi - 1e-9]
    front_e, back_e, reversal_e = [], [], []
    for color, intensity, shift, width, n_az in lobes:
        longi = brute_force_longitudinal(theta_i, shift, width)
        fm = quad(n_az, -math.pi, -math.pi / 2) + quad(n_az, math.pi / 2, math.pi)
        bm = quad(n_az, -math.pi / 2, math.pi / 2)
        # what turns diffuse light around: deflected by pi - |phi|, it goes back with probability 1 - |phi|/pi
        rm = integrate.quad(lambda x: n_az(x) * (1 - abs(x) / math.pi), -math.pi, math.pi, points=peaks, limit=400, epsabs=1e-12)[0]
        front_e.append(intensity * longi * fm)
        back_e.append(intensity * longi * bm)
        reversal_e.append(intensity * longi * rm)
    energy = sum(front_e) + sum(back_e)
    colors = np.array([lobe[0] for lobe in lobes])
    shifts = np.array([lobe[2] for lobe in lobes])
    variances = np.array([lobe[3] for lobe in lobes]) ** 2
    wf = np.array(front_e)[:, None] * colors / energy
    wb = np.array(back_e)[:, None] * colors / energy
    a_f, a_b = wf.sum(0), wb.sum(0)
    alpha_f, alpha_b = (wf * shifts[:, None]).sum(0) / a_f, (wb * shifts[:, None]).sum(0) / a_b
    beta_f2, beta_b2 = (wf * variances[:, None]).sum(0) / a_f, (wb * variances[:, None]).sum(0) / a_b
    d = 1 - a_f**2
    # A_b: collimated light entering between the fibres meets one (a_b back, a_f on), the
    # semi-infinite volume beneath returns the diffuse rest (R by the layer recursion
    # R = r + t^2 R / (1 - r R), iterated) through that layer, and the point's fibre passes it on
    # with its reflections between it and the volume
    r = (np.array(reversal_e)[:, None] * colors / energy).sum(0)
    t = a_f + a_b - r
    R = np.zeros(3)
    for _ in range(5000):
        R = r + t**2 * R / (1 - r * R)
    A_b = t * (a_b + a_f * R * t / (1 - r * R)) / (1 - r * R)
    delta_b = alpha_b * (1 - 2 * a_b**2 / d**2) + alpha_f * (2 * d**2 + 4 * a_f**2 * a_b**2) / d**3
    sigma_b = (1 + 1.0 * a_f**2) * (a_b * np.sqrt(2 * beta_f2 + beta_b2) + a_b**3 * np.sqrt(2 * beta_f2 + 3 * beta_b2)) / (a_b + a_b**3)

    theta_h, theta_d = 0.5 * (theta_i + theta_r), 0.5 * (theta_r - theta_i)
    inv_cos2 = 1 / max(math.cos(theta_d) ** 2, COS2_THETA_D_FLOOR)
    # a_f^k and k beta_f^2 averaged over Poisson counts k of mean n given k >= 1, summed term by
    # term; a part lit through a gap gets the forward-scattered light of the rays around, P(k >= 1) of it
    k = np.arange(1, 400)
    lam = max(n, 1e-6)
    poisson = np.exp(k * np.log(lam) - lam - special.gammaln(k + 1)) / -np.expm1(-lam)
    T_blocked, sigma_f2 = np.sum(poisson[:, None] * a_f[None] ** k[:, None], axis=0), np.sum(poisson * k) * beta_f2
    direct = min(max(0.0, 1.0 - n), 1.0)
    T_f = T_blocked * ((1 - direct) + direct * -np.expm1(-n))
    gauss = lambda x, v: np.exp(-0.5 * x**2 / v) / np.sqrt(2 * np.pi * v)

    def deon(a, b, v):  # d'Eon et al. 2011's lobe, exp(-sin a sin b / v) I0(x) / (2 v sinh(1/v)) in logs
        x = np.cos(a) * np.cos(b) / v
        return np.exp(-np.sin(a) * np.sin(b) / v + x - 1 / v + np.log(special.i0e(x) / (v * -np.expm1(-2 / v))))

    # f_back returns A_b: a lobe of unit energy over theta_r around theta_h = delta_b, toward the light in phi (1 + cos phi)
    # (f_back_direct on the lit share and f_back_scatter on the blocked one: one lobe, spread by sigma_f^2 there)
    f_back = A_b * deon(theta_i - 2 * delta_b, theta_r, 4 * (sigma_b**2 + (1 - direct) * sigma_f2)) * (1 + math.cos(phi)) / (2 * math.pi)
    wrapped = lambda x: (x + math.pi) % (2 * math.pi) - math.pi
    f_scatter = 0.0
    for color, intensity, shift, width, n_az in lobes:
        lo, hi = abs(phi) - math.pi / 2, abs(phi) + math.pi / 2
        peaks = [x for x in (0.0, glint, math.pi - 1e-9, math.pi + 1e-9, 2 * math.pi - glint) if lo < x < hi]  # thin lobes
        window = integrate.quad(lambda x: n_az(wrapped(x)), lo, hi, points=peaks, limit=400, epsabs=1e-12)[0]  # pi N^G
        m_g = np.sqrt(2 * np.pi * width**2) * gauss(theta_h - shift, width**2 + sigma_f2)  # g' (*) g(sigma_f^2)
        f_scatter = f_scatter + color * intensity * m_g * window / math.pi
    f_scatter = f_scatter * inv_cos2 / energy
    d_f = d_b = 1.0  # the density factors (dual_scattering.DENSITY_FRONT: measured)
    local = direct * d_b * f_back
    scattered = d_f * (T_f * f_scatter + d_b * (1.0 - direct) * T_blocked * f_back)
    return (local + scattered) * math.cos(theta_i)


RAZOR_THIN = dict(r_width=0.5, tt_width=0.5, trt_width=0.5, tt_azimuthal_width=0.5, glint_width=0.5, glint_intensity=1.0)


@pytest.mark.parametrize("lobes", [dict(glint_intensity=1.0, glint_width=10.0), RAZOR_THIN], ids=["default", "razor-thin"])
@pytest.mark.parametrize("n", [0.0, 0.5, 3.0, 40.0])
def test_default_adjusts_give_plain_dual_scattering(n, lobes):
    p = params(**lobes)
    shader = afc.AFCShader()
    cases = [(-30 * DEG, 20 * DEG, 0.4), (0.0, -10 * DEG, 3.0), (44 * DEG, -50 * DEG, 1.7)]  # theta_i on the table grid
    with jax.enable_x64(True):
        p64 = in_float64(p)
        for theta_i, theta_r, phi in cases:
            ours = np.asarray(ms_part(shader, p64, geometry(theta_i, theta_r, phi, n, 0.5)))
            reference = independent_dual_scattering(p64, theta_i, theta_r, phi, n)
            np.testing.assert_allclose(ours, reference, rtol=1e-3, atol=1e-9)


def test_table_interpolation_between_grid_nodes_is_close():
    p = params()
    shader = afc.AFCShader()
    with jax.enable_x64(True):
        p64 = in_float64(p)
        theta_i = 31 * DEG  # halfway between two nodes
        ours = np.asarray(ms_part(shader, p64, geometry(theta_i, -20 * DEG, 2.0, 2.0, 0.5)))
        reference = independent_dual_scattering(p64, theta_i, -20 * DEG, 2.0, 2.0)
    np.testing.assert_allclose(ours, reference, rtol=2e-2)


def test_multiple_scattering_colour_follows_single_scattering_colour():
    shader = afc.AFCShader()
    g = geometry(jnp.array([0.2, -0.3, 0.5]), jnp.array([-0.4, 0.1, -0.2]), jnp.array([0.3, 2.5, 3.0]), jnp.array([5.0, 10.0, 2.0]))
    blond = params(tt_color=[0.9, 0.7, 0.4], trt_color=[0.9, 0.7, 0.4])
    ms = np.asarray(ms_part(shader, blond, g))  # (3, points)
    assert np.all(ms[0] > ms[1]) and np.all(ms[1] > ms[2])  # red > green > blue, as the lobes
    bluish = params(tt_color=[0.4, 0.7, 0.9], trt_color=[0.4, 0.7, 0.9])
    ms_blue = np.asarray(ms_part(shader, bluish, g))
    np.testing.assert_allclose(ms_blue[::-1], ms, rtol=0.2)  # mirrored colours, mirrored result
    assert np.all(ms_blue[2] > ms_blue[0])
    grey = params(tt_color=[0.7, 0.7, 0.7], trt_color=[0.7, 0.7, 0.7], r_color=[0.7, 0.7, 0.7])
    ms_grey = np.asarray(ms_part(shader, grey, g))
    np.testing.assert_allclose(ms_grey[0], ms_grey[2], rtol=1e-6)  # not tinted by itself


@pytest.mark.parametrize("scale", [0.01, 10.0, 100.0])
def test_energy_producing_or_absorbing_intensities_leave_multiple_scattering_unchanged(scale):
    """Fig. 4: the normalised function does not blow up (x10, x100) nor vanish (x0.01)."""
    shader = afc.AFCShader()
    g = geometry(jnp.array([0.2, -0.3]), jnp.array([-0.4, 0.1]), jnp.array([0.3, 2.5]), jnp.array([5.0, 30.0]))
    base = params()
    scaled = params(**{f"{x}_intensity": scale * float(getattr(base.single, f"{x}_intensity")) for x in afc.LOBES})
    np.testing.assert_allclose(ms_part(shader, scaled, g), ms_part(shader, base, g), rtol=1e-4)
    assert float(jnp.min(ms_part(shader, base, g))) > 0


def test_unlinked_multiple_scattering_ignores_single_scattering_changes():
    shader = afc.AFCShader()
    g = geometry(jnp.array([0.2, -0.3]), jnp.array([-0.4, 0.1]), jnp.array([0.3, 2.5]), jnp.array([5.0, 1.0]))
    linked = params()
    values = afc.values_from_params(linked)
    unlinked_values = dict(values, multiple_scattering={k: v for k, v in values.items() if k in afc.LobeControls.CONTROLS})
    unlinked = params(**unlinked_values)
    changed = params(**dict(unlinked_values, tt_color=[0.2, 0.3, 0.9], r_intensity=3.0))
    np.testing.assert_array_equal(ms_part(shader, changed, g), ms_part(shader, unlinked, g))
    np.testing.assert_allclose(ms_part(shader, unlinked, g), ms_part(shader, linked, g), rtol=1e-6)
    relinked = params(**dict(values, tt_color=[0.2, 0.3, 0.9]))
    assert not np.allclose(ms_part(shader, relinked, g), ms_part(shader, linked, g))


def test_no_hairs_in_the_way_means_no_forward_scattering():
    """Where the grid counts no fibre around a lit point, no forward-scattered light reaches it;
    where it counts some, a part lit through a gap gets the light of the rays around
    (P(n >= 1) of the blocked parts'), but no backscattering of it; one found blocked where the
    grid counts next to nothing is behind one fibre."""
    shader = afc.AFCShader()
    table, _ = shader.multiple_scattering_table(params())
    at = ds.lookup(table, jnp.float32(0.3))
    np.testing.assert_array_equal(ds.path_to_light(0.0, 1.0, at.a_f, at.beta_f2).scattered, 0.0)
    blocked, lit = (ds.path_to_light(2.5, lit, at.a_f, at.beta_f2) for lit in (0.0, 1.0))
    np.testing.assert_allclose(lit.scattered, -np.expm1(-2.5) * blocked.scattered, rtol=1e-5)
    np.testing.assert_array_equal(lit.scattered_blocked, 0.0)
    np.testing.assert_allclose(ds.path_to_light(1e-7, 0.0, at.a_f, at.beta_f2).scattered, at.a_f, rtol=1e-5)


def test_absorption_free_limits_stay_finite():
    """A lossless, purely forward-scattering fibre (a_f -> 1) stresses every 1 - a_f^2 denominator."""
    white = [1.0, 1.0, 1.0]
    p = params(r_intensity=0.0, trt_intensity=0.0, tt_color=white, tt_azimuthal_width=0.5, tt_intensity=5.0)
    shader = afc.AFCShader()
    g = geometry(jnp.array([0.1, 1.2]), jnp.array([-0.1, 0.3]), jnp.array([3.1, 0.2]), jnp.array([1e4, 3.0]))
    value, grads = radiance_and_gradient(p, g)
    assert np.isfinite(value)
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


# ---------------------------------------------------------------- extremes, precision, gradients

controls = st.fixed_dictionaries({
    "r_width": st.floats(0.5, 60), "tt_width": st.floats(0.5, 60), "trt_width": st.floats(0.5, 60),
    "tt_azimuthal_width": st.floats(0.5, 60), "glint_width": st.floats(0.5, 60),
    "r_shift": st.floats(-20, 20), "tt_shift": st.floats(-20, 20), "trt_shift": st.floats(-20, 20),
    "r_intensity": st.floats(0, 100), "tt_intensity": st.floats(0, 100), "trt_intensity": st.floats(0, 100),
    "glint_intensity": st.floats(0, 100), "forward_intensity": st.floats(0, 100), "back_intensity": st.floats(0, 100),
    "tt_color": st.lists(st.floats(0, 1), min_size=3, max_size=3),
    "trt_color": st.lists(st.floats(0, 1), min_size=3, max_size=3),
    "back_width": st.floats(0, 20), "back_shift": st.floats(-20, 20),
})
angles = st.floats(-89.9, 89.9).map(lambda d: d * DEG)


@settings(max_examples=40, deadline=None)
@given(controls, angles, angles, st.floats(-math.pi, math.pi), st.floats(0, 1e4), st.floats(0, 1))
def test_values_and_gradients_finite_at_extremes(values, theta_i, theta_r, phi, n, inclination_per_turn2):
    p = params(**values)
    value, grads = radiance_and_gradient(p, geometry(theta_i, theta_r, phi, n, 0.5, inclination_per_turn2=inclination_per_turn2))
    assert np.isfinite(value) and value >= 0
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


@settings(max_examples=25, deadline=None)
@given(controls, st.floats(-80, 80).map(lambda d: d * DEG), st.floats(-80, 80).map(lambda d: d * DEG), st.floats(-math.pi, math.pi), st.floats(0, 100))
def test_float32_agrees_with_float64(values, theta_i, theta_r, phi, n):
    p = params(**values)
    shader = afc.AFCShader()
    f32 = np.asarray(shader.radiance(p, geometry(theta_i, theta_r, phi, n, 0.5)))
    with jax.enable_x64(True):
        f64 = np.asarray(shader.radiance(in_float64(p), geometry(*(jnp.float64(x) for x in (theta_i, theta_r, phi, n, 0.5)))))
    scale = max(float(np.max(f64)), 1e-30)
    np.testing.assert_allclose(f32, f64, rtol=2e-3, atol=1e-5 * scale)


def test_gradients_match_finite_differences():
    shader = afc.AFCShader()
    g = geometry(jnp.array([0.2, -0.5, 0.8]), jnp.array([-0.3, 0.1, -0.6]), jnp.array([0.4, 2.9, 1.0]), jnp.array([0.0, 4.0, 12.0]), 0.4)
    with jax.enable_x64(True):
        p = in_float64(params(glint_intensity=1.0, glint_width=8.0, back_width=3.0))
        g = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), g)
        loss = eqx.filter_jit(lambda q: jnp.sum(shader.radiance(q, g) * jnp.array([1.0, 0.7, 0.3])[:, None]))
        grads = eqx.filter_jit(jax.grad(loss))(p)
        leaves, treedef = jax.tree_util.tree_flatten(p)
        grad_leaves = jax.tree_util.tree_leaves(grads)
        for k, (leaf, grad) in enumerate(zip(leaves, grad_leaves)):
            for j in range(leaf.size):
                step = 1e-6 * max(1.0, abs(float(leaf.ravel()[j])))
                bump = lambda s: jax.tree_util.tree_unflatten(treedef, [x if i != k else x.ravel().at[j].add(s).reshape(x.shape) for i, x in enumerate(leaves)])
                fd = (loss(bump(step)) - loss(bump(-step))) / (2 * step)
                assert float(grad.ravel()[j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-9), (k, j)


@pytest.mark.parametrize("config", ["all", "no glints", "r only", "single only", "unlinked"])
def test_written_out_derivative_matches_autodiff(config):
    """AFCShader.radiance's custom JVP (pseudo_scattering_tangent) against autodiff of the same
    radiance without it, in both modes, float64, over lit, shadowed and deeply buried points."""
    rng = np.random.default_rng(3)
    count = 64
    values = dict(glint_intensity=1.5, glint_width=6.0, glint_angle_range=[25.0, 50.0], back_width=3.0, back_shift=2.0)
    if config == "unlinked":
        values["multiple_scattering"] = {"r_shift": -3.0, "tt_width": 6.0, "trt_color": [0.5, 0.4, 0.3]}
    shader = {
        "all": afc.AFCShader(),
        "no glints": afc.AFCShader(single=frozenset({"r", "tt", "trt"})),
        "r only": afc.AFCShader(single=frozenset({"r"}), multiple=frozenset({"r"})),
        "single only": afc.AFCShader(multiple=frozenset()),
        "unlinked": afc.AFCShader(),
    }[config]
    with jax.enable_x64(True):
        p = in_float64(params(**values))
        g = geometry(*(jnp.asarray(x) for x in (
            rng.uniform(-1.5, 1.5, count), rng.uniform(-1.5, 1.5, count), rng.uniform(-math.pi, math.pi, count),
            rng.choice([0.0, 0.3, 2.0, 50.0], count), rng.uniform(0, 1, count))))
        weights = jnp.asarray(rng.normal(size=(3, count)))
        written = lambda q: jnp.sum(weights * shader.radiance(q, g))
        autodiff = lambda q: jnp.sum(weights * ds.DualScatteringShader.radiance(shader, q, g))
        assert float(written(p)) == float(autodiff(p))
        for ours, reference in zip(jax.tree_util.tree_leaves(jax.grad(written)(p)), jax.tree_util.tree_leaves(jax.grad(autodiff)(p))):
            np.testing.assert_allclose(ours, reference, rtol=1e-10, atol=1e-12)
        tangent = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=np.shape(x))), p)
        ours, reference = jax.jvp(written, (p,), (tangent,))[1], jax.jvp(autodiff, (p,), (tangent,))[1]
        assert float(ours) == pytest.approx(float(reference), rel=1e-10)


def test_derivative_in_the_geometry_is_refused():
    shader = afc.AFCShader()
    with pytest.raises(NotImplementedError, match="geometry"):
        jax.grad(lambda theta: jnp.sum(shader.radiance(params(), geometry(theta, 0.1, 0.5))))(0.2)


# ---------------------------------------------------------------- static configuration


def count_equations(shader, p, g):
    """Equations of the traced radiance, counting those inside calls (the custom JVP's) too."""

    def count(jaxpr):
        return len(jaxpr.eqns) + sum(count(inner) for inner in jax.extend.core.subjaxprs(jaxpr))

    return count(jax.make_jaxpr(lambda q: shader.radiance(q, g))(p).jaxpr)


def test_components_fixed_off_leave_the_traced_graph():
    g = geometry(jnp.zeros(4), jnp.zeros(4), jnp.zeros(4), jnp.ones(4), jnp.zeros(4))
    full = params()
    no_glints = params(glint_intensity=0.0)
    no_tt = params(tt_intensity=0.0)
    no_ms = params(forward_intensity=0.0, back_intensity=0.0)
    sizes = {name: count_equations(afc.AFCShader.for_params(p), p, g) for name, p in
             [("full", full), ("no_glints", no_glints), ("no_tt", no_tt), ("no_ms", no_ms)]}
    assert afc.AFCShader.for_params(no_glints).single == frozenset({"r", "tt", "trt"})
    assert afc.AFCShader.for_params(no_ms).multiple == frozenset()
    assert sizes["no_glints"] < sizes["full"] and sizes["no_tt"] < sizes["full"]
    assert sizes["no_ms"] < sizes["full"] / 2
    # a control that is being fitted is never left out, even at zero
    assert "glints" in afc.AFCShader.for_params(no_glints, frozenset({"glint_intensity"})).single


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_tables_computed_apart_are_returned_bit_for_bit(dtype):
    """computed_apart (a product with the identity, at full precision) changes no bit of a table
    whose entries span 60 decades, and its derivative is the identity."""
    from afhfit.shading.base import computed_apart

    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(0)
        table = jnp.asarray(rng.uniform(-1, 1, (91, 3)) * 10.0 ** rng.integers(-30, 30, (91, 3)), dtype)
        np.testing.assert_array_equal(np.asarray(computed_apart(table)), np.asarray(table))
        cotangent = jnp.asarray(rng.normal(size=(91, 3)), dtype)
        _, pullback = jax.vjp(computed_apart, table)
        np.testing.assert_array_equal(np.asarray(pullback(cotangent)[0]), np.asarray(cotangent))
