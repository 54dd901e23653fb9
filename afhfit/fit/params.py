"""Shader parameters <-> one unconstrained vector y: the only place where controls are positional.

The solvers move freely in y in R^n; every y maps to parameters inside every control's bounds
(the shaders' CONTROLS tables), so no solver needs constraints. The map is a list of *blocks*,
each turning a few coordinates of y into one or two controls. With s the logistic function:

==========================================  =====================================================
control (bounds)                            coordinates -> value
==========================================  =====================================================
angle in [lo, hi], lo < 0 (shifts)          x = lo + (hi - lo) s(v / c), c = (hi - lo) / (4 k):
                                            dx/dv = k = 2 degrees at the centre of the range
angle or number in [lo, hi], lo > 0         log x on [log lo, log hi] as above with k = 1: one
(widths)                                    unit of v is a factor e in width near the centre
angle in [0, hi] (added spreads)            x = |hi tanh(k v / hi)|, k = 2 degrees: 0 is an
                                            interior point (v = 0), where s would need v = -inf
number in [0, hi] (intensities)             x = hi s(v): d log x / dv = 1 - x / hi, so v is a
                                            log intensity over the whole practical range
number in [lo, hi], lo < 0                  as shifts, with k = (hi - lo) / 20
colour in [0, 1]^3                          C_k = s(u_k): u is log C where C is small and
                                            -log(1 - C) where it is near 1 (an albedo's absorption);
                                            other RGB bounds [0, hi]: hi s(u_k), a log value
range [a, b] in [lo, hi], a <= b            a as a shift; b = a + (hi - a) s(v_2 / c)
colour C and intensity I seen only as       P_k = C_k I = hi s(w_k) per channel (3 coordinates,
their product C I                           not 4); C = P / max(P), I = max(P)
... and C also an albedo                    P as above and the level m = max C = s(u):
                                            C = m P / max(P), I = max(P) / m
==========================================  =====================================================

Colour x intensity. A colour and an intensity that reach the image only as the product C I (the
F.S. and B.S. adjusts; the AFC lobes when multiple scattering is off) are one degree of freedom
per channel, not two, so they are fitted as the product (its logarithm, in effect): the colour is
written with its largest channel at 1 and the intensity carries the brightness, as an artist
would write them. When multiple scattering is on, an AFC lobe colour also acts alone, as an
albedo of the normalised f'_s (eq. 13 divides the intensities out), so colour and intensity are
both identified; they are then fitted as the product (3 coordinates, well determined by the
single scattering) and the albedo level max_k C_k (1 coordinate, seen only through the much
dimmer multiple scattering). That keeps the weak direction on one coordinate, where the
identifiability report names it, instead of spreading it over all four.

Start values on a bound (an intensity of 0, a white colour) are moved a margin inside it, where
the map is invertible and its derivative is not zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..shading.controls import Control

SHIFT_STEP_DEG = 2.0  # one unit of y moves a shift (or a spread) about this many degrees
MARGIN = 1e-6  # start values are kept this fraction of their range inside the bounds
COLOUR_MARGIN = 1e-3  # colours: kept in [0.001, 0.999], where a logit has a usable slope
CHANNELS = ("r", "g", "b")

# Nested parameter tables and the prefix of their controls' preset names: the AFC's single
# scattering set is written at the top level; its unlinked multiple-scattering set under
# "multiple_scattering" (CONTRACT.md, "Preset file").
NESTED_PREFIX = {"single": "", "multiple": "multiple_scattering."}


# ---------------------------------------------------------------- where each control lives


@dataclass(frozen=True)
class Slot:
    """A control's preset name, its attribute path in the params pytree and its Control."""

    name: str
    path: tuple[str, ...]
    control: Control

    def get(self, params):
        for attribute in self.path:
            params = getattr(params, attribute)
        return params


def control_slots(params) -> dict[str, Slot]:
    """Every control of a params pytree (Modules with a CONTROLS table, nested), by preset name."""
    slots: dict[str, Slot] = {}

    def visit(module, path: tuple[str, ...], prefix: str):
        controls = getattr(type(module), "CONTROLS", {})
        for f in module.__dataclass_fields__:
            value = getattr(module, f)
            if f in controls:
                slots[prefix + f] = Slot(prefix + f, path + (f,), controls[f])
            elif isinstance(value, eqx.Module) and hasattr(type(value), "CONTROLS"):
                visit(value, path + (f,), prefix + NESTED_PREFIX.get(f, f"{f}."))

    visit(params, (), "")
    return slots


