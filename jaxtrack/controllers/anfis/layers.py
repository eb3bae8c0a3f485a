"""ANFIS layers 1-5 (eq. 18-21), forward pass for one sample.

* Layer 2, Gaussian memberships (eq. 18), in log space.
* Layer 3, product rules on the grid (eq. 19): ``log w_j = sum_i log mu_{i, j_i}``.
* Layer 4, normalisation (eq. 20) as ``softmax(log w)``: it subtracts the largest
  ``log w_j`` first, so the normalised strengths are finite and sum to one for ANY input,
  however far outside the membership ranges (where every ``w_j`` underflows to 0 and
  eq. 20 read literally would give 0/0).
* Layer 5, first-order TSK consequents (eq. 21),
  ``y_c = sum_j wbar_j (p_j0 + p_j1 x1 + p_j2 x2 + p_j3 x3)``, linear in all three
  scaled errors.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.controllers.anfis.rule_base import Premise, RuleBase

Array = jax.Array


def log_memberships(centres: Array, widths: Array, x: Array) -> Array:
    """Eq. 18 in log space: ``log mu_ij = -(x_i - c_ij)^2 / (2 sigma_ij^2)``, ``(n_in, n_mfs)``."""
    return -((x[:, None] - centres) ** 2) / (2 * widths**2)


def log_firing(log_mu: Array) -> Array:
    """Eq. 19 in log space on the grid: ``log w_j = sum_i log mu_{i, j_i}``, ``(n_mfs^n_in,)``
    with the first input's MF index varying slowest."""
    total = log_mu[0]
    for i in range(1, log_mu.shape[0]):
        total = (total[:, None] + log_mu[i][None, :]).reshape(-1)
    return total


def normalized_firing(log_w: Array) -> Array:
    """Eq. 20, ``wbar_j = w_j / sum_k w_k``, as ``softmax(log w)`` (finite for any input)."""
    return jax.nn.softmax(log_w)


def normalized_grid_firing(log_mu: Array) -> Array:
    """Eq. 19-20 on the grid in one pass: since ``log w_j = sum_i log mu_{i, j_i}``, the
    normalisation factorises, ``wbar_j = prod_i e_{i, j_i} / prod_i sum_k e_ik`` with
    ``e_ik = exp(log mu_ik - max_k log mu_ik)``. Equal to
    ``normalized_firing(log_firing(log_mu))`` to rounding and finite for any input, with
    ``n_in * n_mfs`` exponentials instead of ``n_mfs^n_in`` and no reduction over the
    grid (the max and sums over the few MFs unrolled: XLA's CPU backend runs library
    reductions over such short axes far slower)."""
    n_in, n_mfs = log_mu.shape
    peak = functools.reduce(jnp.maximum, [log_mu[:, k] for k in range(n_mfs)])
    e = jnp.exp(log_mu - peak[:, None])
    sums = [functools.reduce(operator.add, [e[i, k] for k in range(n_mfs)]) for i in range(n_in)]
    grid = e[0]
    for i in range(1, n_in):
        grid = (grid[:, None] * e[i][None, :]).reshape(-1)
    return grid / functools.reduce(operator.mul, sums)


def regressor(x: Array) -> Array:
    """``[1, x1, x2, x3]``: the inputs of each rule's linear consequent (eq. 21)."""
    return jnp.concatenate([jnp.ones((1,), x.dtype), x])


def _combine(coefficients: Array, phi: Array) -> Array:
    """``sum_i coefficients[i] phi[i]`` over the small leading axis, unrolled: XLA's CPU
    backend runs such tiny contractions far faster as fused adds than as dots."""
    total = coefficients[0] * phi[0]
    for i in range(1, phi.shape[0]):
        total = total + coefficients[i] * phi[i]
    return total


def channel_forward(
    centres: Array, log_widths: Array, consequents: Array, x_rule: Array, phi: Array
) -> tuple[Array, Array]:
    """One channel, eq. 18-21: ``x_rule`` are the inputs of its grid, ``phi`` the
    regressor, ``consequents`` ``(4, R)`` (coefficient-major). Returns ``(y, wbar)``."""
    wbar = normalized_firing(log_firing(log_memberships(centres, jnp.exp(log_widths), x_rule)))
    return jnp.sum(wbar * _combine(consequents, phi)), wbar


def _rule_inputs(rules: RuleBase, x: Array) -> Array:
    return x[np.asarray(rules.inputs)]


def anfis_forward(
    premise: Premise,
    consequents: Array | Sequence[Array],
    x: Array,
    rules: RuleBase,
    coefficient_axis: int | None = 1,
) -> tuple[Array, Array]:
    """All channels: scaled inputs ``x`` (3,) -> ``(y (2,), wbar (2, R))``. ``consequents``
    is ``(2, 4, R)``, or with ``coefficient_axis=None`` a tuple of 4 arrays ``(2, R)``
    (the adapting state's layout)."""
    if coefficient_axis is not None:
        consequents = tuple(jnp.moveaxis(consequents, coefficient_axis, 0))
    forward = jax.vmap(channel_forward, in_axes=(0, 0, 0, 0, None))
    return forward(
        premise.centres, premise.log_widths, consequents, _rule_inputs(rules, x), regressor(x)
    )
