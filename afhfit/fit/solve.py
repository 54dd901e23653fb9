"""The solvers and the loop that drives them one step at a time.

Least squares (Optimistix): Levenberg-Marquardt ("lm", the default), Gauss-Newton ("gn"),
Dogleg ("dogleg"), on the residual vector r(y); the trust-region two linearise r only at the
points they accept (gauss_newton.py). Minimisers on the loss 0.5 |r|^2: BFGS
("bfgs", Optimistix) and Adam ("adam", Optax through optx.OptaxMinimiser), the first-order
baseline.

The loop is Optimistix's own (solver.init, then solver.step and solver.terminate until done),
written in Python around a step compiled once per (solver, problem), so that every iteration can
print a progress line, be timed, be recorded for error-against-time plots, and be interrupted:
Ctrl-C ends the loop and keeps the best point so far. The per-scene data (fragments, geometry,
references) are the step's arguments, never constants folded into it, and the coarse-to-fine
stages differ only in the runtime level weights (residuals.py), so they share the compiled step.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

from . import gauss_newton
from .settings import FitSettings

LEAST_SQUARES = ("lm", "gn", "dogleg")
SOLVER_TITLES = {
    "lm": "Levenberg-Marquardt",
    "gn": "Gauss-Newton",
    "dogleg": "Dogleg",
    "bfgs": "BFGS",
    "adam": "Adam",
}


def make_solver(name: str, settings: FitSettings):
    """The Optimistix solver called ``name`` (settings.SOLVERS)."""
    rtol, atol = settings.rtol, settings.atol
    if name == "lm":
        return gauss_newton.LevenbergMarquardt(rtol, atol)
    if name == "gn":
        return optx.GaussNewton(rtol, atol)
    if name == "dogleg":
        return gauss_newton.Dogleg(rtol, atol)
    if name == "bfgs":
        return optx.BFGS(rtol, atol)
    if name == "adam":
        return optx.OptaxMinimiser(optax.adam(settings.learning_rate), rtol, atol)
    raise ValueError(f"unknown solver {name!r}")


def objective(name: str, residuals, loss_scale: float) -> Callable:
    """fn(y, args) -> (output, aux) as the solver wants it: r (with its chunked Jacobian) for
    least squares, 0.5 |r|^2 / loss_scale (differentiated in reverse mode) for the minimisers.

    The minimisers' first step is the gradient itself (BFGS starts from an identity Hessian), so
    their loss is divided by the number of residuals: a mean, whose gradient is a step of a few
    units of y rather than thousands.
    """
    if name in LEAST_SQUARES:
        return lambda y, args: (residuals.value(y, args), None)
    return lambda y, args: (0.5 * jnp.sum(jnp.square(residuals.plain(y, args))) / loss_scale, None)


def accepted_point(y_before, y_after, state):
    """The solver's last evaluated and accepted point and its loss 0.5 |r|^2.

    Gauss-Newton-type solvers and BFGS return the accepted point, and keep its residual or loss
    in ``state.f_info``; an Optax step returns the point after the update and the loss of the one
    before it.
    """
    if hasattr(state, "opt_state"):
        return y_before, state.f
    info = state.f_info
    if hasattr(info, "residual"):
        return y_after, 0.5 * jnp.sum(jnp.square(info.residual))
    return y_after, info.f


# ---------------------------------------------------------------- records


@dataclass
class Trace:
    """What one solver did: per iteration (solver seconds, loss, stage) and heldout error at intervals."""

    solver: str
    iterations: list[dict] = field(default_factory=list)  # {"iteration", "time", "loss", "stage", "step"}
    heldout: list[dict] = field(default_factory=list)  # {"time", "error", "appearance", "stage"}
    compile_seconds: float = 0.0
    interrupted: bool = False

    @property
    def seconds(self) -> float:
        return self.iterations[-1]["time"] if self.iterations else 0.0

    def to_dict(self) -> dict:
        return {
            "solver": self.solver,
            "iterations": self.iterations,
            "heldout": self.heldout,
            "compile_seconds": self.compile_seconds,
            "interrupted": self.interrupted,
        }


def progress_line(solver: str, stage: int, stages: int, iteration: int, loss: float, step: float, seconds: float) -> str:
    return (
        f"{solver:>6}  stage {stage + 1}/{stages}  it {iteration:4d}  loss {loss:.6e}  "
        f"step {step:.3e}  {seconds:7.2f} s"
    )


# ---------------------------------------------------------------- the compiled step


@dataclass
class CompiledSolver:
    """A solver's init and step, compiled once for one problem (residual function and data shapes)."""

    name: str
    init: Callable  # (y, args) -> dynamic state
    step: Callable  # (y, dynamic state, args) -> (y, dynamic state, done, point, loss)
    compile_seconds: float
    trust_region: bool  # whether the state's search_state.step_size is a trust region's (LM: 1 / lambda)


