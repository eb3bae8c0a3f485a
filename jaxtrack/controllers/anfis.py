"""NNFZ: the ANFIS (first-order TSK) controller of eq. 18-24 (SPEC §6, Table 2).

Structure (per output channel ``c``; v is channel 0, w channel 1)

* Layer 1, inputs: the robot-frame errors scaled to order one,
  ``x = (e1 / 0.3 m, e2 / 0.3 m, e3 / 0.5 rad)`` (:data:`INPUT_SCALES`, the observation
  scales of ``tracking.ObservationScales``).
* Layer 2, Gaussian membership functions (eq. 18), ``n_mfs`` per input, centres spread
  evenly over [-1, 1] of the scaled input. Widths are stored as log-widths, so gradient
  steps can never make them non-positive; they are also floored at :data:`MIN_WIDTH`
  (scaled units) so that no membership function collapses onto a point.
* Layer 3, product rules (eq. 19) on a grid, computed in log space:
  ``log w_j = sum_i log mu_{i, j_i}``.
* Layer 4, normalisation (eq. 20) as ``softmax(log w)``: it subtracts the largest
  ``log w_j`` first, so the normalised strengths are finite and sum to one for ANY input,
  however far outside the membership ranges (where every ``w_j`` underflows to 0 and
  eq. 20 read literally would give 0/0).
* Layer 5, first-order TSK consequents (eq. 21),
  ``y_c = sum_j wbar_j (p_j0 + p_j1 x1 + p_j2 x2 + p_j3 x3)``, linear in all three
  scaled errors.

Rule base (SPEC §6): 5 MFs on 3 inputs is 125 rules, not Table 2's 25. The default
``rule_base="channel"`` is one 5 x 5 grid per channel, v on (e1, e3) and w on (e2, e3)
(the structure of Kanayama's law), 25 rules each; ``"full"`` is the 125-rule grid on
(e1, e2, e3) for each channel. Each channel has its own premises and consequents.

The output is a correction added to the feed-forward (eq. 21 alone, a function of the
errors only, cannot follow a moving reference):
``u = [v_d cos e3, w_d] + OUTPUT_SCALES * y`` with ``OUTPUT_SCALES = (v_max, w_max)``
``= (0.26 m/s, 1.82 rad/s)``, so ``y`` and the error of eq. 23 are in order-one units.

Learning

* Offline (Jang's hybrid rule), :func:`hybrid_learning`: with the premises fixed the
  output is linear in the consequents, which least squares solves exactly; then
  gradient steps (``jax.grad``; resilient-backpropagation step sizes with a guard so
  that no step raises the loss) on the centres and log-widths with the consequents
  fixed; alternating for ``epochs``. The controller is initialised from teacher data:
  the corrected SMC's correction ``u_SMC - [v_d cos e3, w_d]`` over sampled errors and
  reference states ``(v_d, w_d)`` covering the feasible circle and figure-eight
  (:func:`teacher_data`). :func:`nnfz` pre-trains at construction with a fixed seed
  (about 3-5 s on 2 CPU cores, jitted) and memoises the result per process.
* Online, per robot, inside ``apply`` (feedback-error learning): the SMC command is
  computed alongside as the teacher, the error is ``u_SMC - u_NNFZ``; recursive least
  squares with forgetting factor on the consequents and gradient descent on the premises
  (eq. 22-23) with ``eta(k) = eta0 / (1 + beta sqrt(k))`` (eq. 24, ``eta0 = 0.01``).
  The command at step ``k`` uses the parameters BEFORE this step's update (the a-priori
  output; the update takes effect from step ``k + 1``): the command is a genuine
  prediction of the ANFIS and never a copy of the teacher's current output.
* RLS forms: ``"local"`` (default; one 4 x 4 covariance per rule, the rule's local linear
  model fitted with weight ``wbar_j``, as in evolving Takagi-Sugeno systems; 2.9 KiB of
  state per robot) and ``"global"`` (one covariance over all ``4 R`` consequents of a
  channel: exact RLS of the global output; 79 KiB per robot, O((4R)^2) per step). Both
  bound the covariance trace at ``p_max`` per parameter against wind-up in directions
  the data do not excite. Global RLS follows its teacher more closely, but costs 15x
  (64 robots) to 85x (4096 robots) the local form per robot-step and makes no
  difference to tracking; so local is the default (docs/NNFZ.md has the measured
  numbers, from ``benchmarks/bench_anfis.py``).
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.smc import SMCGains, smc, smc_command
from jaxtrack.references import ReferenceSample, sample
from jaxtrack.tracking import Measurement, tracking_error

Array = jax.Array

#: Number of ANFIS inputs (e1, e2, e3) and output channels (v, w).
N_INPUTS = 3
N_CHANNELS = 2
#: Input scales (m, m, rad): the scaled errors are order one.
INPUT_SCALES = (0.3, 0.3, 0.5)
#: Output scales (m/s, rad/s) = the Waffle Pi's (v_max, w_max).
OUTPUT_SCALES = (0.26, 1.82)
#: Named rule bases: the input indices each channel's grid is built on.
RULE_BASES = {"channel": ((0, 2), (1, 2)), "full": ((0, 1, 2), (0, 1, 2))}
RLS_FORMS = ("local", "global")
#: Smallest membership-function width (scaled input units).
MIN_WIDTH = 0.05


# --------------------------------------------------------------------------------------
# Structure and validation
# --------------------------------------------------------------------------------------


@struct.dataclass
class RuleBase:
    """Static structure: for each channel the inputs its grid uses, and the MFs per input.
    Rule ``j`` of a grid has MF indices ``np.unravel_index(j, (n_mfs,) * n_in)``."""

    inputs: tuple[tuple[int, ...], ...] = struct.field(pytree_node=False)
    n_mfs: int = struct.field(pytree_node=False)

    @property
    def n_in(self) -> int:
        return len(self.inputs[0])

    @property
    def n_rules(self) -> int:
        return self.n_mfs**self.n_in


def rule_base(rules: str | Sequence[Sequence[int]] = "channel", n_mfs: int = 5) -> RuleBase:
    """Validate and build a :class:`RuleBase`: ``"channel"``, ``"full"`` or, for each of
    the two channels, a tuple of distinct input indices (0 = e1, 1 = e2, 2 = e3), the same
    number for both channels."""
    if isinstance(n_mfs, bool) or not isinstance(n_mfs, int | np.integer) or n_mfs < 2:
        raise ValueError(
            f"n_mfs (membership functions per input) must be an integer >= 2, got {n_mfs!r}."
        )
    message = (
        "rule_base must be 'channel', 'full' or two tuples (v, w) of distinct input indices "
        f"in 0..{N_INPUTS - 1} of the same length, got {rules!r}."
    )
    if isinstance(rules, str):
        if rules not in RULE_BASES:
            raise ValueError(message)
        inputs = RULE_BASES[rules]
    else:
        try:
            inputs = tuple(tuple(int(i) for i in channel) for channel in rules)
        except (TypeError, ValueError):
            raise ValueError(message) from None
        ok = (
            len(inputs) == N_CHANNELS
            and len(inputs[0]) >= 1
            and all(len(c) == len(inputs[0]) for c in inputs)
            and all(len(set(c)) == len(c) and all(0 <= i < N_INPUTS for i in c) for c in inputs)
        )
        if not ok:
            raise ValueError(message)
    return RuleBase(inputs=inputs, n_mfs=int(n_mfs))


def _check_number(name: str, value: Any, low: float, high: float, low_open: bool, allowed: str):
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {allowed}, got {value!r}.") from None
    bad = not math.isfinite(x) or x > high or x < low or (low_open and x == low)
    if bad:
        raise ValueError(f"{name} must be {allowed}, got {value!r}.")
    return x


# --------------------------------------------------------------------------------------
# Layers 1-5 (eq. 18-21)
# --------------------------------------------------------------------------------------


@struct.dataclass
class Premise:
    """Centres and log-widths of the Gaussian MFs, shape ``(channels, n_in, n_mfs)``."""

    centres: Array
    log_widths: Array

    @property
    def widths(self) -> Array:
        return jnp.exp(self.log_widths)


def init_premise(
    rules: RuleBase, centres: Any = None, widths: Any = None, width: float | None = None
) -> Premise:
    """Premises on the grid: by default ``n_mfs`` centres evenly over [-1, 1] and equal
    widths ``width`` (default: half the centre spacing, neighbours cross at
    ``exp(-1/2)``). ``centres``/``widths`` arrays of shape ``(2, n_in, n_mfs)`` override."""
    shape = (N_CHANNELS, rules.n_in, rules.n_mfs)
    spacing = 2.0 / (rules.n_mfs - 1)
    if width is None:
        width = spacing / 2
    width = _check_number("width", width, 0.0, math.inf, True, "a positive finite number")
    if centres is None:
        centres = np.broadcast_to(np.linspace(-1.0, 1.0, rules.n_mfs), shape)
    if widths is None:
        widths = np.full(shape, width)
    centres, widths = np.asarray(centres, np.float64), np.asarray(widths, np.float64)
    for name, value in (("centres", centres), ("widths", widths)):
        if value.shape != shape:
            raise ValueError(
                f"{name} must have shape (channels, inputs, n_mfs) = {shape} for this rule "
                f"base, got {value.shape}."
            )
    if not np.all(np.isfinite(centres)):
        raise ValueError("centres must be finite.")
    if not (np.all(np.isfinite(widths)) and np.all(widths > 0)):
        raise ValueError(
            f"widths must be positive and finite, got minimum {float(np.min(widths))}."
        )
    return Premise(
        centres=jnp.asarray(centres, jnp.float32),
        log_widths=jnp.asarray(np.log(widths), jnp.float32),
    )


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


# --------------------------------------------------------------------------------------
# Offline hybrid learning (Jang)
# --------------------------------------------------------------------------------------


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


def _floor_widths(premise: Premise) -> Premise:
    return premise.replace(log_widths=jnp.maximum(premise.log_widths, math.log(MIN_WIDTH)))


@struct.dataclass
class HybridResult:
    premise: Premise
    consequents: Array
    losses: Array  # (epochs,) loss after each epoch's least-squares pass
    final_loss: Array  # after the last gradient pass


@functools.partial(jax.jit, static_argnames=("rules", "epochs", "premise_steps"))
def hybrid_learning(
    premise: Premise,
    x: Array,
    y: Array,
    rules: RuleBase,
    epochs: int = 20,
    premise_steps: int = 10,
    lr: float = 0.01,
    ridge: float = 1e-6,
) -> HybridResult:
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
    return HybridResult(
        premise=premise,
        consequents=least_squares_consequents(premise, x, y, rules, ridge),
        losses=losses,
        final_loss=losses_gd[-1],
    )


def feed_forward(error: Array, ref: ReferenceSample) -> Array:
    """``[v_d cos e3, w_d]``, to which the ANFIS output is a correction."""
    return jnp.stack([ref.v * jnp.cos(error[2]), ref.w])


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


# --------------------------------------------------------------------------------------
# Online adaptation (eq. 22-24, RLS)
# --------------------------------------------------------------------------------------


def learning_rate(k: Array, eta0: Array, beta: Array) -> Array:
    """Eq. 24: ``eta(k) = eta0 / (1 + beta sqrt(k))``."""
    return eta0 / (1 + beta * jnp.sqrt(jnp.asarray(k, jnp.result_type(eta0, jnp.float32))))


def _cap_trace(p: Array, p_max: Array) -> Array:
    n = p.shape[-1]
    trace = jnp.sum(p * jnp.eye(n, dtype=p.dtype), axis=(-2, -1), keepdims=True)
    return p * jnp.minimum(1.0, n * p_max / trace)


def rls_global_update(
    theta: Array, p: Array, psi: Array, target: Array, forgetting: Array, p_max: Array
) -> tuple[Array, Array]:
    """Exact RLS with forgetting factor ``lambda`` for ``target ~ theta . psi``:
    ``K = P psi / (lambda + psi' P psi)``, ``theta += K (target - theta . psi)``,
    ``P = (P - K psi' P) / lambda``, then ``trace(P) <= n p_max``."""
    p_psi = jnp.sum(p * psi, axis=-1)
    gain = p_psi / (forgetting + jnp.sum(psi * p_psi))
    theta = theta + gain * (target - jnp.sum(theta * psi))
    p = (p - gain[:, None] * p_psi[None, :]) / forgetting
    return theta, _cap_trace(0.5 * (p + p.T), p_max)


#: Packed storage of a symmetric 4 x 4 covariance: its upper triangle, row by row.
PACKED = tuple((i, j) for i in range(4) for j in range(i, 4))
_PACKED_INDEX = {pair: k for k, pair in enumerate(PACKED)}


def _packed(i: int, j: int) -> int:
    return _PACKED_INDEX[(min(i, j), max(i, j))]


def pack_symmetric(p: Array) -> tuple[Array, ...]:
    """``(4, 4, ...)`` symmetric -> its 10 upper-triangle entries (:data:`PACKED` order)."""
    return tuple(p[i, j] for i, j in PACKED)


def unpack_symmetric(packed: Sequence[Array]) -> Array:
    """10 packed entries -> the full symmetric ``(4, 4, ...)``."""
    return jnp.stack([jnp.stack([packed[_packed(i, j)] for j in range(4)]) for i in range(4)])


def rls_local_update(
    consequents: Sequence[Array],
    p: Sequence[Array],
    wbar: Array,
    phi: Array,
    target: Array,
    forgetting: Array,
    p_max: Array,
) -> tuple[tuple[Array, ...], tuple[Array, ...]]:
    """Fuzzily weighted local RLS (evolving TS systems): rule ``j``'s linear model
    ``p_j . phi`` is fitted to ``target`` with weight ``wbar_j``:
    ``K_j = wbar_j P_j phi / (lambda + wbar_j phi' P_j phi)``,
    ``p_j += K_j (target - p_j . phi)``, ``P_j = (P_j - K_j phi' P_j) / lambda``, then
    ``trace(P_j) <= 4 p_max``.

    Layout: ``consequents`` is 4 arrays (coefficient ``i`` of every rule) and ``p`` the 10
    upper-triangle entries of every rule's symmetric covariance (:data:`PACKED`), each
    of shape ``wbar.shape = (..., R)``; ``target`` has shape ``(...)``. So the 4 x 4
    algebra unrolls into fused elementwise code over rules (and channels), faster on
    the CPU backend than batched 4 x 4 products or stacked arrays, and every ``P_j``
    stays exactly symmetric in 10 numbers instead of 16.

    The trace bound and ``1 / lambda`` are folded into one factor computed from the
    trace of the update (``trace(P_j - K_j phi' P_j) = sum_i (P_ii - s_j (P_j phi)_i^2)``
    with ``K_j = s_j P_j phi``), so each covariance entry is written in a single pass."""
    n = phi.shape[0]
    p_phi = [sum(p[_packed(i, j)] * phi[j] for j in range(n)) for i in range(n)]  # P_j phi
    scale = wbar / (forgetting + wbar * sum(p_phi[i] * phi[i] for i in range(n)))
    error = jnp.asarray(target)[..., None] - _combine(consequents, phi)
    consequents = tuple(consequents[i] + (scale * error) * p_phi[i] for i in range(n))
    trace = sum(p[_packed(i, i)] for i in range(n)) - scale * sum(q * q for q in p_phi)
    factor = jnp.minimum(1.0 / forgetting, n * p_max / trace)
    outer = factor * scale  # P_new = factor P - outer (P phi)(P phi)'
    p = tuple(factor * p[_packed(i, j)] - outer * p_phi[i] * p_phi[j] for i, j in PACKED)
    return consequents, p


@struct.dataclass
class NNFZParams:
    """Pre-trained ANFIS, the SMC teacher and the online-learning constants."""

    premise: Premise
    consequents: Array  # (2, 4, R): coefficient i of rule j at [c, i, j]
    teacher: SMCGains
    forgetting: Array
    p0: Array
    p_max: Array
    eta0: Array
    beta: Array
    input_scales: Array
    output_scales: Array
    rules: RuleBase = struct.field(pytree_node=False)
    rls: str = struct.field(pytree_node=False, default="local")
    adapt: bool = struct.field(pytree_node=False, default=True)


@struct.dataclass
class NNFZState:
    """Per-robot adapting parameters: premises, consequents (4 arrays ``(2, R)``, one per
    coefficient), RLS covariances (local:
    10 arrays ``(2, R)``, each rule's 4 x 4 packed, see :func:`rls_local_update`; global:
    ``(2, 4R, 4R)``) and the step count ``k`` of eq. 24."""

    premise: Premise
    consequents: tuple[Array, ...]
    covariance: Any
    k: Array


def nnfz_init(params: NNFZParams, key: Array) -> NNFZState | tuple:
    """The pre-trained parameters and ``P = p0 I``; ``()`` when frozen."""
    del key
    if not params.adapt:
        return ()
    rules = params.rules
    dtype = params.consequents.dtype
    if params.rls == "local":
        ones = jnp.full((N_CHANNELS, rules.n_rules), params.p0, dtype)
        covariance = pack_symmetric(jnp.eye(4, dtype=dtype)[:, :, None, None] * ones)
    else:
        n = 4 * rules.n_rules
        covariance = params.p0 * jnp.broadcast_to(jnp.eye(n, dtype=dtype), (N_CHANNELS, n, n))
    return NNFZState(
        premise=params.premise,
        consequents=tuple(params.consequents[:, i] for i in range(4)),
        covariance=covariance,
        k=jnp.int32(0),
    )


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
    wbar = normalized_firing(log_firing(log_mu))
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


def nnfz_apply(
    params: NNFZParams, state: Any, measurement: Measurement, ref: ReferenceSample
) -> tuple[Array, Any]:
    """``u = [v_d cos e3, w_d] + OUTPUT_SCALES * y`` with the a-priori ANFIS output ``y``;
    when adapting, the SMC teacher computed alongside drives the update."""
    error = tracking_error(measurement.pose, ref)
    x = error / params.input_scales
    ff = feed_forward(error, ref)
    if not params.adapt:
        y, _ = anfis_forward(params.premise, params.consequents, x, params.rules)
        return ff + params.output_scales * y, state
    target = (smc_command(params.teacher, error, ref) - ff) / params.output_scales
    y, state = adapt_step(params, state, x, target)
    return ff + params.output_scales * y, state


# --------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------

#: Offline pre-training defaults.
PRETRAIN_SAMPLES = 4096
PRETRAIN_EPOCHS = 20
PRETRAIN_SEED = 0


@functools.lru_cache(maxsize=16)
def _pretrained(
    inputs: tuple,
    n_mfs: int,
    width: float | None,
    gains: tuple,
    input_scales: tuple,
    output_scales: tuple,
    samples: int,
    epochs: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Deterministic offline pre-training, memoised per process (a few seconds)."""
    rules = RuleBase(inputs=inputs, n_mfs=n_mfs)
    teacher = SMCGains(*(jnp.asarray(g, jnp.float32) for g in gains))
    x, y = teacher_data(
        jax.random.key(seed),
        teacher,
        jnp.asarray(input_scales, jnp.float32),
        jnp.asarray(output_scales, jnp.float32),
        samples=samples,
    )
    result = hybrid_learning(init_premise(rules, width=width), x, y, rules, epochs=epochs)
    return (
        np.asarray(result.premise.centres),
        np.asarray(result.premise.log_widths),
        np.asarray(result.consequents),
        np.asarray(result.losses),
    )


def nnfz(
    rules: str | Sequence[Sequence[int]] = "channel",
    n_mfs: int = 5,
    rls: str = "local",
    adapt: bool = True,
    forgetting: float = 0.995,
    eta0: float = 0.01,
    beta: float = 0.1,
    p0: float = 1.0,
    p_max: float = 100.0,
    width: float | None = None,
    teacher: Controller | None = None,
    pretrain: bool = True,
    epochs: int = PRETRAIN_EPOCHS,
    samples: int = PRETRAIN_SAMPLES,
    seed: int = PRETRAIN_SEED,
    input_scales: Sequence[float] = INPUT_SCALES,
    output_scales: Sequence[float] = OUTPUT_SCALES,
) -> Controller:
    """The paper's "NNFZ" baseline: the ANFIS alone, pre-trained offline by hybrid
    learning on the SMC teacher, adapting online per robot.

    ``rules``: ``"channel"`` (two 5 x 5 grids, 25 rules each), ``"full"`` (125) or two
    tuples of input indices; ``n_mfs`` MFs per input (Table 2: 5). ``rls``: ``"local"``
    (default) or ``"global"``; ``adapt=False`` freezes the pre-trained ANFIS.
    ``forgetting`` in (0, 1]; ``eta0 = 0.01`` (Table 2) and ``beta`` set eq. 24;
    ``p0`` is the initial RLS covariance ``P = p0 I`` and ``p_max`` the per-parameter
    trace bound. ``width``: initial MF width in scaled units (default half the centre
    spacing). ``teacher``: the corrected SMC (default ``smc()`` with its default gains).
    ``pretrain=False`` keeps the initial grid with zero consequents. Pre-training
    (``samples`` teacher points, at least 16 per rule; ``epochs`` hybrid epochs;
    ``seed``) is deterministic and memoised per process.
    """
    structure = rule_base(rules, n_mfs)
    if rls not in RLS_FORMS:
        raise ValueError(f"rls must be 'local' or 'global', got {rls!r}.")
    forgetting = _check_number("forgetting", forgetting, 0.0, 1.0, True, "in (0, 1]")
    eta0 = _check_number("eta0", eta0, 0.0, math.inf, False, "a finite learning rate >= 0")
    beta = _check_number("beta", beta, 0.0, math.inf, False, "a finite decay factor >= 0")
    p0 = _check_number("p0", p0, 0.0, math.inf, True, "a positive finite covariance")
    p_max = _check_number("p_max", p_max, p0, math.inf, False, f"finite and >= p0 = {p0}")
    if width is not None:
        width = _check_number("width", width, 0.0, math.inf, True, "a positive finite number")
    for name, scales, size in (
        ("input_scales", input_scales, 3),
        ("output_scales", output_scales, 2),
    ):
        values = np.asarray(scales, np.float64)
        if values.shape != (size,) or not (np.all(np.isfinite(values)) and np.all(values > 0)):
            raise ValueError(f"{name} must be {size} positive finite numbers, got {scales!r}.")
    for name, value in (("epochs", epochs), ("samples", samples)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    n_consequents = 4 * structure.n_rules
    if pretrain and samples < 4 * n_consequents:
        raise ValueError(
            f"samples must be at least 4 x the {n_consequents} consequents per channel "
            f"({4 * n_consequents}) for a well-posed pre-training fit, got {samples}."
        )
    if teacher is None:
        teacher = smc()
    if teacher.name != "smc" or not isinstance(teacher.params, SMCGains):
        raise ValueError(f"teacher must be the corrected SMC (smc()), got {teacher.name!r}.")
    gains = tuple(
        tuple(float(v) for v in np.ravel(g))
        for g in (teacher.params.lam, teacher.params.eta, teacher.params.phi)
    )
    in_scales = tuple(float(s) for s in input_scales)
    out_scales = tuple(float(s) for s in output_scales)
    if pretrain:
        centres, log_widths, consequents, _ = _pretrained(
            structure.inputs,
            structure.n_mfs,
            width,
            gains,
            in_scales,
            out_scales,
            int(samples),
            int(epochs),
            int(seed),
        )
        premise = Premise(jnp.asarray(centres), jnp.asarray(log_widths))
        consequents = jnp.asarray(consequents)
    else:
        premise = init_premise(structure, width=width)
        consequents = jnp.zeros((N_CHANNELS, 4, structure.n_rules), jnp.float32)
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    params = NNFZParams(
        premise=premise,
        consequents=consequents,
        teacher=teacher.params,
        forgetting=f32(forgetting),
        p0=f32(p0),
        p_max=f32(p_max),
        eta0=f32(eta0),
        beta=f32(beta),
        input_scales=f32(in_scales),
        output_scales=f32(out_scales),
        rules=structure,
        rls=rls,
        adapt=bool(adapt),
    )
    return Controller(params, nnfz_init, nnfz_apply, "nnfz")


def replay_teacher_error(
    controller: Controller, reference: Any, rollout: Any, teacher: SMCGains | None = None
) -> Array:
    """``u_SMC - u_NNFZ`` (before limits) at every step of a recorded rollout, ``(robots,
    steps, 2)``, by replaying the controller on the recorded poses and velocities (exact
    for scenarios without measurement noise, where the controller saw the true pose)."""
    if teacher is None:
        params = controller.params
        teacher = params.teacher if isinstance(params, NNFZParams) else smc().params
    times = jnp.asarray(rollout.time)

    def robot(poses, velocities):
        def body(state, inputs):
            t, pose, velocity = inputs
            ref = sample(reference, t)
            u, state = controller.apply(state, Measurement(pose=pose, velocity=velocity), ref)
            u_smc = smc_command(teacher, tracking_error(pose, ref), ref)
            return state, u_smc - u

        return jax.lax.scan(body, controller.init(jax.random.key(0)), (times, poses, velocities))[1]

    return jax.jit(jax.vmap(robot))(rollout.pose, rollout.velocity)