def with_controls(params, slots: dict[str, Slot], values: dict[str, Any]):
    """``params`` with the named controls replaced by ``values`` (internal units; traceable)."""
    names = list(values)
    if not names:
        return params
    return eqx.tree_at(
        lambda p: [slots[n].get(p) for n in names],
        params,
        [jnp.asarray(values[n], dtype=jnp.result_type(slots[n].get(params))) for n in names],
    )


def float32_bounds(control: Control) -> tuple[np.float32, np.float32]:
    """The control's bounds in internal float32 units, rounded inward: a value between them
    converts back to preset units (degrees) within [lower, upper], which a preset file checks."""

    def inward(bound: float, toward: float) -> np.float32:
        value = np.float32(bound * control.scale)
        while not control.lower <= float(value) / control.scale <= control.upper:
            value = np.nextafter(value, np.float32(toward * control.scale))
        return value

    return inward(control.lower, control.upper), inward(control.upper, control.lower)


# ---------------------------------------------------------------- one-dimensional maps


def _logit(t):
    return np.log(t) - np.log1p(-t)


@dataclass(frozen=True)
class Logistic:
    """x = lower + (upper - lower) s(v / c), c = (upper - lower) / (4 step): dx/dv = step at the centre."""

    lower: float
    upper: float
    step: float
    margin: float = MARGIN

    @property
    def c(self) -> float:
        return (self.upper - self.lower) / (4.0 * self.step)

    def value(self, v):
        return self.lower + (self.upper - self.lower) * jax.nn.sigmoid(v / self.c)

    def coordinate(self, x) -> np.ndarray:
        t = (np.asarray(x, np.float64) - self.lower) / (self.upper - self.lower)
        return self.c * _logit(np.clip(t, self.margin, 1.0 - self.margin))


@dataclass(frozen=True)
class LogLogistic:
    """log x = Logistic(log lower, log upper, step 1): v is a log value near the centre of the range."""

    lower: float
    upper: float

    @property
    def _log(self) -> Logistic:
        return Logistic(math.log(self.lower), math.log(self.upper), 1.0)

    def value(self, v):
        return jnp.exp(self._log.value(v))

    def coordinate(self, x) -> np.ndarray:
        return self._log.coordinate(np.log(np.asarray(x, np.float64)))


@dataclass(frozen=True)
class Magnitude:
    """x = |upper tanh(step v / upper)| in [0, upper]: zero is the interior point v = 0."""

    upper: float
    step: float

    def value(self, v):
        return jnp.abs(self.upper * jnp.tanh(self.step * v / self.upper))

    def coordinate(self, x) -> np.ndarray:
        # start a step away from 0, where |tanh| has a slope and the control can move
        t = np.clip(np.asarray(x, np.float64) / self.upper, math.tanh(self.step / self.upper), 1.0 - MARGIN)
        return self.upper * np.arctanh(t) / self.step


def scalar_map(control: Control):
    """The map of a one-number control, chosen by its unit and bounds (module docstring table)."""
    lower, upper = control.lower * control.scale, control.upper * control.scale
    step = math.radians(SHIFT_STEP_DEG)
    if control.unit == "deg" and lower < 0:
        return Logistic(lower, upper, step)
    if lower > 0:
        return LogLogistic(lower, upper)
    if control.unit == "deg":  # lower == 0: an added spread, which may well be zero
        return Magnitude(upper, step)
    if lower == 0:
        return Logistic(0.0, upper, upper / 4.0)  # x = upper s(v)
    return Logistic(lower, upper, (upper - lower) / 20.0)


# ---------------------------------------------------------------- blocks of coordinates


@dataclass(frozen=True)
class Scalar:
    """One control, one coordinate."""

    name: str
    map: Any

    @property
    def controls(self) -> tuple[str, ...]:
        return (self.name,)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return (self.name,)

    def values(self, y):
        return {self.name: self.map.value(y[0])}

    def coordinates(self, values) -> np.ndarray:
        return np.atleast_1d(self.map.coordinate(values[self.name]))


@dataclass(frozen=True)
class Colour:
    """An RGB triple in [lower, upper]^3, x = lower + (upper - lower) s(u) per channel (for a
    colour in [0, 1]: one logit per channel)."""

    name: str
    lower: float = 0.0
    upper: float = 1.0

    @property
    def map(self) -> Logistic:
        return Logistic(self.lower, self.upper, (self.upper - self.lower) / 4.0, COLOUR_MARGIN)

    @property
    def controls(self) -> tuple[str, ...]:
        return (self.name,)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(f"{self.name}[{c}]" for c in CHANNELS)

    def values(self, y):
        return {self.name: self.map.value(y)}

    def coordinates(self, values) -> np.ndarray:
        return self.map.coordinate(values[self.name])