def compile_solver(name: str, settings: FitSettings, residuals, y0, args, loss_scale: float = 1.0) -> CompiledSolver:
    """Build and compile (ahead of time, so that no iteration is timed with a compilation in it)
    the solver's init and step for residuals(y, args); the step reports the loss 0.5 |r|^2
    whatever the solver minimises (objective)."""
    solver = make_solver(name, settings)
    loss_scale = 1.0 if name in LEAST_SQUARES else float(loss_scale)
    fn = objective(name, residuals, loss_scale)
    tags, options = frozenset(), {}
    started = time.perf_counter()
    f_struct, aux_struct = eqx.filter_eval_shape(fn, y0, args)
    state = solver.init(fn, y0, args, options, f_struct, aux_struct, tags)
    static_state = eqx.filter(state, eqx.is_array, inverse=True)

    def init(y, args):
        return eqx.filter(solver.init(fn, y, args, options, f_struct, aux_struct, tags), eqx.is_array)

    def step(y, dynamic, args):
        state = eqx.combine(dynamic, static_state)
        y_next, state, _ = solver.step(fn, y, args, options, state, tags)
        done, result = solver.terminate(fn, y_next, args, options, state, tags)
        point, loss = accepted_point(y, y_next, state)
        done = done | (result != optx.RESULTS.successful)
        return y_next, eqx.filter(state, eqx.is_array), done, point, loss * loss_scale

    dynamic = eqx.filter(state, eqx.is_array)
    init_compiled = jax.jit(init).lower(y0, args).compile()
    step_compiled = jax.jit(step).lower(y0, dynamic, args).compile()
    trust_region = isinstance(getattr(solver, "search", None), optx.ClassicalTrustRegion)
    return CompiledSolver(name, init_compiled, step_compiled, time.perf_counter() - started, trust_region)


# ---------------------------------------------------------------- the loop


@dataclass
class StageResult:
    y: np.ndarray  # the best accepted point of the stage
    loss: float
    steps: int
    interrupted: bool
    trust_region: jax.Array | None = None  # a trust-region solver's step size at the end


STALL_WINDOW = 5  # iterations over which a stage must still make progress
# The coarser stages only bring the fit into the finest one's basin, and an iteration costs the
# same at every stage (the Jacobian is the whole render's): they stall at this times rtol, or
# once their last STALL_WINDOW steps gained less than COARSE_STAGE_SHARE of what the stage has
# gained (the coarsest stage of the blond fit at 128x128 crept down 0.4% an iteration for 25
# iterations, 55 s, after it had gained 94% of its loss)
COARSE_STAGE_TOLERANCE = 10.0
COARSE_STAGE_SHARE = 0.01


