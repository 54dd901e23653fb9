"""The per-scene inputs of a fit, checked and computed once: lights by split, references, masks
and the renderer's prepared scenes. Nothing here depends on the shading controls.

Photographs (the scene's ``[photo]`` table, CONTRACT.md): a reference pixel is modelled as

    reference = gain * hair + (1 - coverage) * background,   gain = exposure * white_balance,

coverage the render's own, and the render is mapped so (:func:`photographed`) before it is
compared; pixels the camera clipped (an encoded value >= saturation in any channel) are left out
of the mask that the report scores, and the fit compares them as lower bounds (residuals.py).
Without ``[photo]`` the gain is 1 and the background black: hair over black, as path-traced
references are.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .. import render as rendering
from ..errors import InputError
from ..io.images import clipped_pixels, read_matte, read_reference
from ..scene import OUTSIDE_MATTE, Light, Scene
from .residuals import hair_mask, reference_coverage
from .settings import FitSettings

GUESSED = "threshold (guessed)"  # the mask source of a reference with neither matte nor alpha
BACKDROP_MARGIN = 3  # pixels between the matte's hair and the backdrop pixels that estimate its colour


def photographed(images: np.ndarray, coverage: np.ndarray, gain: np.ndarray, background: np.ndarray) -> np.ndarray:
    """gain * images + (1 - coverage) * background: (L, H, W, 3) renders of the hair as the camera
    records them, composited over the backdrop; ``coverage`` (H, W) the render's, ``gain`` (3,),
    ``background`` (L, 3). (Not clipped: the compared pixels are below the clipping level.)"""
    offset = (1.0 - np.asarray(coverage, np.float32))[None, ..., None] * np.asarray(background, np.float32)[:, None, None, :]
    return np.asarray(images, np.float32) * np.asarray(gain, np.float32) + offset


@dataclass(frozen=True)
class ReferenceSet:
    """The references of some lights, as the fit and the report compare them.

    ``rgb`` (L, H, W, 3) linear premultiplied; ``coverage`` (L, H, W) of the hair (alpha, matte or
    the guessed threshold, ``mask_sources``); ``clipped`` (L, H, W) pixels the camera clipped;
    ``gain`` (3,) and ``background`` (L, 3) of :func:`photographed`.
    """

    rgb: np.ndarray
    coverage: np.ndarray
    clipped: np.ndarray
    gain: np.ndarray
    background: np.ndarray
    mask_sources: tuple[str, ...]


@dataclass(frozen=True)
class Split:
    """The lights of one split that have references, prepared for rendering.

    ``references`` (L, H, W, 3) linear premultiplied RGB; ``mask`` (L, H, W): pixels that are hair
    in the reference and in the render (residuals.py) and not clipped; ``clipped`` (L, H, W) the
    camera's clipped pixels, ``clipped_hair`` those that are hair (the fit's lower bounds);
    ``gain`` and ``background`` as in :func:`photographed`.
    """

    light_names: tuple[str, ...]
    prepared: object  # afhfit.render.PreparedScene
    references: np.ndarray
    mask: np.ndarray
    clipped: np.ndarray | None = None  # None: none
    gain: np.ndarray = field(default_factory=lambda: np.ones(3, np.float32))
    background: np.ndarray | None = None  # None: black
    mask_sources: tuple[str, ...] | None = None  # None: given as arrays
    clipped_hair: np.ndarray | None = None  # (L, H, W): clipped hair, out of the mask, the fit's lower bounds

    def photographed(self, images: np.ndarray) -> np.ndarray:
        """The split's renders (L, H, W, 3) as its references record them (module docstring)."""
        background = np.zeros((len(self.light_names), 3)) if self.background is None else self.background
        return photographed(images, np.asarray(self.prepared.alpha), self.gain, background)

    def facts(self) -> list[dict]:
        """Per light: where its mask came from, how many hair pixels were left out as clipped, the
        backdrop's colour (report.json)."""
        lights = range(len(self.light_names))
        return [{"mask": self.mask_sources[k] if self.mask_sources else "given",
                 "clipped_pixels": 0 if self.clipped_hair is None else int(self.clipped_hair[k].sum()),
                 "background": [0.0, 0.0, 0.0] if self.background is None else [float(v) for v in self.background[k]]}
                for k in lights]


