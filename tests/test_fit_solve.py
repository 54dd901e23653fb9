"""When a solver stage stops: the loss stalls over accepted steps, rejected ones do not count."""

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from afhfit.fit.settings import FitSettings
from afhfit.fit.solve import SolverClock, Trace, compile_solver, run_stage, stalled


def trace_of(*points):
    trace = Trace("lm")
    trace.iterations = [{"iteration": k + 1, "time": float(k), "loss": loss, "stage": 0, "step": step}
                        for k, (loss, step) in enumerate(points)]
    return trace


def test_a_stage_stalls_on_accepted_steps_that_gain_nothing():
    # the loss stops changing in float32 while the solver still takes (tiny) accepted steps
    converging = [(879.4, 0.0), (668.3, 0.3), (665.76, 0.07), (665.70, 0.03), (665.6985, 5e-3), (665.6982, 1e-3)]
    assert not stalled(trace_of(*converging), 0, 1e-3)
    flat = converging + [(665.6981, 4e-4), (665.6981, 1e-4)]
    assert stalled(trace_of(*flat), 0, 1e-3)


def test_rejected_steps_do_not_stall_a_stage():
    # a trust region shrinking at the start: the point does not move, the loss stays
    start = [(9278.0, 0.0)] * 6 + [(5043.0, 0.4), (3690.0, 0.3)]
    assert not stalled(trace_of(*start), 0, 1e-3)
    assert not stalled(trace_of(*(start + [(3690.0, 0.0)] * 4)), 0, 1e-3)  # fewer than STALL_WINDOW in a row
    progress = start + [(1803.0, 0.2), (1191.0, 0.1), (1039.0, 0.1), (1002.0, 0.05)]
    assert not stalled(trace_of(*progress), 0, 1e-3)


def test_a_stage_starts_from_the_trust_region_it_is_given():
    # r = y - 3 from y = 0, J = I: Levenberg-Marquardt's first step is 3 / (1 + lambda), lambda = 1 / step size
    residuals = SimpleNamespace(value=lambda y, args: y - 3.0)
    compiled = compile_solver("lm", FitSettings(), residuals, jnp.zeros(1), None)
    assert compiled.trust_region

    def first_step(trust_region):
        trace = Trace("lm")
        result = run_stage(compiled, np.zeros(1, np.float32), None, 2, 0, 1, trace, SolverClock(),
                           progress=None, trust_region=trust_region)
        return trace.iterations[-1]["step"], result.trust_region

    default_step, size = first_step(None)
    damped_step, _ = first_step(jnp.asarray(1e-3, jnp.float32))
    assert default_step == pytest.approx(1.5, rel=1e-4)
    assert damped_step == pytest.approx(3.0 / 1001.0, rel=1e-3)
    assert np.shape(size) == () and float(size) > 0.0


def test_rejections_in_a_row_after_progress_stall_a_stage():
    converged = [(879.4, 0.0), (668.3, 0.3), (665.76, 0.07)] + [(665.76, 0.0)] * 4
    assert not stalled(trace_of(*converged), 0, 1e-3)
    assert stalled(trace_of(*(converged + [(665.76, 0.0)])), 0, 1e-3)


def test_a_coarse_stage_stalls_once_its_gains_are_small_against_its_progress():
    # the coarsest stage of a fit: a big drop, then a creep of 0.4% an iteration (> 10 rtol over
    # the window), which only the last stage should spend its iterations on
    creeping = [(7164.0, 0.0), (4961.0, 2.9), (1707.0, 1.8), (474.0, 0.9)] + [
        (440.0 * 0.996**k, 0.2) for k in range(6)]
    assert stalled(trace_of(*creeping), 0, 1e-3, coarse=True)
    assert not stalled(trace_of(*creeping), 0, 1e-3)
    assert not stalled(trace_of(*creeping[:-2]), 0, 1e-3, coarse=True)  # the window still holds a big step
