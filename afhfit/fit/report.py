"""Scores per light, the fit report (report.json) and its printed table; ``afhfit eval``.

Errors per light, over the pixels that are hair in both images (residuals.hair_mask):

- relative RMSE, sqrt(sum |render - reference|^2 / sum |reference|^2) in linear RGB: the
  physical error, independent of exposure; also after 4 x 4 box-downsampling
  (``relative_rmse_coarse``), which is much less sensitive to the reference's Monte Carlo noise
  and to strands that are elsewhere in a groom that is only similar;
- PSNR and SSIM (skimage.metrics) in display space: both images scaled so that the reference's
  99th percentile of the brightest channel over the hair is 1, clipped, sRGB encoded. That is what
  a person ranking renders against photographs compares (the paper's section 7.2); SSIM is taken
  over the hair's bounding box, so that the black background does not inflate it.

- the appearance error (:func:`appearance_error`): on 4 x 4 block means, both images at the
  display exposure above, clipped and sRGB encoded, the RMSE of the encoded values
  (``appearance_rmse``) and the SSIM of their luma (``appearance_ssim``). Relative RMSE is ruled
  by the darkest lights (a back light's few bright rim pixels over a dark body read 1.7-2 for
  every shader); the appearance error weighs every light as it looks.

Train and heldout lights are always reported apart: the heldout ones say whether the controls
found hold under lighting the fit did not see.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from ..errors import InputError
from ..io.atomic import write_text_atomic
from ..io.images import REC709_LUMINANCE, linear_to_srgb
from .data import GUESSED
from .residuals import box_downsample, coarse_mask, hair_mask, relative_rmse

REPORT_FORMAT = "afhfit-fit-report"
EVAL_FORMAT = "afhfit-eval-report"
REPORT_VERSION = 1
DISPLAY_PERCENTILE = 99.0
COARSE_FACTOR = 4
SPLITS = ("train", "heldout")
SCORES = ("relative_rmse", "relative_rmse_coarse", "appearance_rmse", "appearance_ssim", "psnr", "ssim")


# ---------------------------------------------------------------- per-light scores


def display_exposure(reference: np.ndarray, mask: np.ndarray) -> float:
    """The factor that brings the reference's 99th percentile (brightest channel, hair only) to 1."""
    values = np.asarray(reference)[mask].max(axis=-1) if mask.any() else np.asarray(reference).max(axis=-1).ravel()
    level = float(np.percentile(values, DISPLAY_PERCENTILE)) if values.size else 0.0
    return 1.0 / level if level > 0 else 1.0


def display(image: np.ndarray, exposure: float) -> np.ndarray:
    """Linear RGB -> sRGB-encoded values in [0, 1] at ``exposure``."""
    return linear_to_srgb(np.asarray(image, np.float64) * exposure)


def bounding_box(mask: np.ndarray) -> tuple[slice, slice]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return slice(0, mask.shape[0]), slice(0, mask.shape[1])
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def windowed_ssim(reference: np.ndarray, render: np.ndarray, mask: np.ndarray) -> float:
    """SSIM of two display images (H, W) or (H, W, 3) over the mask's bounding box (the black or
    backdrop around the hair would inflate it), with a window of at most 7 pixels; NaN where the
    box is under 3 pixels across."""
    rows, cols = bounding_box(mask)
    box_reference, box_render = reference[rows, cols], render[rows, cols]
    side = min(box_render.shape[:2])
    window = min(7, side if side % 2 else side - 1)
    if window < 3:
        return math.nan
    channels = {"channel_axis": -1} if box_render.ndim == 3 else {}
    return structural_similarity(box_reference, box_render, data_range=1.0, win_size=window, **channels)


def displayed_blocks(render: np.ndarray, reference: np.ndarray, mask: np.ndarray, clipped: np.ndarray | None = None):
    """(D(render), D(reference), the blocks that count) of :func:`appearance_error`."""
    exposure = display_exposure(reference, mask)
    coarse = [box_downsample(np.asarray(x, np.float64)[None], COARSE_FACTOR)[0] for x in (render, reference)]
    shown_render, shown_reference = (display(x, exposure) for x in coarse)
    return shown_render, shown_reference, coarse_mask(mask, COARSE_FACTOR, clipped)


def appearance_rmse(render: np.ndarray, reference: np.ndarray, mask: np.ndarray,
                    clipped: np.ndarray | None = None) -> float | None:
    """:func:`appearance_error`'s display RMSE alone (no SSIM): what the fit's trace records
    each time it scores the heldout lights."""
    return _display_rmse(*displayed_blocks(render, reference, mask, clipped))


def _display_rmse(shown_render, shown_reference, blocks) -> float | None:
    if not blocks.any():
        return None
    return float(np.sqrt(np.mean((shown_render[blocks] - shown_reference[blocks]) ** 2)))