def stalled(trace: Trace, stage: int, rtol: float, coarse: bool = False) -> bool:
    """The stage's loss fell by less than rtol (relative) over its last STALL_WINDOW accepted
    steps; a ``coarse`` stage's also by less than COARSE_STAGE_SHARE of its own gain so far.

    Optimistix's own test also asks the step in y to be small, which a fit to images that no
    control set matches exactly (noise, another groom) meets only after many steps that each
    gain almost nothing. A step is accepted where the solver's point moved: rejected ones (a
    trust region or a line search trying again) do not count, and accepted ones that leave the
    float32 loss unchanged do (telling them apart by the loss, a research fit of the blond set
    went on for 16 iterations, 340 s, after its loss stopped changing in the seventh digit).
    A stage that has made progress also stalls on STALL_WINDOW rejected steps in a row: its
    solver is then at a minimum that no step it allows improves on (the research fit's last
    stage rejected 13 in a row, 9 s each, before Optimistix ended it).
    """
    points = [point for point in trace.iterations if point["stage"] == stage]
    accepted = [point["loss"] for point in points if point["step"] > 0.0]
    if accepted and len(points) > STALL_WINDOW and all(point["step"] == 0.0 for point in points[-STALL_WINDOW:]):
        return True  # after progress, STALL_WINDOW rejections in a row (a trust region shrinks 4x at each)
    if len(accepted) <= STALL_WINDOW:
        return False
    gain = accepted[-STALL_WINDOW - 1] - accepted[-1]
    if coarse:
        return gain < max(COARSE_STAGE_TOLERANCE * rtol * abs(accepted[-1]),
                          COARSE_STAGE_SHARE * (points[0]["loss"] - accepted[-1]))
    return gain < rtol * abs(accepted[-1])


def run_stage(
    compiled: CompiledSolver,
    y0: np.ndarray,
    args,
    max_steps: int,
    stage: int,
    stages: int,
    trace: Trace,
    clock: "SolverClock",
    heldout: Callable | None = None,
    heldout_every: float = 0.0,
    progress=sys.stderr,
    rtol: float = 0.0,
    trust_region: jax.Array | None = None,
    coarse: bool = False,
) -> StageResult:
    """Iterate one stage from y0 until the solver stops, the loss stalls (:func:`stalled`),
    max_steps, a non-finite loss or Ctrl-C. ``trust_region``: the step size a trust-region
    solver starts with (default: the solver's own, 1); ``coarse``: a stage before the last."""
    y = jnp.asarray(y0)
    best_y, best_loss, steps = np.asarray(y0), math.inf, 0
    previous = np.asarray(y0)
    interrupted, dynamic = False, None
    try:
        dynamic = compiled.init(y, args)
        if compiled.trust_region and trust_region is not None:
            dynamic = eqx.tree_at(lambda state: state.search_state.step_size, dynamic, trust_region)
        for iteration in range(1, max_steps + 1):
            with clock.running():
                y, dynamic, done, point, loss = compiled.step(y, dynamic, args)
                loss = float(loss)
            steps = iteration
            if not math.isfinite(loss):
                break
            point = np.asarray(point)
            step = float(np.max(np.abs(point - previous), initial=0.0))
            previous = point
            if loss < best_loss:
                best_y, best_loss = point, loss
            trace.iterations.append({"iteration": len(trace.iterations) + 1, "time": clock.seconds, "loss": loss,
                                     "stage": stage, "step": step})
            if progress is not None:
                print(progress_line(compiled.name, stage, stages, iteration, loss, step, clock.seconds), file=progress, flush=True)
            if heldout is not None and heldout_every > 0 and clock.seconds - clock.last_heldout >= heldout_every:
                record_heldout(trace, heldout, best_y, clock, stage)
            if bool(done) or stalled(trace, stage, rtol, coarse):
                break
    except KeyboardInterrupt:
        interrupted = True
        trace.interrupted = True
        if progress is not None:
            print(f"{compiled.name:>6}  interrupted: keeping the best point so far (loss {best_loss:.6e})", file=progress, flush=True)
    if heldout is not None and not interrupted:
        record_heldout(trace, heldout, best_y, clock, stage)
    return StageResult(best_y, best_loss, steps, interrupted,
                       dynamic.search_state.step_size if compiled.trust_region and dynamic is not None else None)


