"""When a solver stage stops: the loss stalls over accepted steps, rejected ones do not count."""

from afhfit.fit.solve import Trace, stalled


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
    assert not stalled(trace_of(*(start + [(3690.0, 0.0)] * 10)), 0, 1e-3)
    progress = start + [(1803.0, 0.2), (1191.0, 0.1), (1039.0, 0.1), (1002.0, 0.05)]
    assert not stalled(trace_of(*progress), 0, 1e-3)