def appearance_error(render: np.ndarray, reference: np.ndarray, mask: np.ndarray,
                     clipped: np.ndarray | None = None) -> dict:
    """The appearance error of a render against its reference, both (H, W, 3) linear RGB, on the
    pixels of ``mask`` (H, W):

        D(x) = srgb(clip(e * box4(x), 0, 1)),   e = display_exposure(reference, mask)
        appearance_rmse = sqrt(mean over masked blocks and channels of (D(render) - D(reference))^2)
        appearance_ssim = SSIM(luma D(render), luma D(reference)),  luma = Rec. 709 weights

    box4 is the 4 x 4 block mean (residuals.box_downsample), taken in linear radiance before
    the exposure and the encoding; a block counts when at least half of it is masked and none of
    it is ``clipped`` (residuals.coarse_mask). One exposure, the reference's, for both images:
    scaling both by the same factor leaves the error unchanged, while a render that is too bright
    or too dark counts as such. Identical images give 0 and 1.
    """
    shown_render, shown_reference, blocks = displayed_blocks(render, reference, mask, clipped)
    if not blocks.any():
        return {"appearance_rmse": None, "appearance_ssim": None}
    rmse = _display_rmse(shown_render, shown_reference, blocks)
    ssim = windowed_ssim(shown_reference @ REC709_LUMINANCE, shown_render @ REC709_LUMINANCE, blocks)
    return {"appearance_rmse": rmse, "appearance_ssim": _number(ssim)}


def light_scores(render: np.ndarray, reference: np.ndarray, mask: np.ndarray, clipped: np.ndarray | None = None) -> dict:
    """relative_rmse (full resolution and 4x4), psnr (dB), ssim and the appearance error of one
    light (module docstring); ``clipped`` pixels (H, W) are left out of the coarse scores."""
    exposure = display_exposure(reference, mask)
    shown_render, shown_reference = display(render, exposure), display(reference, exposure)
    psnr = peak_signal_noise_ratio(shown_reference[mask], shown_render[mask], data_range=1.0) if mask.any() else math.nan
    ssim = windowed_ssim(shown_reference, shown_render, mask)
    coarse = [box_downsample(np.asarray(x, np.float64)[None], COARSE_FACTOR)[0] for x in (render, reference)]
    return {
        "relative_rmse": relative_rmse(render, reference, mask),
        "relative_rmse_coarse": relative_rmse(coarse[0], coarse[1], coarse_mask(mask, COARSE_FACTOR, clipped)),
        **appearance_error(render, reference, mask, clipped),
        "psnr": _number(psnr),
        "ssim": _number(ssim),
    }


def _number(value) -> float | None:
    """JSON has no infinity or NaN: a perfect PSNR or an undefined score is written as null."""
    value = float(value)
    return value if math.isfinite(value) else None


def score_split(split_name: str, names, renders: np.ndarray, references: np.ndarray, masks: np.ndarray,
                clipped: np.ndarray | None = None) -> list[dict]:
    """light_scores of each light of a split; ``clipped`` (L, H, W) or None."""
    return [
        {"name": name, "split": split_name,
         **light_scores(renders[k], references[k], masks[k], None if clipped is None else clipped[k])}
        for k, name in enumerate(names)
    ]


def split_scores(split_name: str, split, images: np.ndarray) -> list[dict]:
    """The scores of a data.Split's renders (L, H, W, 3, the hair over black), photographed as its
    references were (data.photographed), with where each mask came from and what was clipped."""
    scores = score_split(split_name, split.light_names, split.photographed(images), split.references, split.mask,
                         split.clipped)
    return [{**row, **facts} for row, facts in zip(scores, split.facts())]


def summary(lights: list[dict]) -> dict:
    """Mean of each score per split (None where a split has no scored light)."""
    out = {}
    for split in SPLITS:
        rows = [row for row in lights if row["split"] == split]
        out[split] = {
            key: (float(np.mean(values)) if (values := [row[key] for row in rows if row[key] is not None]) else None)
            for key in SCORES
        }
        out[split]["lights"] = len(rows)
    return out


# ---------------------------------------------------------------- the printed table


def _cell(value, form: str) -> str:
    return "-" if value is None else format(value, form)


def format_table(lights: list[dict], summaries: dict) -> str:
    """Per-light errors, train then heldout, each split with its mean: relative RMSE (full and
    4x4), the appearance error (4x4 display RMSE and luma SSIM), PSNR and SSIM."""
    width = max([len(row["name"]) for row in lights] + [12])
    lines = [f"{'light':<{width}}  {'split':<8} {'rel. RMSE':>10} {'(4x4)':>8} {'appear.':>8} {'(SSIM)':>7} "
             f"{'PSNR dB':>8} {'SSIM':>7}"]
    for split in SPLITS:
        rows = [row for row in lights if row["split"] == split]
        for label, row in [(row["name"], row) for row in rows] + ([(f"{split} mean", summaries[split])] if rows else []):
            lines.append(
                f"{label:<{width}}  {split if row in rows else '':<8} {_cell(row['relative_rmse'], '10.4f')} "
                f"{_cell(row['relative_rmse_coarse'], '8.4f')} {_cell(row['appearance_rmse'], '8.4f')} "
                f"{_cell(row['appearance_ssim'], '7.4f')} {_cell(row['psnr'], '8.2f')} {_cell(row['ssim'], '7.4f')}"
            )
    return "\n".join(lines)


