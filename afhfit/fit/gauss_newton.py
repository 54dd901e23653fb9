"""Gauss-Newton-type solvers that linearise r only at the points they accept.

Optimistix's Levenberg-Marquardt and Dogleg (``optx.AbstractGaussNewton``) linearise r at every
trial point y + delta and then ask the trust region whether to keep it; a rejected point's
Jacobian is thrown away. The trust region's test needs only the loss at the trial point and the
model of the last accepted one,

    accept  <=>  0.5 |r(y + delta)|^2 - 0.5 |r(y)|^2  <=  c * (g^T delta + 0.5 |J delta|^2),

so here the trial point is rendered alone, and J is formed only once it has been accepted.
Image Jacobians are the cost of a fit (one render per parameter, against a render for r), and a
fit to images rejects 20-25% of its trial points (the trust region shrinks until a step fits),
so this saves about that share of the solver's time. The steps taken are Optimistix's own: the
same descent, search and termination test, fed the same numbers.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from optimistix._misc import cauchy_termination  # Optimistix's own termination test (pinned <0.2)


def linearise(fn, y, args, tags: frozenset) -> tuple[optx.FunctionInfo.ResidualJac, Any]:
    """r(y) with its Jacobian materialised, from one forward-mode pass (a custom JVP that forms J
    at once, as residuals.value does, forms it once for all n tangents), and fn's aux.

    Not Optimistix's jax.linearize: its FunctionLinearOperator holds a jaxpr that both branches
    of the lax.cond in ``step`` would have to share (Optimistix splices the old one in), and the
    descents' linear solves materialise J anyway, so a materialised J is the plain choice."""

    def residual_and_aux(x):
        residual, aux = fn(x, args)
        return residual, (residual, aux)

    jacobian, (residual, aux) = jax.jacfwd(residual_and_aux, has_aux=True)(y)
    operator = lx.PyTreeLinearOperator(jacobian, jax.eval_shape(lambda: residual), tags)
    return optx.FunctionInfo.ResidualJac(residual, operator), aux


class AcceptedPointState(eqx.Module):
    first_step: jax.Array
    y_eval: Any  # the trial point
    search_state: Any
    f_info: optx.FunctionInfo.ResidualJac  # r and J at the last accepted point
    aux: Any
    descent_state: Any
    terminate: jax.Array
    result: optx.RESULTS


class AcceptedPointLinearisation(optx.AbstractGaussNewton):
    """An ``optx.AbstractGaussNewton`` whose step forms J only at accepted points (module
    docstring); the concrete solvers below take their descent and search from Optimistix's."""

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        f_info_struct, _ = eqx.filter_eval_shape(linearise, fn, y, args, tags)
        zeros = lambda tree: jax.tree.map(lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), tree)
        return AcceptedPointState(
            first_step=jnp.array(True),
            y_eval=y,
            search_state=self.search.init(y, f_info_struct),
            f_info=zeros(f_info_struct),
            aux=zeros(aux_struct),
            descent_state=self.descent.init(y, f_info_struct),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
        )

    def step(self, fn, y, args, options, state: AcceptedPointState, tags):
        residual_eval, aux_eval = fn(state.y_eval, args)
        # the search reads the trial point's loss, and the Jacobian of the accepted one only
        trial = optx.FunctionInfo.ResidualJac(residual_eval, state.f_info.jac)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, trial, state.search_state
        )

        def accepted(descent_state):
            f_eval_info, _ = linearise(fn, state.y_eval, args, tags)
            descent_state = self.descent.query(state.y_eval, f_eval_info, descent_state)
            y_diff = jax.tree.map(jnp.subtract, state.y_eval, y)
            f_diff = jax.tree.map(jnp.subtract, residual_eval, state.f_info.residual)
            terminate = cauchy_termination(self.rtol, self.atol, self.norm, state.y_eval, y_diff, residual_eval, f_diff)
            return state.y_eval, f_eval_info, aux_eval, descent_state, terminate

        def rejected(descent_state):
            return y, state.f_info, state.aux, descent_state, jnp.array(False)

        y, f_info, aux, descent_state, terminate = jax.lax.cond(accept, accepted, rejected, state.descent_state)
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        result = optx.RESULTS.where(search_result == optx.RESULTS.successful, descent_result, search_result)
        state = AcceptedPointState(
            first_step=jnp.array(False),
            y_eval=jax.tree.map(jnp.add, y, y_descent),
            search_state=search_state,
            f_info=f_info,
            aux=aux,
            descent_state=descent_state,
            terminate=terminate,
            result=result,
        )
        return y, state, aux


class LevenbergMarquardt(AcceptedPointLinearisation, optx.LevenbergMarquardt):
    """``optx.LevenbergMarquardt`` (damped Newton descent, classical trust region on 1 / lambda),
    linearised at accepted points only."""

    __init__ = optx.LevenbergMarquardt.__init__


class Dogleg(AcceptedPointLinearisation, optx.Dogleg):
    """``optx.Dogleg`` (Newton and Cauchy points, classical trust region), linearised at accepted
    points only."""

    __init__ = optx.Dogleg.__init__
