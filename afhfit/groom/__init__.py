"""Grooms: read from HAIR, USD or Mitsuba text files, or generated (``procedural:NAME``).

``load_groom`` and ``save_groom`` choose the format by the path's extension.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable

from afhfit.errors import InputError
from afhfit.groom.common import validate_groom
from afhfit.groom.hair import read_hair, write_hair
from afhfit.groom.mitsuba import read_mitsuba_curves, write_mitsuba_curves
from afhfit.groom.procedural import wig
from afhfit.groom.strands import Groom
from afhfit.groom.usd import read_usd, write_usd

__all__ = ["Groom", "load_groom", "save_groom", "validate_groom", "PROCEDURAL_GROOMS"]

PROCEDURAL_PREFIX = "procedural:"
PROCEDURAL_GROOMS: dict[str, Callable[..., Groom]] = {"wig": wig}
# the [groom] settings that are generator arguments; the others (path, prim) say where to read
_GENERATOR_SETTINGS = ("strands", "guides", "length", "waviness", "diameter", "seed")

_USD_SUFFIXES = (".usd", ".usda", ".usdc")
_FORMATS = ".hair, .usd, .usda, .usdc, .txt"


def load_groom(settings) -> Groom:
    """The groom that ``settings`` (an ``afhfit.scene.GroomSettings``) names, validated.

    A file is read by its extension; ``procedural:NAME`` runs that generator, with the settings'
    non-None generator fields as its arguments (None keeps the generator's default).
    """
    path = settings.path
    if path.startswith(PROCEDURAL_PREFIX):
        return _generate(path[len(PROCEDURAL_PREFIX):], settings)
    if not Path(path).is_file():
        raise InputError(f"{path}: groom file not found")
    suffix = Path(path).suffix.lower()
    if suffix == ".hair":
        return read_hair(path)
    if suffix in _USD_SUFFIXES:
        return read_usd(path, prim_path=settings.prim)
    if suffix == ".txt":
        return read_mitsuba_curves(path)
    raise InputError(f"{path}: unknown groom format {suffix!r} (known: {_FORMATS}, or procedural:NAME)")


def _generate(name: str, settings) -> Groom:
    """Run the procedural generator ``name`` with the settings that are not None."""
    if name not in PROCEDURAL_GROOMS:
        known = ", ".join(PROCEDURAL_PREFIX + n for n in PROCEDURAL_GROOMS)
        raise InputError(f"{PROCEDURAL_PREFIX}{name}: unknown procedural groom (known: {known})")
    values = dataclasses.asdict(settings)
    arguments = {key: values[key] for key in _GENERATOR_SETTINGS if values.get(key) is not None}
    return PROCEDURAL_GROOMS[name](**arguments)


def save_groom(groom: Groom, path: str | os.PathLike) -> None:
    """Write ``groom`` to ``path`` in the format its extension names; nothing is left on error."""
    suffix = Path(path).suffix.lower()
    if suffix == ".hair":
        write_hair(groom, path)
    elif suffix in _USD_SUFFIXES:
        write_usd(groom, path)
    elif suffix == ".txt":
        write_mitsuba_curves(groom, path)
    else:
        raise InputError(f"{path}: unknown groom format {suffix!r} (known: {_FORMATS})")
