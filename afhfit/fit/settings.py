"""The scene file's ``[fit]`` table -> validated :class:`FitSettings`.

Every key has a default, so a scene without ``[fit]`` fits with the settings below; an unknown
key is an error that names it (through :func:`afhfit.scene.read_table`).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError
from ..scene import Scene, read_table

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")


@dataclass(frozen=True)
class FitSettings:
    """How a fit runs. See afhfit/fit/residuals.py and solve.py for what each setting does."""

    solver: str = "lm"  # one of SOLVERS; `afhfit fit --solver a,b` overrides it
    freeze: tuple[str, ...] = ()  # controls kept at their start values, by preset name
    start: str | None = None  # a preset file (relative to the scene) to start from; default: shader defaults
    levels: int = 3  # image pyramid levels, each half the resolution of the one below
    pixels: int = 2048  # hair pixels per light that the fit compares (whole blocks, fixed at random); 0: all
    max_steps: int = 40  # solver iterations per pyramid stage
    rtol: float = 1e-3  # stop a stage when the loss falls less than this (relative) in 5 iterations
    atol: float = 1e-6
    epsilon: float = 0.01  # sqrt(eps + x) residuals: eps as a fraction of the mean reference value
    mask_threshold: float = 0.01  # references without alpha: hair where luminance > this x its 99th percentile
    restarts: int = 0  # extra random starts, compared on the coarsest level
    seed: int = 0  # for the restarts
    learning_rate: float = 0.05  # adam only, in unconstrained units per step
    heldout_every: float = 2.0  # seconds of solver time between heldout evaluations (0: never)


def fit_settings(scene: Scene) -> FitSettings:
    """Validate ``scene.fit`` (the raw ``[fit]`` table); errors name the file and the key."""
    where = f"{scene.path if scene.path is not None else 'scene'}: [fit]"
    table = dict(scene.fit)
    freeze = _names(table.get("freeze", []), f"{where}.freeze")
    settings = read_table(FitSettings, table, where, freeze=freeze)
    if settings.solver not in SOLVERS:
        raise InputError(f"{where}.solver: expected one of {', '.join(SOLVERS)}, got {settings.solver!r}")
    _at_least(settings.levels, 1, f"{where}.levels")
    _at_least(settings.max_steps, 1, f"{where}.max_steps")
    _at_least(settings.restarts, 0, f"{where}.restarts")
    _at_least(settings.pixels, 0, f"{where}.pixels")
    for key in ("rtol", "atol", "epsilon", "learning_rate"):
        if not getattr(settings, key) > 0:
            raise InputError(f"{where}.{key}: must be positive, got {getattr(settings, key)!r}")
    if not 0 <= settings.mask_threshold < 1:
        raise InputError(f"{where}.mask_threshold: must be in [0, 1), got {settings.mask_threshold!r}")
    if settings.heldout_every < 0:
        raise InputError(f"{where}.heldout_every: must not be negative, got {settings.heldout_every!r}")
    return settings


def solver_names(text: str | None, settings: FitSettings, where: str = "--solver") -> tuple[str, ...]:
    """``"lm,bfgs"`` -> ("lm", "bfgs"); None -> the scene's solver."""
    if text is None:
        return (settings.solver,)
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if not names:
        raise InputError(f"{where}: expected solver names, got {text!r}")
    for name in names:
        if name not in SOLVERS:
            raise InputError(f"{where}: unknown solver '{name}' (known: {', '.join(SOLVERS)})")
    if len(set(names)) != len(names):
        raise InputError(f"{where}: a solver is named twice in {text!r}")
    return names


def _names(value, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise InputError(f"{where}: expected a list of control names, got {value!r}")
    return tuple(value)


def _at_least(value: int, lowest: int, where: str):
    if value < lowest:
        raise InputError(f"{where}: must be at least {lowest}, got {value!r}")
