"""Scene files (TOML) -> a validated :class:`Scene`. See CONTRACT.md, "Scene file".

Every table is read through :func:`read_table`, which rejects unknown keys by name, so a typo in
a scene file is an error, never silently ignored.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Camera:
    """Mitsuba 3's ``perspective`` sensor with ``to_world = look_at(origin, target, up)``, ``fov_axis='x'``."""

    origin: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov: float  # degrees, horizontal
    width: int
    height: int


@dataclass(frozen=True)
class Light:
    """A directional light; ``direction`` is unit length and points the way the light travels."""

    name: str
    direction: np.ndarray
    irradiance: np.ndarray
    reference: Path | None = None
    split: str = "train"
    colorspace: str | None = None  # None: by file type (float formats linear, 8/16-bit sRGB)
    matte: Path | None = None  # white = hair; overrides [photo].matte for this light


@dataclass(frozen=True)
class GroomSettings:
    """``[groom]``: a file path (relative to the scene file) or ``procedural:NAME`` and its settings."""

    path: str = "procedural:wig"
    prim: str | None = None  # USD: the BasisCurves prim to read
    strands: int | None = None  # procedural: number of rendered hairs
    guides: int | None = None  # procedural: number of guide hairs
    length: float | None = None  # procedural: mean hair length, scene units
    waviness: float | None = None  # procedural: amplitude of the waves, scene units
    diameter: float | None = None  # procedural: fibre diameter, scene units
    seed: int | None = None


@dataclass(frozen=True)
class RenderSettings:
    """``[render]``: visibility and shadowing settings; none of them depends on the shading controls."""

    antialias: int = 2  # camera rays per pixel: (6 antialias)^2, stratified (render/fragments.py)
    min_weight: float = 1e-3  # fragments whose compositing weight is below this are dropped
    shadow_resolution: int = 256  # light-space grid cells per axis for hair counts
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cache: bool = True  # keep the per-scene precomputation on disk
    gather_directions: int = 0  # > 0: multiple scattering gathered from the fibres around each fragment (render/gather.py)


MAX_GATHER_DIRECTIONS = 1024
OUTSIDE_MATTE = "outside-matte"


@dataclass(frozen=True)
class PhotoSettings:
    """``[photo]``: how the references were photographed (CONTRACT.md, "Photographs").

    A reference pixel is ``exposure * white_balance * hair + (1 - coverage) * background``,
    clipped and encoded as the file is: the gains and the backdrop are the camera's and the
    set's, given (a grey card tells them; hair pixels cannot tell a yellower hair from a
    yellower white balance), never fitted.
    """

    matte: Path | None = None  # white = hair, shared by the lights without their own
    background: str | tuple[float, float, float] | None = None  # None: OUTSIDE_MATTE, black over alpha
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    saturation: float = 0.98  # encoded values at or above it, in any channel: clipped: fitted as lower bounds, not scored

    @property
    def gain(self) -> np.ndarray:
        """exposure * white_balance, (3,)."""
        return self.exposure * np.asarray(self.white_balance, np.float64)


@dataclass(frozen=True)
class Scene:
    path: Path | None
    name: str
    camera: Camera
    groom: GroomSettings
    lights: tuple[Light, ...]
    render: RenderSettings = field(default_factory=RenderSettings)
    shader: str = "afc"
    fit: dict[str, Any] = field(default_factory=dict)  # read by afhfit.fit.settings
    photo: PhotoSettings | None = None  # None: references compared as they are

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path is not None else Path.cwd()

    def lights_in(self, split: str) -> tuple[Light, ...]:
        return tuple(light for light in self.lights if light.split == split)


def _vector(value, where: str, size: int = 3) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {size} numbers, got {value!r}") from None
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise InputError(f"{where}: expected {size} finite numbers, got {value!r}")
    return array


def read_table(cls, table: dict, where: str, **converted):
    """Build the dataclass ``cls`` from a TOML table, rejecting unknown keys by name.

    ``converted`` holds values already validated by the caller; the rest are type-checked against
    the field defaults' types.
    """
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table, got {table!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in names:
            raise InputError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(names))})")
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in converted:
            values[f.name] = converted[f.name]
        elif f.name in table:
            values[f.name] = _check_type(table[f.name], f, f"{where}.{f.name}")
    return cls(**values)


def _check_type(value, f: dataclasses.Field, where: str):
    default = f.default if f.default is not dataclasses.MISSING else None
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int) or f.type in ("int | None", "int"):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float) or f.type in ("float | None", "float"):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
        value = float(value) if ok else value
    elif isinstance(default, tuple):
        ok = isinstance(value, list) and len(value) == len(default)
        value = tuple(_vector(value, where, len(default))) if ok else value
    elif isinstance(default, str) or f.type in ("str | None", "str"):
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        raise InputError(f"{where}: invalid value {value!r}")
    return value


_NAME = re.compile(r"^[A-Za-z0-9_-]+$")
_TOP_KEYS = {"name", "camera", "groom", "light", "render", "shader", "fit", "photo"}


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; every error names the file and the key."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: no such scene file") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML ({e})") from None
    return scene_from_dict(data, path)


