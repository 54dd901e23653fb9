"""Presets: a shader's controls as a file. See CONTRACT.md, "Preset file".

The preset file is JSON; TOML and USD hold the same structure for pipelines that prefer them,
and every one of them loads back to the same values:

- ``.json``: ``{"format": "afhfit-preset", "version": 1, "shader": ..., "params": {...}, ...}``;
- ``.toml``: the same keys, ``params`` as a ``[params]`` table;
- ``.usda`` / ``.usd`` / ``.usdc``: a UsdShade Material ``/Looks/<name>`` whose Shader prim
  (``info:id = "afhfit:<shader>"``) has one input per control, named as in the JSON (float;
  color3f for ``*_color``; float2 for ranges; angles in degrees; a nested table such as
  ``multiple_scattering`` as namespaced inputs ``multiple_scattering:r_color``), with format,
  version, shader and the extra keys (as JSON text) in the Material's ``customData["afhfit"]``.
  USD inputs are 32-bit floats, so values come back to float32 precision.

Keys other than format, version, shader and params (provenance, a fit summary...) are kept in
:attr:`Preset.info` and written back as they were read.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..shading import SHADERS, shader_kind
from .atomic import atomic_output, write_text_atomic

FORMAT = "afhfit-preset"
VERSION = 1
RESERVED_KEYS = ("format", "version", "shader", "params")
USD_EXTENSIONS = (".usda", ".usd", ".usdc")


@dataclass(frozen=True)
class Preset:
    """A shader kind, its parameter pytree (internal units) and the file's extra keys."""

    shader: str
    params: Any
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        clashes = [key for key in RESERVED_KEYS if key in self.info]
        if clashes:
            raise ValueError(f"Preset.info must not hold the reserved keys {clashes}")

    @property
    def values(self) -> dict:
        """The controls in preset units (degrees, RGB lists), every key present."""
        return shader_kind(self.shader).values_from_params(self.params)


def default_preset(shader: str = "afc") -> Preset:
    """The shader's default controls."""
    return Preset(shader, shader_kind(shader).params_from_values({}, f"default '{shader}' preset"))


# ---------------------------------------------------------------- dict <-> Preset


def preset_to_dict(preset: Preset) -> dict:
    """The preset as plain data (JSON types), every control written."""
    head = {"format": FORMAT, "version": VERSION, "shader": preset.shader, "params": preset.values}
    return {**head, **_plain(preset.info)}


def preset_from_dict(data: Any, where: str = "preset") -> Preset:
    """Check a preset's structure and every value; errors name ``where`` and the key."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a table of keys, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise InputError(f"{where}: 'format' must be \"{FORMAT}\", got {data.get('format')!r}")
    version = data.get("version")
    if isinstance(version, bool) or version != VERSION:
        raise InputError(f"{where}: 'version' {version!r} is not supported (this afhfit reads version {VERSION})")
    shader = data.get("shader")
    if shader not in SHADERS:
        raise InputError(f"{where}: 'shader' {shader!r} is not a known shader (known: {', '.join(SHADERS)})")
    values = data.get("params", {})
    if not isinstance(values, dict):
        raise InputError(f"{where}: 'params' must be a table, got {values!r}")
    params = SHADERS[shader].params_from_values(values, f"{where}: params")
    info = {key: value for key, value in data.items() if key not in RESERVED_KEYS}
    return Preset(shader, params, info)


def _plain(value):
    """``value`` with numpy scalars and arrays, tuples and paths turned into JSON types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


# ---------------------------------------------------------------- files


def load_preset(path: str | Path) -> Preset:
    """Read a preset from JSON, TOML or USD (by extension), checking every value."""
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise InputError(f"{path}: unknown preset type '{path.suffix}' (known: {', '.join(_READERS)})")
    if not path.is_file():
        raise InputError(f"{path}: no such preset file")
    return preset_from_dict(reader(path), str(path))


def save_preset(preset: Preset, path: str | Path) -> None:
    """Write the preset as the contract's JSON, every key, atomically (whatever the extension)."""
    write_text_atomic(path, json.dumps(preset_to_dict(preset), indent=2) + "\n")


