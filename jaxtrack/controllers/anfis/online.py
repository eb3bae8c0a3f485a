"""Online adaptation of the ANFIS, per robot (eq. 22-24; docs/NNFZ.md).

Feedback-error learning inside the controller's ``apply``: the corrected SMC's command is
computed alongside as the teacher and the error is ``u_SMC - u_NNFZ``; recursive least
squares with forgetting factor on the consequents (:mod:`.rls`) and gradient descent on
the premises (eq. 22-23) with ``eta(k) = eta0 / (1 + beta sqrt(k))`` (eq. 24). The
command at step ``k`` uses the parameters BEFORE this step's update (the a-priori
output; the update takes effect from step ``k + 1``): the command is a genuine
prediction of the ANFIS and never a copy of the teacher's current output.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.anfis.layers import (
    _combine,
    _rule_inputs,
    normalized_grid_firing,
    regressor,
)
from jaxtrack.controllers.anfis.rls import rls_global_update, rls_local_update
from jaxtrack.controllers.anfis.rule_base import N_CHANNELS, Premise, RuleBase, _floor_widths

if TYPE_CHECKING:
    from jaxtrack.controllers.anfis.controller import NNFZParams

Array = jax.Array


def learning_rate(k: Array, eta0: Array, beta: Array) -> Array:
    """Eq. 24: ``eta(k) = eta0 / (1 + beta sqrt(k))``."""
    return eta0 / (1 + beta * jnp.sqrt(jnp.asarray(k, jnp.result_type(eta0, jnp.float32))))


@struct.dataclass
class NNFZState:
    """Per-robot adapting parameters: premises, consequents (4 arrays ``(2, R)``, one per
    coefficient), RLS covariances (local: 10 arrays ``(2, R)``, each rule's 4 x 4 packed,
    see :func:`.rls.rls_local_update`; global: ``(2, 4R, 4R)``) and the step count ``k``
    of eq. 24."""

    premise: Premise
    consequents: tuple[Array, ...]
    covariance: Any
    k: Array


def _marginal(grid: Array, axis: int) -> Array:
    """Sum of ``grid`` over every axis but ``axis``, as unrolled adds of slices (on the
    CPU backend, faster than a library reduction over these short axes:
    ``benchmarks/bench_anfis_variants.py``)."""
    for a in reversed(range(grid.ndim)):
        if a != axis:
            slices = [
                jax.lax.index_in_dim(grid, k, a, keepdims=False) for k in range(grid.shape[a])
            ]
            grid = functools.reduce(operator.add, slices)
    return grid


def _channel_premise_gradient(
    centres: Array,
    log_widths: Array,
    consequents: Sequence[Array],
    x_rule: Array,
    phi: Array,
    target: Array,
) -> tuple[Array, Array, Array, Array]:
    """One channel's output ``y``, ``wbar`` and the closed-form gradient of
    ``E = 1/2 (target - y)^2`` (eq. 23) with respect to its centres and log-widths.

    With ``y = sum_j wbar_j f_j`` and ``wbar = softmax(log w)``,
    ``dE/dlog w_j = -(target - y) wbar_j (f_j - y)``; ``dE/dlog mu_ik`` sums that over the
    rules whose input ``i`` uses MF ``k`` (a marginal of the grid), and
    ``dlog mu/dc = (x - c)/sigma^2``, ``dlog mu/dlog sigma = (x - c)^2/sigma^2``. Equal to
    ``jax.grad`` of the forward pass (tests/test_anfis.py) at a fraction of its cost."""
    inv_var = jnp.exp(-2 * log_widths)
    offset = x_rule[:, None] - centres
    log_mu = -0.5 * offset**2 * inv_var
    wbar = normalized_grid_firing(log_mu)
    f = _combine(consequents, phi)
    y = jnp.sum(wbar * f)
    g = (-(target - y) * wbar * (f - y)).reshape((centres.shape[1],) * centres.shape[0])
    d_log_mu = jnp.stack([_marginal(g, i) for i in range(centres.shape[0])])
    return y, wbar, d_log_mu * offset * inv_var, d_log_mu * offset**2 * inv_var


def premise_gradient(
    premise: Premise, consequents: Sequence[Array], x: Array, target: Array, rules: RuleBase
) -> tuple[Array, Array, Premise]:
    """All channels: ``(y (2,), wbar (2, R), dE/dpremise)`` for the online premise step
    (eq. 22-23), in closed form (see :func:`_channel_premise_gradient`)."""
    y, wbar, d_centres, d_log_widths = jax.vmap(
        _channel_premise_gradient, in_axes=(0, 0, 0, 0, None, 0)
    )(
        premise.centres,
        premise.log_widths,
        consequents,
        _rule_inputs(rules, x),
        regressor(x),
        target,
    )
    return y, wbar, Premise(centres=d_centres, log_widths=d_log_widths)


def consequent_step(
    params: NNFZParams,
    consequents: tuple[Array, ...],
    covariance: Any,
    wbar: Array,
    phi: Array,
    target: Array,
) -> tuple[tuple[Array, ...], Any]:
    """RLS with forgetting on the consequents (the premises fixed), in the form
    ``params.rls`` names: :func:`rls_local_update` or :func:`rls_global_update`."""
    if params.rls == "local":
        return rls_local_update(
            consequents, covariance, wbar, phi, target, params.forgetting, params.p_max
        )
    psi = (phi[None, :, None] * wbar[:, None, :]).reshape(N_CHANNELS, -1)
    update = functools.partial(rls_global_update, forgetting=params.forgetting, p_max=params.p_max)
    theta = jnp.stack(consequents, axis=1).reshape(N_CHANNELS, -1)
    theta, covariance = jax.vmap(update)(theta, covariance, psi, target)
    theta = theta.reshape(N_CHANNELS, 4, params.rules.n_rules)
    return tuple(theta[:, i] for i in range(4)), covariance


def premise_step(params: NNFZParams, premise: Premise, grad: Premise, k: Array) -> Premise:
    """Eq. 22 with the rate of eq. 24: ``premise -= eta(k) dE/dpremise``, widths floored."""
    eta = learning_rate(k, params.eta0, params.beta)
    return _floor_widths(jax.tree_util.tree_map(lambda p, g: p - eta * g, premise, grad))


def adapt_step(
    params: NNFZParams, state: NNFZState, x: Array, target: Array
) -> tuple[Array, NNFZState]:
    """One online step: the a-priori output ``y`` (2,) with the current parameters, then
    RLS on the consequents and ``premise -= eta(k) dE/dpremise`` (eq. 22-24) with
    ``E = 1/2 |target - y|^2``."""
    y, wbar, grad = premise_gradient(state.premise, state.consequents, x, target, params.rules)
    consequents, covariance = consequent_step(
        params, state.consequents, state.covariance, wbar, regressor(x), target
    )
    return y, NNFZState(
        premise=premise_step(params, state.premise, grad, state.k),
        consequents=consequents,
        covariance=covariance,
        k=state.k + 1,
    )