def scene_from_dict(data: dict, path: Path | None = None) -> Scene:
    where = str(path) if path is not None else "scene"
    base = path.parent if path is not None else Path.cwd()
    for key in data:
        if key not in _TOP_KEYS:
            raise InputError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(_TOP_KEYS))})")
    camera = _camera(data.get("camera"), f"{where}: [camera]")
    groom = read_table(GroomSettings, data.get("groom", {}), f"{where}: [groom]")
    if not groom.path.startswith("procedural:"):
        groom = dataclasses.replace(groom, path=str((base / groom.path)))
    lights = data.get("light")
    if not isinstance(lights, list) or not lights:
        raise InputError(f"{where}: at least one [[light]] table is required")
    lights = tuple(_light(t, base, f"{where}: [[light]] #{k + 1}") for k, t in enumerate(lights))
    names = [light.name for light in lights]
    for n in names:
        if names.count(n) > 1:
            raise InputError(f"{where}: light name '{n}' is used more than once")
    render = read_table(RenderSettings, data.get("render", {}), f"{where}: [render]")
    if render.antialias < 1 or render.antialias > 8:
        raise InputError(f"{where}: [render].antialias must be in 1..8, got {render.antialias}")
    if not 0 <= render.gather_directions <= MAX_GATHER_DIRECTIONS:
        raise InputError(f"{where}: [render].gather_directions must be in 0..{MAX_GATHER_DIRECTIONS}, got {render.gather_directions}")
    shader = data.get("shader", "afc")
    if shader not in ("afc", "research", "production"):
        raise InputError(f"{where}: shader must be 'afc', 'research' or 'production', got {shader!r}")
    fit = data.get("fit", {})
    if not isinstance(fit, dict):
        raise InputError(f"{where}: [fit] must be a table")
    name = data.get("name", path.stem if path is not None else "scene")
    if not isinstance(name, str):
        raise InputError(f"{where}: name must be a string")
    photo = _photo(data["photo"], base, f"{where}: [photo]") if "photo" in data else None
    return Scene(path, name, camera, groom, lights, render, shader, fit, photo)


def _photo(table, base: Path, where: str) -> PhotoSettings:
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table, got {table!r}")
    converted = {}
    if "matte" in table:
        converted["matte"] = _image_path(table["matte"], base, f"{where}.matte")
    if "background" in table:
        value = table["background"]
        converted["background"] = value if value == OUTSIDE_MATTE else tuple(
            _vector(value, f"{where}.background (linear RGB or '{OUTSIDE_MATTE}')"))
        if value != OUTSIDE_MATTE and min(converted["background"]) < 0:
            raise InputError(f"{where}.background: must not be negative, got {value!r}")
    photo = read_table(PhotoSettings, table, where, **converted)
    if not photo.exposure > 0:
        raise InputError(f"{where}.exposure: must be positive, got {photo.exposure!r}")
    if not min(photo.white_balance) > 0:
        raise InputError(f"{where}.white_balance: every gain must be positive, got {list(photo.white_balance)}")
    if not 0 < photo.saturation <= 1:
        raise InputError(f"{where}.saturation: must be in (0, 1] (of full scale), got {photo.saturation!r}")
    return photo


def _image_path(value, base: Path, where: str) -> Path:
    """A path relative to the scene file, to an image that must exist."""
    if not isinstance(value, str) or not value:
        raise InputError(f"{where}: expected a path, got {value!r}")
    path = base / value
    if not path.is_file():
        raise InputError(f"{where}: no such image file {str(path)!r}")
    return path


def _camera(table, where: str) -> Camera:
    if not isinstance(table, dict):
        raise InputError(f"{where} is required")
    known = {"origin", "target", "up", "fov", "width", "height"}
    for key in table:
        if key not in known:
            raise InputError(f"{where}: unknown key '{key}'")
    for key in known:
        if key not in table:
            raise InputError(f"{where}: missing key '{key}'")
    origin, target, up = (_vector(table[k], f"{where}.{k}") for k in ("origin", "target", "up"))
    view = target - origin
    if np.linalg.norm(view) <= 1e-9 * max(1.0, np.linalg.norm(origin)):
        raise InputError(f"{where}: origin and target coincide")
    if np.linalg.norm(np.cross(view, up)) <= 1e-6 * np.linalg.norm(view) * np.linalg.norm(up):
        raise InputError(f"{where}: up is parallel to the viewing direction (or zero)")
    fov = table["fov"]
    if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 0 < fov < 180:
        raise InputError(f"{where}.fov: expected degrees in (0, 180), got {fov!r}")
    size = []
    for key in ("width", "height"):
        v = table[key]
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 16384:
            raise InputError(f"{where}.{key}: expected a positive integer, got {v!r}")
        size.append(v)
    return Camera(origin, target, up, float(fov), size[0], size[1])


def _light(table, base: Path, where: str) -> Light:
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table")
    known = {"name", "direction", "irradiance", "reference", "split", "colorspace", "matte"}
    for key in table:
        if key not in known:
            raise InputError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(known))})")
    name = table.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(f"{where}.name: expected a name of [A-Za-z0-9_-]+, got {name!r}")
    where = f"{where} '{name}'"
    direction = _vector(table.get("direction"), f"{where}.direction")
    norm = np.linalg.norm(direction)
    if norm == 0:
        raise InputError(f"{where}.direction: must not be the zero vector")
    irradiance = _vector(table.get("irradiance", [1.0, 1.0, 1.0]), f"{where}.irradiance")
    if np.any(irradiance < 0):
        raise InputError(f"{where}.irradiance: must not be negative, got {irradiance.tolist()}")
    reference = table.get("reference")
    if reference is not None:
        if not isinstance(reference, str):
            raise InputError(f"{where}.reference: expected a path, got {reference!r}")
        reference = base / reference
    split = table.get("split", "train")
    if split not in ("train", "heldout"):
        raise InputError(f"{where}.split: expected 'train' or 'heldout', got {split!r}")
    colorspace = table.get("colorspace")
    if colorspace not in (None, "linear", "srgb"):
        raise InputError(f"{where}.colorspace: expected 'linear' or 'srgb', got {colorspace!r}")
    matte = _image_path(table["matte"], base, f"{where}.matte") if "matte" in table else None
    return Light(name, direction / norm, irradiance, reference, split, colorspace, matte)
