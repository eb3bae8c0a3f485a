"""The online step of the adapting NNFZ (:func:`jaxtrack.controllers.anfis.adapt_step`,
eq. 22-24) equals a plain reference copy of its maths to float32 rounding, on random
states and inputs, for both rule bases and both RLS forms.

:func:`reference_adapt_step` is that reference: the forward pass with a softmax over the
whole grid (eq. 18-21), the closed-form premise gradient of eq. 23 from the per-rule
``dE/dlog w_j``, local RLS with forgetting and the trace bound (the global form is the
package's), and eq. 22 with the rate of eq. 24. ``benchmarks/bench_nnfz_step.py`` times
it against the package's step.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.controllers import anfis
from jaxtrack.controllers.anfis.rls import PACKED


def _index(i: int, j: int) -> int:
    return PACKED.index((min(i, j), max(i, j)))


def _combine(coefficients, phi):
    return sum(coefficients[i] * phi[i] for i in range(4))


def _marginal(grid, axis):
    """Sum of ``grid`` over every axis but ``axis``, as unrolled adds of slices."""
    for a in reversed(range(grid.ndim)):
        if a != axis:
            grid = sum(
                jax.lax.index_in_dim(grid, k, a, keepdims=False) for k in range(grid.shape[a])
            )
    return grid


def _reference_channel(centres, log_widths, consequents, x_rule, phi, target):
    """One channel: ``y``, ``wbar`` (a softmax over the whole grid, eq. 18-20) and
    ``dE/dcentres``, ``dE/dlog widths`` from ``dE/dlog w_j = -(target - y) wbar_j (f_j - y)``
    summed over the rules that use each MF (eq. 23)."""
    inv_var = jnp.exp(-2 * log_widths)
    offset = x_rule[:, None] - centres
    log_mu = -0.5 * offset**2 * inv_var
    log_w = log_mu[0]
    for i in range(1, log_mu.shape[0]):
        log_w = (log_w[:, None] + log_mu[i][None, :]).reshape(-1)
    wbar = jax.nn.softmax(log_w)
    f = _combine(consequents, phi)
    y = jnp.sum(wbar * f)
    n_in, n_mfs = centres.shape
    g = (-(target - y) * wbar * (f - y)).reshape((n_mfs,) * n_in)
    d_log_mu = jnp.stack([_marginal(g, i) for i in range(n_in)])
    return y, wbar, d_log_mu * offset * inv_var, d_log_mu * offset**2 * inv_var


def _reference_local_rls(consequents, p, wbar, phi, target, forgetting, p_max):
    """``K_j = wbar_j P_j phi / (lambda + wbar_j phi' P_j phi)``, ``p_j += K_j (target -
    p_j . phi)``, ``P_j = (P_j - K_j phi' P_j) / lambda`` scaled to ``trace(P_j) <= 4
    p_max``, the bound and ``1 / lambda`` folded into one factor."""
    p_phi = [sum(p[_index(i, j)] * phi[j] for j in range(4)) for i in range(4)]
    scale = wbar / (forgetting + wbar * sum(p_phi[i] * phi[i] for i in range(4)))
    error = target[..., None] - _combine(consequents, phi)
    consequents = tuple(consequents[i] + (scale * error) * p_phi[i] for i in range(4))
    trace = sum(p[_index(i, i)] for i in range(4)) - scale * sum(q * q for q in p_phi)
    factor = jnp.minimum(1.0 / forgetting, 4 * p_max / trace)
    outer = factor * scale
    return consequents, tuple(
        factor * p[_index(i, j)] - outer * p_phi[i] * p_phi[j] for i, j in PACKED
    )


def reference_adapt_step(params, state, x, target):
    """The online step (eq. 22-24), unfused: a-priori ``y``, RLS, premise gradient step."""
    phi = jnp.concatenate([jnp.ones((1,), x.dtype), x])
    x_rule = x[np.asarray(params.rules.inputs)]
    y, wbar, d_centres, d_log_widths = jax.vmap(_reference_channel, in_axes=(0, 0, 0, 0, None, 0))(
        state.premise.centres, state.premise.log_widths, state.consequents, x_rule, phi, target
    )
    if params.rls == "local":
        consequents, covariance = _reference_local_rls(
            state.consequents,
            state.covariance,
            wbar,
            phi,
            target,
            params.forgetting,
            params.p_max,
        )
    else:
        consequents, covariance = anfis.consequent_step(
            params, state.consequents, state.covariance, wbar, phi, target
        )
    eta = params.eta0 / (1 + params.beta * jnp.sqrt(state.k.astype(jnp.float32)))
    premise = anfis.Premise(
        centres=state.premise.centres - eta * d_centres,
        log_widths=jnp.maximum(
            state.premise.log_widths - eta * d_log_widths, math.log(anfis.MIN_WIDTH)
        ),
    )
    return y, anfis.NNFZState(
        premise=premise, consequents=consequents, covariance=covariance, k=state.k + 1
    )


def random_state(rng: np.random.Generator, params, robots: int):
    """``robots`` random adapting states: premises around the grid, consequents of order
    one, covariances random SPD with traces on both sides of the bound ``4 p_max`` (local
    RLS, packed) or ``4R p_max`` (global), random step counts."""
    rules = params.rules
    shape = (robots, anfis.N_CHANNELS, rules.n_in, rules.n_mfs)
    n_rules = rules.n_rules
    premise = anfis.Premise(
        jnp.asarray(rng.uniform(-1.2, 1.2, shape), jnp.float32),
        jnp.asarray(np.log(rng.uniform(0.06, 0.8, shape)), jnp.float32),
    )
    consequents = tuple(
        jnp.asarray(rng.normal(size=(robots, anfis.N_CHANNELS, n_rules)), jnp.float32)
        for _ in range(4)
    )
    p_max = float(params.p_max)
    if params.rls == "local":
        a = rng.normal(size=(4, 4, robots, anfis.N_CHANNELS, n_rules))
        p = np.einsum("ik...,jk...->ij...", a, a) + 0.5 * np.eye(4)[:, :, None, None, None]
        trace = np.trace(p)
        p *= rng.uniform(0.2, 1.5, trace.shape) * 4 * p_max / trace
        covariance = anfis.pack_symmetric(jnp.asarray(p, jnp.float32))
    else:
        n = 4 * n_rules
        a = rng.normal(size=(robots, anfis.N_CHANNELS, n, n)) / np.sqrt(n)
        p = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(n)
        trace = np.trace(p, axis1=-2, axis2=-1)[..., None, None]
        p *= rng.uniform(0.2, 1.5, trace.shape) * n * p_max / trace
        covariance = jnp.asarray(p, jnp.float32)
    k = jnp.asarray(rng.integers(0, 10_000, robots), jnp.int32)
    return anfis.NNFZState(premise=premise, consequents=consequents, covariance=covariance, k=k)


@pytest.mark.parametrize(
    ("rules", "rls"), [("channel", "local"), ("full", "local"), ("channel", "global")]
)
def test_adapt_step_equals_the_reference_to_float32_rounding(rules, rls):
    """Several random draws of states, scaled errors (inside and outside the MF range)
    and teacher targets, 16 robots each under ``vmap``: the output ``y`` and every leaf
    of the new state agree with :func:`reference_adapt_step` to float32 rounding (rtol
    1e-5; atol 1e-6 for entries that cancel to near zero, a few ulps of the O(1)
    terms they are differences of)."""
    params = anfis.nnfz(
        rules=rules,
        options=anfis.NNFZOptions(rls=rls, eta0=0.05, p_max=5.0),
        pretraining=anfis.PretrainOptions(pretrain=False),
    ).params
    step = jax.jit(jax.vmap(anfis.adapt_step, in_axes=(None, 0, 0, 0)))
    reference = jax.jit(jax.vmap(reference_adapt_step, in_axes=(None, 0, 0, 0)))
    for seed in range(4):
        rng = np.random.default_rng(seed)
        robots = 16
        state = random_state(rng, params, robots)
        x = jnp.asarray(rng.uniform(-1.5, 1.5, (robots, 3)), jnp.float32)
        target = jnp.asarray(rng.normal(size=(robots, 2)), jnp.float32)
        got = step(params, state, x, target)
        expected = reference(params, state, x, target)
        chex.assert_trees_all_close(got, expected, rtol=1e-5, atol=1e-6)
        # The draw exercises the step: the consequents move.
        assert not np.allclose(np.asarray(got[1].consequents[0]), np.asarray(state.consequents[0]))


@pytest.mark.parametrize("rules", ["channel", "full"])
@pytest.mark.parametrize("scale", [1.0, 30.0, 1000.0])
def test_normalized_grid_firing_equals_the_softmax_over_the_grid(rules, scale):
    """Eq. 19-20 factorised over the inputs equals the softmax over the whole grid, in and
    far outside the membership range (where every ``w_j`` underflows in linear space):
    finite, non-negative, summing to one. Both round ``log mu`` to float32, so they agree
    to ``exp``'s condition number times that rounding, ``eps |log mu|`` relative (1e-5 where
    ``|log mu|`` is of order one, looser far outside where it is 1e3-1e8)."""
    rng = np.random.default_rng(3)
    rb = anfis.rule_base(rules)
    premise, _, _ = random_premise_f32(rng, rb)
    for _ in range(5):
        x = jnp.asarray(scale * rng.uniform(-1.5, 1.5, 3), jnp.float32)
        offset = x[np.asarray(rb.inputs)][..., None] - premise.centres
        log_mu = -0.5 * offset**2 * jnp.exp(-2 * premise.log_widths)
        got = jax.vmap(anfis.normalized_grid_firing)(log_mu)
        expected = jax.vmap(lambda m: anfis.normalized_firing(anfis.log_firing(m)))(log_mu)
        assert np.all(np.isfinite(got)) and np.all(np.asarray(got) >= 0)
        np.testing.assert_allclose(np.sum(got, axis=-1), 1.0, rtol=1e-5)
        rtol = max(1e-5, 8 * np.finfo(np.float32).eps * float(jnp.max(jnp.abs(log_mu))))
        chex.assert_trees_all_close(got, expected, rtol=rtol, atol=1e-7)


def random_premise_f32(rng: np.random.Generator, rules):
    shape = (anfis.N_CHANNELS, rules.n_in, rules.n_mfs)
    centres = rng.uniform(-1.2, 1.2, shape)
    widths = rng.uniform(0.06, 0.8, shape)
    premise = anfis.Premise(
        jnp.asarray(centres, jnp.float32), jnp.asarray(np.log(widths), jnp.float32)
    )
    return premise, centres, widths