@dataclass(frozen=True)
class Range:
    """An ordered pair [a, b] within [lower, upper]: a as a shift, b - a a share of what is left."""

    name: str
    lower: float
    upper: float
    step: float

    @property
    def controls(self) -> tuple[str, ...]:
        return (self.name,)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return (f"{self.name}[min]", f"{self.name}[max-min]")

    def _first(self) -> Logistic:
        return Logistic(self.lower, self.upper, self.step)

    def values(self, y):
        a = self._first().value(y[0])
        b = a + (self.upper - a) * jax.nn.sigmoid(y[1] / self._first().c)
        return {self.name: jnp.stack([a, b])}

    def coordinates(self, values) -> np.ndarray:
        a, b = np.asarray(values[self.name], np.float64)
        first = self._first()
        v_a = first.coordinate(a)
        a = first.lower + (first.upper - first.lower) / (1.0 + np.exp(-v_a / first.c))  # the a that v_a gives
        share = (b - a) / (self.upper - a)
        return np.array([v_a, first.c * _logit(np.clip(share, MARGIN, 1.0 - MARGIN))])


@dataclass(frozen=True)
class Product:
    """A colour and an intensity seen only as P = C I: P_k = upper s(w_k), C = P / max P, I = max P."""

    colour: str
    intensity: str
    upper: float

    @property
    def controls(self) -> tuple[str, ...]:
        return (self.colour, self.intensity)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(f"{self.colour}*{self.intensity.rsplit('_', 1)[0]}[{c}]" for c in CHANNELS)

    def _map(self) -> Logistic:
        return Logistic(0.0, self.upper, self.upper / 4.0)

    def values(self, y):
        product = self._map().value(y)
        intensity = jnp.max(product)
        return {self.colour: product / intensity, self.intensity: intensity}

    def coordinates(self, values) -> np.ndarray:
        product = np.asarray(values[self.colour], np.float64) * float(values[self.intensity])
        return self._map().coordinate(product)


@dataclass(frozen=True)
class AlbedoProduct:
    """A colour that is also an albedo, with its intensity: the product P = C I, which the single
    scattering sees, and the albedo level m = max_k C_k, which only the multiple scattering sees.

    P_k = upper s(w_k), m = s(u); C = m P / max P, I = max P / m.
    """

    colour: str
    intensity: str
    upper: float

    @property
    def controls(self) -> tuple[str, ...]:
        return (self.colour, self.intensity)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return Product(self.colour, self.intensity, self.upper).coordinate_names + (f"{self.colour}[level]",)

    def _level(self) -> Logistic:
        return Logistic(0.0, 1.0, 0.25, COLOUR_MARGIN)

    def values(self, y):
        product = Product(self.colour, self.intensity, self.upper)._map().value(y[:3])
        level, top = self._level().value(y[3]), jnp.max(product)
        return {self.colour: level * product / top, self.intensity: top / level}

    def coordinates(self, values) -> np.ndarray:
        colour = np.asarray(values[self.colour], np.float64)
        product = Product(self.colour, self.intensity, self.upper).coordinates(values)
        return np.append(product, self._level().coordinate(colour.max()))


def block_for(slot: Slot):
    """The block of a control fitted on its own."""
    control = slot.control
    if control.unit == "rgb":
        return Colour(slot.name, control.lower, control.upper)
    if control.size == 2:
        return Range(slot.name, control.lower * control.scale, control.upper * control.scale, math.radians(SHIFT_STEP_DEG))
    return Scalar(slot.name, scalar_map(control))


# ---------------------------------------------------------------- the whole map