def mask_notes(lights: list[dict]) -> list[str]:
    """Lines saying which masks were guessed and how many hair pixels were left out as clipped."""
    guessed = [row["name"] for row in lights if row.get("mask") == GUESSED]
    clipped = [f"{row['name']} {row['clipped_pixels']}" for row in lights if row.get("clipped_pixels")]
    notes = []
    if guessed:
        notes.append(f"mask guessed (no matte, no alpha: luminance threshold) for: {', '.join(guessed)}")
    if clipped:
        notes.append(f"clipped hair pixels (fitted as lower bounds, not scored): {', '.join(clipped)}")
    return notes


def format_fit_summary(report: dict) -> str:
    seconds = report["seconds"]
    lines = [
        format_table(report["lights"], report["summary"]),
        (
            f"fit: {report['shader']} with {report['solver']}, {report['iterations']} iterations, "
            f"{seconds['total']:.1f} s in all (prepare {seconds['prepare']:.1f} s, compile "
            f"{seconds['compile']:.1f} s, solver {seconds['solver']:.1f} s)"
            + ("; interrupted, best point so far kept" if report["interrupted"] else "")
        ),
    ]
    lines += mask_notes(report["lights"])
    if report["controls"]["unseen"]:
        lines.append(f"not seen by the images, kept fixed: {', '.join(report['controls']['unseen'])}")
    return "\n".join(lines)


def write_json(path: Path, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


# ---------------------------------------------------------------- afhfit eval


def eval_command(args) -> int:
    """``afhfit eval SCENE --preset P [--out DIR]``: render every light with the preset, score the
    lights that have references, print the table and write it as JSON (DIR/report.json with the
    renders in DIR/renders/, or without --out beside the preset as <preset>.eval.json)."""
    from .. import render as rendering
    from ..io.images import write_image
    from ..io.presets import load_preset
    from ..scene import load_scene
    from .data import photo_summary, photographed, read_reference_set
    from .settings import fit_settings

    scene = load_scene(args.scene)
    settings = fit_settings(scene)
    preset = load_preset(args.preset)
    scored = [light for light in scene.lights if light.reference is not None]
    if not scored:
        raise InputError(f"{args.scene}: no light has a reference image to compare with")
    for light in scored:
        if not light.reference.is_file():
            raise InputError(f"{light.reference}: no such reference image (light '{light.name}')")
    references = {}
    for split in SPLITS:
        lights = [light for light in scored if light.split == split]
        if lights:
            references.update({light.name: (read_reference_set(scene, lights, settings), k) for k, light in enumerate(lights)})
    images = rendering.render(scene, preset)
    lights = []
    for light in scored:
        refs, k = references[light.name]
        rendered = np.asarray(images[light.name])
        hair = hair_mask(refs.coverage[k][None], rendered[..., 3])[0]
        mask = hair & ~refs.clipped[k]
        shown = photographed(rendered[None, ..., :3], rendered[..., 3], refs.gain, refs.background[k : k + 1])[0]
        lights.append({"name": light.name, "split": light.split,
                       **light_scores(shown, refs.rgb[k], mask, refs.clipped[k]),
                       "mask": refs.mask_sources[k], "clipped_pixels": int((hair & refs.clipped[k]).sum()),
                       "background": [float(v) for v in refs.background[k]]})
    summaries = summary(lights)
    report = {
        "format": EVAL_FORMAT,
        "version": REPORT_VERSION,
        "scene": scene.name,
        "preset": str(args.preset),
        "shader": preset.shader,
        "lights": lights,
        "summary": summaries,
        "photo": photo_summary(scene.photo),
    }
    print("\n".join([format_table(lights, summaries), *mask_notes(lights)]))
    out = getattr(args, "out", None)
    if out is not None:
        out = Path(out)
        (out / "renders").mkdir(parents=True, exist_ok=True)
        for name, image in images.items():
            write_image(out / "renders" / f"{name}.exr", np.asarray(image))
        write_json(out / "report.json", report)
        print(f"wrote {out / 'report.json'}", file=sys.stderr)
    else:
        path = Path(args.preset).with_suffix(".eval.json")
        write_json(path, report)
        print(f"wrote {path}", file=sys.stderr)
    return 0
