"""Figures, drawn with matplotlib's Agg renderer (no display needed) and saved atomically.

:func:`plot_lobes` shows a preset's scattering the way the paper's Figs. 7-9 do: for the
artist-friendly shader, the longitudinal lobes M'_X(theta_h) and the azimuthal lobes N'_X(phi)
of R, TT and TRT (with its glints), the full pseudo scattering function f'_s, and the multiple
scattering; for the other shaders, their scattering function against theta_r and phi, and the
multiple scattering.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .errors import InputError
from .io.atomic import atomic_output
from .io.images import REC709_LUMINANCE
from .shading import afc, geometry, shader_for

LOBE_STYLE = {"r": ("R", "tab:blue"), "tt": ("TT", "tab:orange"), "trt": ("TRT", "tab:green")}

THETA_I_SAMPLES_DEG = (-40.0, 0.0, 40.0)
HAIR_COUNTS = (0, 1, 2, 4)


def luminance(rgb_channels_first) -> np.ndarray:
    """Rec. 709 luminance of a shader's channels-first RGB (3, ...): one curve for an RGB function."""
    return np.tensordot(REC709_LUMINANCE, np.asarray(rgb_channels_first), axes=1)


def plot_lobes(preset, path: str | Path) -> None:
    """Draw the preset's lobes (see the module docstring) to ``path``, by extension (.png, .pdf, .svg...)."""
    figure = afc_lobes_figure(preset) if preset.shader == "afc" else scattering_figure(preset)
    save_figure(figure, path)


def save_figure(figure: Figure, path: str | Path) -> None:
    """Save atomically, in the format of ``path``'s extension."""
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in figure.canvas.get_supported_filetypes():
        raise InputError(f"{path}: cannot write figures of type '{path.suffix}' (use .png, .pdf or .svg)")
    with atomic_output(path) as temporary:
        figure.savefig(temporary, format=kind, dpi=110)


# ---------------------------------------------------------------- figures


def afc_lobes_figure(preset) -> Figure:
    """Top: longitudinal lobes, f'_s against theta_r, multiple scattering; bottom: azimuthal lobes."""
    lobes = preset.params.single
    figure = Figure(figsize=(14.0, 9.0), layout="constrained")
    grid = figure.add_gridspec(2, 3)
    draw_longitudinal_lobes(figure.add_subplot(grid[0, 0]), lobes)
    draw_scattering_vs_theta_r(figure.add_subplot(grid[0, 1]), preset)
    draw_multiple_scattering(figure.add_subplot(grid[0, 2]), preset)
    phi = np.linspace(-math.pi, math.pi, 721)
    g_angle = float(afc.glint_angle(lobes.glint_angle_range, 0.5))
    azimuthal = azimuthal_lobes(lobes, phi, g_angle)
    low, high = np.degrees(np.asarray(lobes.glint_angle_range))
    titles = {
        "r": r"$N'_R = \cos(\phi/2)$",
        "tt": rf"$N'_{{TT}}$: Gaussian at $\pi$, $\gamma_{{TT}}$ = {math.degrees(float(lobes.tt_azimuthal_width)):.3g}°",
        "trt": rf"$N'_{{TRT}} = \cos(\phi/2)$ + glints at $\pm${math.degrees(g_angle):.3g}°"
        + f"\n(per strand {low:.3g}–{high:.3g}°, shaded; $I_g$ = {float(lobes.glint_intensity):.3g})",
    }
    for column, name in enumerate(afc.LOBES):
        axes = figure.add_subplot(grid[1, column], projection="polar")
        draw_azimuthal_lobe(axes, phi, azimuthal[name], LOBE_STYLE[name][1], titles[name])
        if name == "trt":
            mark_glint_range(axes, (low, high), float(azimuthal[name].max()))
    figure.suptitle(
        r"afc preset: lobes of the artist-friendly shader ($\phi$ = 0 back toward the light, $\pi$ through the fibre)",
        fontsize=13,
    )
    return figure


