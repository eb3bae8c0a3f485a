"""Offline learning of the ANFIS: Jang's hybrid rule on teacher data (docs/NNFZ.md).

With the premises fixed the output is linear in the consequents (eq. 21), which least
squares solves exactly; then gradient steps on the centres and log-widths with the
consequents fixed; alternating for ``epochs`` (:func:`jang_hybrid_learning`; Jang's name
for it is "hybrid learning", unrelated to the hybrid TD3-NNFZ-SMC controller). The
teacher data (:func:`teacher_data`) are the corrected SMC's correction
``u_SMC - [v_d cos e3, w_d]`` over sampled errors and reference states.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.anfis.layers import anfis_forward, regressor
from jaxtrack.controllers.anfis.rule_base import (
    N_CHANNELS,
    N_INPUTS,
    Premise,
    RuleBase,
    _floor_widths,
)
from jaxtrack.controllers.smc import SMCGains, smc_command
from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import feed_forward

Array = jax.Array


def _design(premise: Premise, x: Array, rules: RuleBase) -> Array:
    """Per channel the least-squares design matrix ``(2, N, 4R)``: rows ``wbar_j phi``."""

    def row(xk):
        _, wbar = anfis_forward(
            premise, jnp.zeros((N_CHANNELS, 4, rules.n_rules), x.dtype), xk, rules
        )
        return (regressor(xk)[None, :, None] * wbar[:, None, :]).reshape(N_CHANNELS, -1)

    return jnp.swapaxes(jax.vmap(row)(x), 0, 1)


def least_squares_consequents(
    premise: Premise, x: Array, y: Array, rules: RuleBase, ridge: float = 0.0
) -> Array:
    """Consequents ``(2, 4, R)`` minimising ``sum |y - y_hat|^2 + rho |p|^2`` with the
    premises fixed (the output is linear in them, eq. 21), ``rho = ridge`` times the mean
    diagonal of the Gram matrix. ``x`` (N, 3), ``y`` (N, 2)."""
    design = _design(premise, x, rules)
    n = design.shape[-1]

    def solve(a, b):
        # Normal equations with a ridge relative to their mean diagonal (QR and SVD
        # solvers are about 500x slower on the CPU backend for these shapes).
        gram = a.T @ a
        gram = gram + ridge * jnp.trace(gram) / n * jnp.eye(n, dtype=a.dtype)
        return jax.scipy.linalg.solve(gram, a.T @ b, assume_a="pos")

    return jax.vmap(solve)(design, y.T).reshape(N_CHANNELS, 4, rules.n_rules)


def batch_loss(premise: Premise, consequents: Array, x: Array, y: Array, rules: RuleBase) -> Array:
    """Eq. 23 averaged over samples: ``mean_k 1/2 |y_k - y_hat(x_k)|^2``."""
    y_hat = jax.vmap(lambda xk: anfis_forward(premise, consequents, xk, rules)[0])(x)
    return 0.5 * jnp.mean(jnp.sum((y - y_hat) ** 2, axis=-1))


@struct.dataclass
class JangHybridResult:
    premise: Premise
    consequents: Array
    losses: Array  # (epochs,) loss after each epoch's least-squares pass
    final_loss: Array  # after the last gradient pass


@functools.partial(jax.jit, static_argnames=("rules", "epochs", "premise_steps"))
def jang_hybrid_learning(
    premise: Premise,
    x: Array,
    y: Array,
    rules: RuleBase,
    epochs: int = 20,
    premise_steps: int = 10,
    lr: float = 0.01,
    ridge: float = 1e-6,
) -> JangHybridResult:
    """Jang's hybrid learning: each epoch solves the consequents by least squares with
    the premises fixed, then takes ``premise_steps`` gradient steps on centres and
    log-widths with the consequents fixed.

    The gradient steps are resilient backpropagation (iRprop-: per-parameter step sizes,
    starting at ``lr``, grown by 1.2 while a partial derivative keeps its sign and halved
    when it flips) with a monotone guard: a step that would raise the loss is rejected and
    every step size halved. So the loss never rises: the least-squares pass is optimal
    for its premises (up to ``ridge``) and every accepted step lowers the loss. (Plain
    gradient descent is much slower here: centres and widths are badly scaled.)
    """
    tree_map = jax.tree_util.tree_map

    def epoch(carry, _):
        premise, delta = carry
        consequents = least_squares_consequents(premise, x, y, rules, ridge)
        loss_ls = batch_loss(premise, consequents, x, y, rules)
        loss_fn = lambda p: batch_loss(p, consequents, x, y, rules)  # noqa: E731

        def rprop(carry, _):
            premise, loss, delta, previous = carry
            grad = jax.grad(loss_fn)(premise)
            agree = tree_map(lambda g, q: g * q, grad, previous)
            delta = tree_map(
                lambda d, a: jnp.clip(
                    jnp.where(a > 0, 1.2 * d, jnp.where(a < 0, 0.5 * d, d)), 1e-7, 0.2
                ),
                delta,
                agree,
            )
            grad = tree_map(lambda g, a: jnp.where(a < 0, 0.0, g), grad, agree)
            trial = _floor_widths(
                tree_map(lambda p, g, d: p - jnp.sign(g) * d, premise, grad, delta)
            )
            trial_loss = loss_fn(trial)
            better = trial_loss < loss
            keep = lambda a, b: tree_map(lambda u, v: jnp.where(better, u, v), a, b)  # noqa: E731
            return (
                keep(trial, premise),
                jnp.where(better, trial_loss, loss),
                keep(delta, tree_map(lambda d: 0.5 * d, delta)),
                keep(grad, tree_map(jnp.zeros_like, grad)),
            ), None

        zeros = tree_map(jnp.zeros_like, premise)
        (premise, loss_gd, delta, _), _ = jax.lax.scan(
            rprop, (premise, loss_ls, delta, zeros), None, length=premise_steps
        )
        return (premise, delta), (loss_ls, loss_gd)

    delta = tree_map(lambda p: jnp.full_like(p, lr), premise)
    (premise, _), (losses, losses_gd) = jax.lax.scan(epoch, (premise, delta), None, length=epochs)
    return JangHybridResult(
        premise=premise,
        consequents=least_squares_consequents(premise, x, y, rules, ridge),
        losses=losses,
        final_loss=losses_gd[-1],
    )


def teacher_target(
    gains: SMCGains, error: Array, ref: ReferenceSample, output_scales: Array
) -> Array:
    """The normalised correction the SMC teacher would apply:
    ``(u_SMC - [v_d cos e3, w_d]) / OUTPUT_SCALES``."""
    return (smc_command(gains, error, ref) - feed_forward(error, ref)) / output_scales


#: Reference states of the teacher data: ``v_d`` uniform in this range (m/s) and ``w_d``
#: uniform in +- the bound (rad/s). It covers the feasible circle (v_d = 0.234,
#: w_d = 0.117) and figure-eight (v_d in [0.109, 0.234], |w_d| <= 0.262).
TEACHER_SPEED = (0.1, 0.234)
TEACHER_TURN_RATE = 0.27


@functools.partial(jax.jit, static_argnames=("samples",))
def teacher_data(
    key: Array,
    gains: SMCGains,
    input_scales: Array,
    output_scales: Array,
    samples: int = 4096,
) -> tuple[Array, Array]:
    """Teacher data for offline learning: ``samples`` scaled errors ``x`` (half uniform over
    [-1, 1]^3, half Gaussian with standard deviation 0.15 around 0, where a converged robot
    spends its time), each with a reference state ``(v_d, w_d)`` drawn from
    :data:`TEACHER_SPEED` x :data:`TEACHER_TURN_RATE`, and the SMC teacher's normalised
    correction ``y`` (:func:`teacher_target`). Returns ``(x (N, 3), y (N, 2))``."""
    k_u, k_g, k_v, k_w = jax.random.split(key, 4)
    half = samples // 2
    x = jnp.concatenate(
        [
            jax.random.uniform(k_u, (half, N_INPUTS), minval=-1.0, maxval=1.0),
            0.15 * jax.random.normal(k_g, (samples - half, N_INPUTS)),
        ]
    )
    v = jax.random.uniform(k_v, (samples,), minval=TEACHER_SPEED[0], maxval=TEACHER_SPEED[1])
    w = jax.random.uniform(k_w, (samples,), minval=-TEACHER_TURN_RATE, maxval=TEACHER_TURN_RATE)
    zero = jnp.zeros((samples,))
    refs = ReferenceSample(x=zero, y=zero, theta=zero, v=v, w=w, dv=zero, dw=zero)
    y = jax.vmap(lambda xk, r: teacher_target(gains, xk * input_scales, r, output_scales))(x, refs)
    return x, y