def record_heldout(trace: Trace, heldout: Callable, y: np.ndarray, clock: "SolverClock", stage: int):
    """Heldout errors at y ({"error": relative RMSE, "appearance": 4x4 display RMSE}), recorded at
    the current solver time (their own cost is not counted)."""
    trace.heldout.append({"time": clock.seconds, **heldout(y), "stage": stage})
    clock.last_heldout = clock.seconds


class SolverClock:
    """Seconds spent inside solver steps only (not in heldout evaluations or printing)."""

    def __init__(self):
        self.seconds = 0.0
        self.last_heldout = 0.0

    @contextlib.contextmanager
    def running(self):
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds += time.perf_counter() - started


# ---------------------------------------------------------------- one solver on one problem


@dataclass
class Run:
    """One solver's fit: its best point, the loss there on the last stage reached, and its trace."""

    solver: str
    y: np.ndarray
    loss: float
    steps: int
    stages_done: int
    trace: Trace

    @property
    def complete(self) -> bool:
        return not self.trace.interrupted


def restart_points(y0: np.ndarray, restarts: int, seed: int) -> list[np.ndarray]:
    """y0 and ``restarts`` points around it, one unit of y (module docstring of params.py) apart."""
    rng = np.random.default_rng(seed)
    return [np.asarray(y0, np.float32)] + [
        (np.asarray(y0) + rng.normal(0.0, 1.0, np.shape(y0))).astype(np.float32) for _ in range(restarts)
    ]


def run_solver(problem, name: str, settings: FitSettings, progress=sys.stderr) -> Run:
    """Fit ``problem`` with solver ``name``: the coarsest stage from every start (restarts), the
    best of them through the finer stages, each from the point and the trust region the one
    before ended with. Ctrl-C stops it with the best point so far."""
    compiled = compile_solver(name, settings, problem.residuals, jnp.asarray(problem.y0), problem.args(0),
                              loss_scale=problem.data.levels[-1].index.shape[0])
    trace = Trace(name, compile_seconds=compiled.compile_seconds)
    clock = SolverClock()
    tracking = problem.tracking
    heldout = (lambda y: problem.split_errors(y, tracking)) if tracking is not None else None
    stages = len(problem.stages)

    def stage(index: int, y_start, trust_region=None):
        return run_stage(
            compiled, y_start, problem.args(index), settings.max_steps, index, stages, trace, clock,
            heldout, settings.heldout_every, progress,
            settings.rtol, trust_region, coarse=index < stages - 1,
        )

    best, steps = None, 0
    for y_start in restart_points(problem.y0, settings.restarts, settings.seed):
        result = stage(0, y_start)
        steps += result.steps
        if best is None or result.loss < best.loss:
            best = result
        if result.interrupted:
            break
    done = 1
    while done < stages and not best.interrupted:
        # a finer stage goes on with the trust region the coarser one ended with: from the
        # solver's own start, Levenberg-Marquardt rejected its first 3-4 steps in every stage
        best = stage(done, best.y, best.trust_region)
        steps += best.steps
        done += 1
    return Run(name, best.y, best.loss, steps, done, trace)


def best_run(runs: list[Run]) -> Run:
    """The run with the lowest final loss among those that finished (else the interrupted one)."""
    finished = [run for run in runs if run.complete]
    return min(finished or runs, key=lambda run: run.loss)


def enable_compilation_cache(path: str | None = None) -> None:
    """Keep compiled solver steps on disk (JAX's persistent cache), so that fitting a scene of
    the same shape again skips the compilation (seconds to tens of seconds on a CPU).

    The folder is ``path``, else $AFHFIT_JAX_CACHE, else ~/.cache/afhfit/jax; $AFHFIT_JAX_CACHE=""
    turns it off. A cache that JAX was already given is left alone.
    """
    import os

    if jax.config.jax_compilation_cache_dir:
        return
    folder = path if path is not None else os.environ.get("AFHFIT_JAX_CACHE", os.path.expanduser("~/.cache/afhfit/jax"))
    if folder:
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