@dataclass(frozen=True)
class FitData:
    train: Split
    heldout: Split | None  # None: no heldout light has a reference
    unscored: object | None = None  # prepared scene of the heldout lights without a reference: rendered, not scored
    photo: object | None = None  # the scene's PhotoSettings; None: references compared as they are


def lights_by_split(scene: Scene) -> tuple[tuple[Light, ...], tuple[Light, ...], tuple[Light, ...]]:
    """(train lights, heldout lights with references, heldout lights without); every train light
    must have a reference, and there must be one."""
    where = scene.path if scene.path is not None else "scene"
    train = scene.lights_in("train")
    if not train:
        raise InputError(f"{where}: no light has split = \"train\"; a fit needs at least one")
    for light in train:
        if light.reference is None:
            raise InputError(f"{where}: train light '{light.name}' has no reference image")
        if not light.reference.is_file():
            raise InputError(f"{light.reference}: no such reference image (train light '{light.name}')")
    heldout = scene.lights_in("heldout")
    for light in heldout:
        if light.reference is not None and not light.reference.is_file():
            raise InputError(f"{light.reference}: no such reference image (heldout light '{light.name}')")
    scored = tuple(light for light in heldout if light.reference is not None)
    return train, scored, tuple(light for light in heldout if light.reference is None)


def photo_summary(photo) -> dict | None:
    """The ``[photo]`` settings as report.json records them (None without ``[photo]``)."""
    if photo is None:
        return None
    values = dataclasses.asdict(photo)
    values["matte"] = None if photo.matte is None else str(photo.matte)
    values["white_balance"] = [float(v) for v in photo.white_balance]
    if isinstance(photo.background, tuple):
        values["background"] = [float(v) for v in photo.background]
    elif photo.background is None:
        values["background"] = f"{OUTSIDE_MATTE} (default; black where a reference has alpha)"
    return values


def read_references(scene: Scene, lights) -> tuple[np.ndarray, list]:
    """(L, H, W, 3) linear RGB and the L alphas (None where an image has none), size-checked."""
    width, height = scene.camera.width, scene.camera.height
    images = [read_reference(light.reference, light, width, height) for light in lights]
    return np.stack([rgb for rgb, _ in images]).astype(np.float32), [alpha for _, alpha in images]


def matte_of(scene: Scene, light: Light) -> np.ndarray | None:
    """The light's matte as coverage (H, W): its own ``matte``, else ``[photo] matte``, else None."""
    where = scene.path if scene.path is not None else "scene"
    width, height = scene.camera.width, scene.camera.height
    if light.matte is not None:
        return read_matte(light.matte, width, height, f"{where}: [[light]] '{light.name}'.matte")
    if scene.photo is not None and scene.photo.matte is not None:
        return read_matte(scene.photo.matte, width, height, f"{where}: [photo].matte")
    return None


def backdrop_colour(reference: np.ndarray, coverage: np.ndarray, clipped: np.ndarray) -> np.ndarray | None:
    """The per-channel interquartile mean of the reference over the backdrop: pixels at least
    BACKDROP_MARGIN pixels from any hair (coverage > 0.01; edges blur in a photograph and its
    JPEG), not clipped. Robust like the median (stray hairs and specks outside the matte do not
    move it), but not stuck on one of an 8-bit file's levels. None where no pixel is left."""
    near_hair = ndimage.binary_dilation(coverage > 0.01, iterations=BACKDROP_MARGIN)
    backdrop = ~near_hair & ~clipped
    if not backdrop.any():
        return None
    values = np.sort(reference[backdrop], axis=0)
    quarter = values.shape[0] // 4
    return values[quarter : values.shape[0] - quarter].mean(axis=0)