def azimuthal_lobes(lobes, phi, g_angle) -> dict[str, np.ndarray]:
    """{X: N'_X(phi)}: eqs. 6 and 7, and 8 + 9 for TRT with its glints at +-g_angle."""
    glints = afc.azimuthal_glints(phi, g_angle, lobes.glint_intensity, lobes.glint_width)
    geom = geometry(0.0, 0.0, phi)
    return {
        "r": np.asarray(afc.azimuthal_r(geom)),
        "tt": np.asarray(afc.azimuthal_tt(phi, lobes.tt_azimuthal_width)),
        "trt": np.asarray(afc.azimuthal_trt_minus_glints(geom) + glints),
    }


def scattering_figure(preset) -> Figure:
    """Any shader: its scattering function against theta_r and phi, and its multiple scattering."""
    figure = Figure(figsize=(15.0, 4.8), layout="constrained")
    draw_scattering_vs_theta_r(figure.add_subplot(1, 3, 1), preset)
    draw_scattering_vs_phi(figure.add_subplot(1, 3, 2, projection="polar"), preset)
    draw_multiple_scattering(figure.add_subplot(1, 3, 3), preset)
    figure.suptitle(rf"{preset.shader} preset: scattering ($\phi$ = 0 back toward the light, $\pi$ through the fibre)",
                    fontsize=13)
    return figure


# ---------------------------------------------------------------- panels


def draw_longitudinal_lobes(axes, lobes) -> None:
    """M'_X(theta_h) of R, TT, TRT in degrees, each shift marked, a dot of the lobe's colour at its peak."""
    shifts = np.degrees([float(getattr(lobes, f"{name}_shift")) for name in afc.LOBES])
    widths = np.degrees([float(getattr(lobes, f"{name}_width")) for name in afc.LOBES])
    span = (max(-90.0, float(np.min(shifts - 4 * widths))), min(90.0, float(np.max(shifts + 4 * widths))))
    theta_h = np.radians(np.linspace(*span, 1201))
    for name, shift, width in zip(afc.LOBES, shifts, widths):
        label, line_colour = LOBE_STYLE[name]
        values = np.asarray(afc.longitudinal(theta_h, math.radians(shift), math.radians(width)))
        intensity = float(getattr(lobes, f"{name}_intensity"))
        axes.plot(np.degrees(theta_h), values, color=line_colour, lw=2,
                  label=rf"{label}: $\alpha$ = {shift:.3g}°, $\beta$ = {width:.3g}°, $I$ = {intensity:.3g}")
        axes.axvline(shift, color=line_colour, ls=":", lw=1.2)
        axes.plot(shift, 1.0, "o", ms=11, mec="black", color=np.clip(np.asarray(getattr(lobes, f"{name}_color")), 0.0, 1.0))
    axes.set(title=r"Longitudinal lobes $M'_X(\theta_h)$" + "\n(unit height; dotted: shift; dot: lobe colour)",
             xlabel=r"$\theta_h$ (degrees)", ylabel=r"$M'_X$", xlim=span, ylim=(0, 1.5))
    axes.set_yticks(np.linspace(0.0, 1.0, 6))
    axes.grid(alpha=0.3)
    axes.legend(loc="upper center", fontsize=8)  # above the peaks, clear of the colour dots


def draw_azimuthal_lobe(axes, phi, values, colour, title) -> None:
    """One azimuthal lobe N'_X(phi) as a filled polar curve."""
    axes.plot(phi, values, color=colour, lw=2)
    axes.fill(phi, values, color=colour, alpha=0.15)
    set_azimuth_axis(axes)
    axes.set_title(title, fontsize=10, pad=14)
    axes.set_rlim(0, max(1.05, 1.05 * float(np.max(values))))


def set_azimuth_axis(axes) -> None:
    """phi = 0 (toward the light) at the top, labelled in (-180, 180] degrees."""
    axes.set_theta_zero_location("N")
    angles = np.arange(0, 360, 45)
    axes.set_thetagrids(angles, [f"{a if a <= 180 else a - 360}°" for a in angles])
    axes.tick_params(labelsize=8)


def mark_glint_range(axes, range_deg, radius) -> None:
    """Shade the per-strand glint angles [min, max] on both sides."""
    for sign in (1.0, -1.0):
        low, high = sorted(sign * np.radians(range_deg))
        axes.fill_between(np.linspace(low, high, 30), 0, radius, color="gold", alpha=0.35, lw=0)