@dataclass(frozen=True)
class Parametrisation:
    """The free controls of a params pytree as coordinates of one vector y.

    ``base`` holds every control's value: the frozen ones stay as they are, the free ones are
    overwritten from y by :meth:`params`.
    """

    base: Any
    slots: dict[str, Slot]
    blocks: tuple[Any, ...]

    @property
    def free(self) -> frozenset[str]:
        return frozenset(name for block in self.blocks for name in block.controls)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(name for block in self.blocks for name in block.coordinate_names)

    @property
    def size(self) -> int:
        return len(self.coordinate_names)

    def _spans(self):
        start = 0
        for block in self.blocks:
            yield block, start, start + len(block.coordinate_names)
            start += len(block.coordinate_names)

    def params(self, y):
        """The params pytree at y (traceable): every bound holds whatever y is."""
        values = {}
        for block, start, stop in self._spans():
            values.update(block.values(y[start:stop]))
        values = {name: jnp.clip(value, *float32_bounds(self.slots[name].control)) for name, value in values.items()}
        return with_controls(self.base, self.slots, values)

    def coordinates(self, params) -> np.ndarray:
        """y for ``params`` (free controls outside their bounds' margin are moved inside it)."""
        values = {name: np.asarray(slot.get(params)) for name, slot in self.slots.items()}
        parts = [block.coordinates(values) for block, _, _ in self._spans()]
        return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)

    @property
    def value_names(self) -> tuple[str, ...]:
        """Names of the entries of :meth:`preset_values`: one per number of each free control."""
        names = []
        for name in sorted(self.free, key=list(self.slots).index):
            control = self.slots[name].control
            if control.unit == "rgb":
                names += [f"{name}[{c}]" for c in CHANNELS]
            elif control.size == 2:
                names += [f"{name}[min]", f"{name}[max]"]
            else:
                names.append(name)
        return tuple(names)

    def preset_values(self, y):
        """The free controls at y as one vector in preset units (degrees, RGB), in value_names
        order (traceable: its Jacobian in y carries standard errors from y to the controls)."""
        params = self.params(y)
        parts = []
        for name in sorted(self.free, key=list(self.slots).index):
            slot = self.slots[name]
            parts.append(jnp.ravel(slot.get(params)) / slot.control.scale)
        return jnp.concatenate(parts) if parts else jnp.zeros(0)


def free_controls(params, freeze, where: str = "[fit].freeze") -> frozenset[str]:
    """Every control of ``params`` but the frozen ones; an unknown name is an InputError.

    The unlinked multiple-scattering set (if the start preset has one) is always kept: it is an
    art-direction override that the images cannot tell apart from the single-scattering set.
    """
    slots = control_slots(params)
    for name in freeze:
        if name not in slots:
            raise InputError(f"{where}: unknown control '{name}' (known: {', '.join(slots)})")
    return frozenset(n for n in slots if n not in freeze and not n.startswith(NESTED_PREFIX["multiple"]))


def albedo_colours(shader) -> frozenset[str]:
    """Colours that also reach the image on their own, not only times their intensity: the AFC
    lobe colours when the shader computes multiple scattering for that lobe (eq. 13)."""
    return frozenset(f"{lobe}_color" for lobe in getattr(shader, "multiple", ()) if lobe in ("r", "tt", "trt"))


def parametrisation(params, free: frozenset[str], shader) -> Parametrisation:
    """The map for the ``free`` controls of ``params``, as evaluated by ``shader``."""
    slots = control_slots(params)
    albedos = albedo_colours(shader)
    blocks, paired = [], set()
    for name in slots:
        if name not in free or name in paired:
            continue
        stem = name.removesuffix("_color") if name.endswith("_color") else name.removesuffix("_intensity")
        colour, intensity = f"{stem}_color", f"{stem}_intensity"
        if colour in free and intensity in free and name in (colour, intensity):
            pair = AlbedoProduct if colour in albedos else Product
            blocks.append(pair(colour, intensity, slots[intensity].control.upper))
            paired.update((colour, intensity))
        else:
            blocks.append(block_for(slots[name]))
    return Parametrisation(params, slots, tuple(blocks))


def brightness_controls(params) -> tuple[str, ...]:
    """The intensities that, scaled together, scale the whole image: an overall ``intensity``
    and every X_intensity with an X_color beside it. (For the AFC: the lobes scale the single
    scattering, the F.S. and B.S. adjusts the multiple scattering, whose normalised f'_s does not
    see the lobes' scale; glint_intensity is relative to TRT and stays.)"""
    slots = control_slots(params)
    return tuple(
        n for n in slots
        if n == "intensity" or (n.endswith("_intensity") and n.removesuffix("_intensity") + "_color" in slots)
    )


def scaled_brightness(params, scale: float):
    """``params`` with every brightness control (brightness_controls) times ``scale``, within bounds."""
    slots = control_slots(params)
    values = {}
    for name in brightness_controls(params):
        control = slots[name].control
        values[name] = np.clip(np.asarray(slots[name].get(params)) * scale, control.lower, control.upper)
    return with_controls(params, slots, values)
