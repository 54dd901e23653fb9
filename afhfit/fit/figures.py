"""The fit's figures, drawn with matplotlib's Agg renderer and saved atomically.

- :func:`comparison_figure`: for every light, reference | fit | difference, train and heldout
  labelled; images in the display space of report.py (the reference's exposure, sRGB), the
  difference as render minus reference in luminance, relative to the reference's display white.
  For photographs: photo | fit as photographed | difference, in the file's own terms, clipped
  pixels marked.
- :func:`convergence_figure`: loss, heldout relative RMSE and heldout appearance error against
  solver seconds, one line per solver.
- :func:`study_figure`: per-light relative RMSE (4x4) of each shader, train and heldout apart, with
  each shader's fit time (the paper's Fig. 16 compares shaders on the same lights).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..io.atomic import atomic_output
from .report import display, display_exposure
from ..io.images import REC709_LUMINANCE
from .solve import SOLVER_TITLES

SOLVER_COLOURS = {"lm": "tab:blue", "gn": "tab:orange", "dogleg": "tab:green", "bfgs": "tab:red", "adam": "tab:purple"}
PANEL_INCHES = 2.2


def save_figure(figure: Figure, path: str | Path) -> None:
    with atomic_output(path) as temporary:
        figure.savefig(temporary, dpi=110)


CLIPPED_COLOUR = (1.0, 0.0, 1.0, 1.0)  # magenta: pixels the camera clipped (fitted as lower bounds, not scored)


def comparison_figure(rows: list[dict]) -> Figure:
    """``rows``: {"name", "split", "reference" (H, W, 3), "render" (H, W, 3), "mask" (H, W)} per
    light, and optionally "clipped" (H, W) and "exposure": a photograph's rows carry exposure 1
    and show the photo and the fit in the file's own terms (the fit photographed as the
    reference was, clipped at full scale by the encoding), the clipped pixels in magenta."""
    figure = Figure(figsize=(3 * PANEL_INCHES, PANEL_INCHES * len(rows) + 0.3), layout="constrained")
    axes = figure.subplots(len(rows), 3, squeeze=False)
    for k, row in enumerate(rows):
        photo = row.get("exposure") is not None
        exposure = row["exposure"] if photo else display_exposure(row["reference"], row["mask"])
        difference = (np.asarray(row["render"]) - np.asarray(row["reference"])) @ REC709_LUMINANCE * exposure
        panels = (
            (display(row["reference"], exposure), f"{row['name']} ({row['split']}): {'photo' if photo else 'reference'}", {}),
            (display(row["render"], exposure), "fit" + (" (as photographed)" if photo else ""), {}),
            (difference, "fit - " + ("photo" if photo else "reference"), {"cmap": "coolwarm", "vmin": -0.25, "vmax": 0.25}),
        )
        for column, (axis, (image, title, style)) in enumerate(zip(axes[k], panels)):
            shown = axis.imshow(image, interpolation="nearest", **style)
            if column != 1 and row.get("clipped") is not None and np.any(row["clipped"]):
                overlay = np.zeros(row["clipped"].shape + (4,))
                overlay[row["clipped"]] = CLIPPED_COLOUR
                axis.imshow(overlay, interpolation="nearest")
            axis.set_title(title, fontsize=8)
            axis.set_axis_off()
        figure.colorbar(shown, ax=axes[k, 2], fraction=0.046, shrink=0.8)
    if any(row.get("clipped") is not None and np.any(row["clipped"]) for row in rows):
        figure.suptitle("magenta: clipped in the photo (fitted as lower bounds, not scored)", fontsize=8)
    return figure


def convergence_figure(traces: list[dict]) -> Figure:
    """``traces``: Trace.to_dict() per solver. Loss (log), heldout relative RMSE and heldout
    appearance error (report.appearance_error) against solver seconds."""
    figure = Figure(figsize=(13, 3.4), layout="constrained")
    loss_axis, heldout_axis, appearance_axis = figure.subplots(1, 3)
    for trace in traces:
        colour = SOLVER_COLOURS.get(trace["solver"])
        label = SOLVER_TITLES.get(trace["solver"], trace["solver"])
        points = trace["iterations"]
        if points:
            loss_axis.plot([p["time"] for p in points], [p["loss"] for p in points], color=colour, label=label)
        for axis, key in ((heldout_axis, "error"), (appearance_axis, "appearance")):
            scored = [p for p in trace["heldout"] if p.get(key) is not None]
            if scored:
                axis.plot([p["time"] for p in scored], [p[key] for p in scored], "o-", ms=3, color=colour, label=label)
    loss_axis.set(yscale="log", xlabel="solver seconds", ylabel="loss 0.5 |r|^2 (train)", title="train loss")
    heldout_axis.set(xlabel="solver seconds", ylabel="relative RMSE", title="heldout error")
    appearance_axis.set(xlabel="solver seconds", ylabel="display RMSE (4x4 blocks)", title="heldout appearance error")
    for axis in (loss_axis, heldout_axis, appearance_axis):
        axis.grid(alpha=0.3)
        if axis.lines:
            axis.legend(fontsize=8)
    return figure


def study_figure(results: list[dict], metric: str = "relative_rmse_coarse") -> Figure:
    """``results``: per shader {"shader", "seconds", "lights": [{"name", "split", metric}]}."""
    names = [row["name"] for row in results[0]["lights"]] if results else []
    splits = {row["name"]: row["split"] for row in results[0]["lights"]} if results else {}
    order = [n for n in names if splits[n] == "train"] + [n for n in names if splits[n] == "heldout"]
    figure = Figure(figsize=(max(6, 0.9 * len(order) + 2), 3.6), layout="constrained")
    axis = figure.subplots()
    width = 0.8 / max(len(results), 1)
    for k, result in enumerate(results):
        errors = {row["name"]: row[metric] for row in result["lights"]}
        x = np.arange(len(order)) + (k - (len(results) - 1) / 2) * width
        axis.bar(x, [errors[n] for n in order], width, label=f"{result['shader']} (fit {result['seconds']:.0f} s)")
    trains = sum(splits[n] == "train" for n in order)
    if 0 < trains < len(order):
        axis.axvline(trains - 0.5, color="k", lw=0.8, ls="--")
        axis.text(trains - 0.45, axis.get_ylim()[1] * 0.95, "heldout", fontsize=8, va="top")
        axis.text(-0.45, axis.get_ylim()[1] * 0.95, "train", fontsize=8, va="top")
    axis.set_xticks(np.arange(len(order)), order, rotation=30, fontsize=8)
    axis.set(ylabel="relative RMSE (4x4)" if metric.endswith("coarse") else "relative RMSE",
             title="per-light error by shader (lower is better)")
    axis.legend(fontsize=8)
    axis.grid(axis="y", alpha=0.3)
    return figure
