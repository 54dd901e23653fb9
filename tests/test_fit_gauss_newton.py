"""The trust-region solvers that linearise only at accepted points take Optimistix's steps."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from afhfit.fit import gauss_newton

Y0 = jnp.array([-2.0, -3.0, 2.0])


def rosenbrock(y, args):
    """Residuals of the extended Rosenbrock valley: a trust region rejects steps along it."""
    return jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0], 3.0 * (y[2] - y[1])]), None


def iterates(solver, fn, steps=40):
    """The accepted point and the trust region's step size after each of ``steps`` steps."""
    f_struct, aux_struct = eqx.filter_eval_shape(fn, Y0, None)
    state = solver.init(fn, Y0, None, {}, f_struct, aux_struct, frozenset())
    step = eqx.filter_jit(lambda y, state: solver.step(fn, y, None, {}, state, frozenset()))
    y, points, sizes = Y0, [], []
    for _ in range(steps):
        y, state, _ = step(y, state)
        points.append(np.asarray(y))
        sizes.append(float(state.search_state.step_size))
    return np.stack(points), np.asarray(sizes)


@pytest.mark.parametrize("ours, theirs", [
    (gauss_newton.LevenbergMarquardt(1e-8, 1e-10), optx.LevenbergMarquardt(1e-8, 1e-10)),
    (gauss_newton.Dogleg(1e-8, 1e-10), optx.Dogleg(1e-8, 1e-10)),
])
def test_the_steps_are_optimistix_own(ours, theirs):
    (mine, _), (reference, sizes) = iterates(ours, rosenbrock), iterates(theirs, rosenbrock)
    assert np.any(np.diff(sizes) < 0)  # the valley makes the trust region reject trial points
    np.testing.assert_allclose(mine, reference, atol=1e-4)
    np.testing.assert_allclose(mine[-1], [1.0, 1.0, 1.0], atol=1e-4)


def test_the_jacobian_is_formed_at_accepted_points_only():
    linearisations = []

    @jax.custom_jvp
    def counted(y, args):
        return rosenbrock(y, args)[0]

    @counted.defjvp
    def counted_jvp(primals, tangents):
        jax.debug.callback(lambda: linearisations.append(1))
        y, args = primals
        return counted(y, args), jax.jacfwd(lambda x: rosenbrock(x, args)[0])(y) @ tangents[0]

    fn = lambda y, args: (counted(y, args), None)
    _, sizes = iterates(gauss_newton.LevenbergMarquardt(1e-8, 1e-10), fn, steps=30)
    jax.effects_barrier()
    rejected = int(np.sum(np.diff(sizes) < 0))  # a rejection shrinks the trust region (the first step accepts y0)
    assert rejected > 0
    assert len(linearisations) == len(sizes) - rejected
