"""Named controls: default, valid range and preset units of every shader parameter.

A shader's parameters are an equinox Module whose fields are the controls, in internal units
(angles in radians, colours as RGB arrays). Each parameter class lists its controls in a
``CONTROLS`` table; this module converts between that Module and the readable preset values
(degrees, RGB triples) and checks every value, naming the key that is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Control:
    """One control. ``default``, ``lower`` and ``upper`` are in preset units."""

    default: float | tuple[float, ...]
    lower: float
    upper: float
    unit: str = ""  # "deg" (stored in radians), "rgb" (a colour triple) or "" (a number)
    doc: str = ""

    @property
    def size(self) -> int:
        return len(self.default) if isinstance(self.default, tuple) else 1

    @property
    def scale(self) -> float:
        """Internal value = preset value * scale."""
        return math.pi / 180.0 if self.unit == "deg" else 1.0

    def to_internal(self, value):
        return jnp.asarray(np.asarray(value, dtype=np.float64) * self.scale, dtype=jnp.float32)

    def to_preset(self, value):
        """Preset units, rounded to float32's 7 significant digits so that 5 degrees, stored
        as float32 radians, is written back as 5.0 rather than 4.99999985."""
        array = np.asarray(value, dtype=np.float64) / self.scale
        rounded = [float(f"{v:.7g}") for v in np.atleast_1d(array)]
        return rounded if self.size > 1 else rounded[0]

    def check(self, value, where: str):
        """The value as a float or tuple, or an InputError naming ``where``."""
        if self.size > 1:
            if not isinstance(value, (list, tuple)) or len(value) != self.size:
                raise InputError(f"{where}: expected {self.size} numbers, got {value!r}")
            items = value
        else:
            items = [value]
        for v in items:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{where}: expected a finite number, got {v!r}")
            if not self.lower <= v <= self.upper:
                raise InputError(f"{where}: {v!r} is outside [{self.lower}, {self.upper}]")
        return tuple(float(v) for v in items) if self.size > 1 else float(value)


def fields_from_values(controls: dict[str, Control], values: dict, where: str, base=None) -> dict:
    """Internal field values for ``controls`` from preset values; a missing key takes ``base``'s
    value (an object with those fields) or the default. Unknown keys are the caller's to reject."""
    fields = {}
    for name, control in controls.items():
        if name in values:
            fields[name] = control.to_internal(control.check(values[name], f"{where}: '{name}'"))
        elif base is not None:
            fields[name] = getattr(base, name)
        else:
            fields[name] = control.to_internal(control.default)
    return fields


def values_from_fields(controls: dict[str, Control], obj) -> dict:
    """The preset values (degrees, RGB lists) of ``controls`` read from ``obj``'s fields."""
    return {name: control.to_preset(getattr(obj, name)) for name, control in controls.items()}


def reject_unknown(values: dict, known, where: str):
    for key in values:
        if key not in known:
            raise InputError(f"{where}: unknown control '{key}'")