def export_preset(preset: Preset, path: str | Path) -> None:
    """Write the preset in the format of ``path``'s extension: .json, .toml, .usda/.usd/.usdc."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        save_preset(preset, path)
    elif suffix == ".toml":
        write_text_atomic(path, toml_dumps(preset_to_dict(preset)))
    elif suffix in USD_EXTENSIONS:
        _write_usd(preset_to_dict(preset), path)
    else:
        raise InputError(f"{path}: cannot export to '{path.suffix}' (known: {', '.join(_READERS)})")


def _read_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None


def _read_toml(path: Path) -> Any:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML ({e})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None


# ---------------------------------------------------------------- TOML


def toml_dumps(data: dict) -> str:
    """TOML text for a table of JSON-type values (``tomllib`` reads it back equal).

    Scalars and arrays of a table come before its sub-tables, which get ``[a.b]`` headers. TOML
    has no null: a key whose value is None is left out (reading it back gives "absent").
    """
    lines: list[str] = []
    _toml_table(data, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_table(table: dict, keys: list[str], lines: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict)}
    tables = {k: v for k, v in table.items() if isinstance(v, dict)}
    if keys and (scalars or not tables):  # a header is needed to hold keys, or for an empty table to exist
        lines += ["", "[" + ".".join(_toml_key(k) for k in keys) + "]"]
    lines += [f"{_toml_key(k)} = {_toml_value(v, keys + [k])}" for k, v in scalars.items()]
    for k, v in tables.items():
        _toml_table(v, keys + [k], lines)


def _toml_key(key: str) -> str:
    bare = key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key)
    return key if bare else _toml_string(key)


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's, except that TOML also wants DEL escaped (and no surrogate pairs,
    # hence ensure_ascii=False).
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value, keys: list[str]) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else ("inf" if value > 0 else "-inf"))
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v, keys) for v in value) + "]"
    if isinstance(value, dict):
        items = [f"{_toml_key(k)} = {_toml_value(v, keys + [k])}" for k, v in value.items() if v is not None]
        return "{" + ", ".join(items) + "}"
    raise ValueError(f"cannot write {value!r} at '{'.'.join(keys)}' in TOML")


# ---------------------------------------------------------------- USD


def _write_usd(data: dict, path: Path) -> None:
    """A Material holding one Shader prim whose inputs are the controls (see the module docstring)."""
    from pxr import Sdf, Tf, Usd, UsdGeom, UsdShade

    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = Usd.Stage.Open(layer)
    looks = UsdGeom.Scope.Define(stage, "/Looks")
    material = UsdShade.Material.Define(stage, looks.GetPath().AppendChild(Tf.MakeValidIdentifier(path.stem)))
    shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("HairShader"))
    shader.CreateIdAttr(f"afhfit:{data['shader']}")
    _usd_set_inputs(shader, data["params"], "")
    material.CreateSurfaceOutput().ConnectToSource(shader.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    info = {key: value for key, value in data.items() if key not in RESERVED_KEYS}
    material.GetPrim().SetCustomData(
        {"afhfit": {"format": data["format"], "version": data["version"], "shader": data["shader"], "info": json.dumps(info)}}
    )
    stage.SetDefaultPrim(looks.GetPrim())
    with atomic_output(path) as temporary:
        if not layer.Export(str(temporary)):
            raise OSError(f"{path}: USD could not write the file")


def _usd_set_inputs(shader, values: dict, namespace: str) -> None:
    from pxr import Gf, Sdf

    types = Sdf.ValueTypeNames
    for key, value in values.items():
        name = namespace + key
        if isinstance(value, dict):
            _usd_set_inputs(shader, value, name + ":")
        elif isinstance(value, bool):
            shader.CreateInput(name, types.Bool).Set(value)
        elif isinstance(value, int):
            shader.CreateInput(name, types.Int).Set(value)
        elif isinstance(value, float):
            shader.CreateInput(name, types.Float).Set(value)
        elif isinstance(value, str):
            shader.CreateInput(name, types.Token).Set(value)
        elif isinstance(value, list) and len(value) == 3 and key.endswith("color"):
            shader.CreateInput(name, types.Color3f).Set(Gf.Vec3f(*value))
        elif isinstance(value, list) and len(value) == 2:
            shader.CreateInput(name, types.Float2).Set(Gf.Vec2f(*value))
        elif isinstance(value, list) and len(value) == 3:
            shader.CreateInput(name, types.Float3).Set(Gf.Vec3f(*value))
        elif isinstance(value, list):
            shader.CreateInput(name, types.FloatArray).Set(value)
        else:
            raise ValueError(f"cannot write control '{name}' = {value!r} to USD")


def _read_usd(path: Path) -> dict:
    """The preset dict of a USD file written by :func:`export_preset`."""
    from pxr import Tf, Usd, UsdShade

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as e:
        raise InputError(f"{path}: not a USD file ({str(e).strip().splitlines()[-1].strip()})") from None
    for prim in stage.Traverse():
        tag = prim.GetCustomData().get("afhfit")
        if prim.IsA(UsdShade.Material) and isinstance(tag, dict):
            break
    else:
        raise InputError(f"{path}: no afhfit preset in it (a Material with customData \"afhfit\")")
    shaders = [child for child in prim.GetChildren() if child.IsA(UsdShade.Shader)]
    if len(shaders) != 1:
        raise InputError(f"{path}: {prim.GetPath()} must hold exactly one Shader prim, found {len(shaders)}")
    params: dict = {}
    for shader_input in UsdShade.Shader(shaders[0]).GetInputs():
        *namespaces, key = shader_input.GetBaseName().split(":")
        table = params
        for namespace in namespaces:
            table = table.setdefault(namespace, {})
        table[key] = _usd_plain(shader_input.Get())
    try:
        info = json.loads(tag.get("info", "{}"))
    except json.JSONDecodeError:
        raise InputError(f"{path}: customData afhfit.info is not valid JSON") from None
    head = {"format": tag.get("format"), "version": tag.get("version"), "shader": tag.get("shader"), "params": params}
    return {**(info if isinstance(info, dict) else {}), **head}


def _usd_plain(value):
    """A USD attribute value as JSON types (Gf vectors and Vt arrays as lists)."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    try:
        return [_usd_plain(v) for v in value]
    except TypeError:
        return str(value)


_READERS = {".json": _read_json, ".toml": _read_toml, **{ext: _read_usd for ext in USD_EXTENSIONS}}