def draw_scattering_vs_theta_r(axes, preset) -> None:
    """f_s (luminance) against theta_r for a few theta_i, at phi = 0 (solid) and phi = pi (dashed)."""
    shader = shader_for(preset.shader, preset.params)
    theta_r = np.radians(np.linspace(-90.0, 90.0, 721))
    theta_i = np.radians(THETA_I_SAMPLES_DEG)
    phis = np.array([0.0, math.pi])
    geom = geometry(theta_i[:, None, None], theta_r[None, None, :], phis[None, :, None], 0.0, 0.5)
    f = luminance(shader.single_scattering(preset.params, geom))  # one evaluation: (theta_i, phi, theta_r)
    colours = ("tab:purple", "tab:red", "tab:cyan")
    for k, (theta_i_deg, colour) in enumerate(zip(THETA_I_SAMPLES_DEG, colours)):
        for j, (phi_label, style) in enumerate((("0", "-"), (r"\pi", "--"))):
            axes.plot(np.degrees(theta_r), f[k, j], style, color=colour, lw=1.8,
                      label=rf"$\theta_i$ = {theta_i_deg:g}°, $\phi = {phi_label}$")
    axes.set(title=r"Single scattering $f_s$ (luminance)" + "\n" + r"solid: $\phi$ = 0 (R, TRT), dashed: $\phi = \pi$ (TT)",
             xlabel=r"$\theta_r$ (degrees)", ylabel=r"$f_s$", xlim=(-90, 90))
    axes.set_xticks(np.arange(-90, 91, 30))
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, ncol=2)


def draw_scattering_vs_phi(axes, preset) -> None:
    """f_s (luminance) against phi at theta_i = 0 for a few theta_r, as a polar plot."""
    shader = shader_for(preset.shader, preset.params)
    phi = np.linspace(-math.pi, math.pi, 721)
    theta_r_deg = (-10.0, 0.0, 10.0)
    geom = geometry(0.0, np.radians(theta_r_deg)[:, None], phi[None, :], 0.0, 0.5)
    f = luminance(shader.single_scattering(preset.params, geom))
    for row, theta, colour in zip(f, theta_r_deg, ("tab:purple", "tab:red", "tab:cyan")):
        axes.plot(phi, row, color=colour, lw=1.8, label=rf"$\theta_r$ = {theta:g}°")
    set_azimuth_axis(axes)
    axes.set_title(r"$f_s$ (luminance) against $\phi$, $\theta_i$ = 0", fontsize=10, pad=14)
    axes.legend(fontsize=8, loc="lower left", bbox_to_anchor=(-0.15, -0.12))


def draw_multiple_scattering(axes, preset) -> None:
    """Radiance per unit irradiance at theta_i = 0, phi = 0, through n hairs toward the light.

    n = 0 is a directly lit fibre (single scattering and backscattering); for n >= 1 all of it
    is multiple scattering.
    """
    shader = shader_for(preset.shader, preset.params)
    theta_r = np.radians(np.linspace(-89.0, 89.0, 357))
    counts = np.asarray(HAIR_COUNTS, dtype=np.float64)
    geom = geometry(0.0, theta_r[None, :], 0.0, counts[:, None], 0.5)
    radiance = luminance(shader.radiance(preset.params, geom))  # (count, theta_r)
    colours = ("black", "tab:blue", "tab:green", "tab:orange")
    for row, count, colour in zip(radiance, HAIR_COUNTS, colours):
        label = "n = 0 (lit directly)" if count == 0 else f"n = {count} hair{'s' if count > 1 else ''}"
        axes.semilogy(np.degrees(theta_r), np.maximum(row, 1e-12), color=colour, lw=1.8, label=label)
    axes.set(title="Multiple scattering: radiance behind n hairs\n" + r"($\theta_i$ = 0, $\phi$ = 0, luminance)",
             xlabel=r"$\theta_r$ (degrees)", ylabel="radiance / irradiance", xlim=(-90, 90))
    axes.set_xticks(np.arange(-90, 91, 30))
    top = 2.0 * float(np.max(radiance))
    axes.set_ylim(top * 1e-4, top)  # four decades: deeper inside, the hair is dark
    axes.grid(alpha=0.3, which="both")
    axes.legend(fontsize=8)