def read_reference_set(scene: Scene, lights, settings: FitSettings) -> ReferenceSet:
    """The references of ``lights`` (module docstring), every file checked before any slow work:
    coverage from the light's matte, the scene's, the reference's alpha, or else guessed
    (luminance above ``[fit] mask_threshold``, residuals.reference_coverage); the clipped pixels
    and the backdrop where the scene has ``[photo]``."""
    where = scene.path if scene.path is not None else "scene"
    rgb, alphas = read_references(scene, lights)
    mattes = [matte_of(scene, light) for light in lights]
    coverage = reference_coverage(rgb, [m if m is not None else a for m, a in zip(mattes, alphas)], settings.mask_threshold)
    sources = tuple("matte" if m is not None else "alpha" if a is not None else GUESSED
                    for m, a in zip(mattes, alphas))
    photo = scene.photo
    if photo is None:
        clipped = np.zeros(coverage.shape, bool)
        return ReferenceSet(rgb, coverage, clipped, np.ones(3, np.float32), np.zeros((len(lights), 3), np.float32), sources)
    clipped = np.stack([clipped_pixels(light.reference, photo.saturation) for light in lights])
    backgrounds = []
    for k, light in enumerate(lights):
        if isinstance(photo.background, tuple):
            backgrounds.append(np.asarray(photo.background))
        elif photo.background is None and alphas[k] is not None:
            backgrounds.append(np.zeros(3))  # alpha over black: the path-traced sets
        else:
            colour = backdrop_colour(rgb[k], coverage[k], clipped[k])
            if colour is None and photo.background == OUTSIDE_MATTE:
                raise InputError(f"{where}: [photo].background = '{OUTSIDE_MATTE}', but the reference of light "
                                 f"'{light.name}' has no pixel outside the hair to estimate it from")
            backgrounds.append(np.zeros(3) if colour is None else colour)
    return ReferenceSet(rgb, coverage, clipped, photo.gain.astype(np.float32), np.stack(backgrounds).astype(np.float32), sources)


def split_from_arrays(names, prepared, references: np.ndarray, coverage: np.ndarray, clipped: np.ndarray | None = None,
                      **photo) -> Split:
    """A Split from its arrays; the mask also needs the prepared scene's own coverage.
    ``photo``: Split's gain, background and mask_sources."""
    mask = hair_mask(coverage, np.asarray(prepared.alpha))
    if clipped is not None:
        photo["clipped_hair"] = mask & clipped
        mask &= ~clipped
    if not mask.any():
        raise InputError(
            f"lights {', '.join(names)}: no pixel is hair in both the references and the render "
            "(check the camera, the groom and the references' alpha or matte)"
        )
    return Split(tuple(names), prepared, np.asarray(references, np.float32), mask, clipped, **photo)


def split_of(names, prepared, references: ReferenceSet) -> Split:
    """The Split of a ReferenceSet."""
    return split_from_arrays(names, prepared, references.rgb, references.coverage, references.clipped,
                             gain=references.gain, background=references.background, mask_sources=references.mask_sources)


def load_fit_data(scene: Scene, settings: FitSettings, groom=None) -> FitData:
    """Check the lights and read every reference first (bad input fails before any slow work),
    then prepare the scene once for all its split lights and give each split its part
    (``groom`` overrides the scene's)."""
    train, heldout, unscored = lights_by_split(scene)
    read = {split: read_reference_set(scene, lights, settings)
            for split, lights in (("train", train), ("heldout", heldout)) if lights}
    names = lambda lights: tuple(light.name for light in lights)
    prepared = rendering.prepare_scene(scene, groom=groom, light_names=names(train + heldout + unscored))

    def split(lights, key):
        return split_of(names(lights), rendering.lights_of(prepared, names(lights)), read[key])

    return FitData(
        train=split(train, "train"),
        heldout=split(heldout, "heldout") if heldout else None,
        unscored=rendering.lights_of(prepared, names(unscored)) if unscored else None,
        photo=scene.photo,
    )
