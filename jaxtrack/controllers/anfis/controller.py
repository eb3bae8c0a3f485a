"""The NNFZ controller (``nnfz()``): the paper's ANFIS baseline behind the one
controller interface, pre-trained offline and adapting online (docs/NNFZ.md).

The output is a correction added to the feed-forward (eq. 21 alone, a function of the
errors only, cannot follow a moving reference):
``u = [v_d cos e3, w_d] + OUTPUT_SCALES * y`` (:func:`jaxtrack.tracking.feed_forward`).
:func:`nnfz` pre-trains at construction by Jang's hybrid learning on the SMC teacher
with a fixed seed (:mod:`.offline`; about 3-5 s on 2 CPU cores, jitted) and memoises the
result per process; ``apply`` then adapts per robot (:mod:`.online`).

RLS forms: ``"local"`` (default; one 4 x 4 covariance per rule, 2.9 KiB of state per
robot) and ``"global"`` (one covariance over all ``4 R`` consequents of a channel; 79 KiB
per robot, O((4R)^2) per step). Global RLS follows its teacher more closely, but costs 15x
(64 robots) to 85x (4096 robots) the local form per robot-step and makes no difference
to tracking; so local is the default (docs/NNFZ.md has the measured numbers, from
``benchmarks/bench_anfis.py``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack.checks import number_in_range, positive_int
from jaxtrack.controllers.anfis.layers import anfis_forward
from jaxtrack.controllers.anfis.offline import jang_hybrid_learning, teacher_data, teacher_target
from jaxtrack.controllers.anfis.online import NNFZState, adapt_step
from jaxtrack.controllers.anfis.options import NNFZOptions, PretrainOptions, split_settings
from jaxtrack.controllers.anfis.rls import pack_symmetric
from jaxtrack.controllers.anfis.rule_base import (
    INPUT_SCALES,
    N_CHANNELS,
    OUTPUT_SCALES,
    RLS_FORMS,
    Premise,
    RuleBase,
    init_premise,
    rule_base,
)
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.smc import SMCGains, smc, smc_command
from jaxtrack.references import ReferenceSample, sample
from jaxtrack.tracking import Measurement, feed_forward, tracking_error

Array = jax.Array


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
    target = teacher_target(params.teacher, error, ref, params.output_scales)
    y, state = adapt_step(params, state, x, target)
    return ff + params.output_scales * y, state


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
    result = jang_hybrid_learning(init_premise(rules, width=width), x, y, rules, epochs=epochs)
    return (
        np.asarray(result.premise.centres),
        np.asarray(result.premise.log_widths),
        np.asarray(result.consequents),
        np.asarray(result.losses),
    )


def nnfz(
    rules: str | Sequence[Sequence[int]] = "channel",
    n_mfs: int = 5,
    options: NNFZOptions = NNFZOptions(),
    pretraining: PretrainOptions = PretrainOptions(),
    teacher: Controller | None = None,
    width: float | None = None,
    input_scales: Sequence[float] = INPUT_SCALES,
    output_scales: Sequence[float] = OUTPUT_SCALES,
) -> Controller:
    """The paper's "NNFZ" baseline: the ANFIS alone, pre-trained offline by Jang's
    hybrid learning on the SMC teacher, adapting online per robot.

    ``rules``: ``"channel"`` (two 5 x 5 grids, 25 rules each), ``"full"`` (125) or two
    tuples of input indices; ``n_mfs`` MFs per input (Table 2: 5). ``options``: the
    online learning of eq. 22-24 (:class:`NNFZOptions`: RLS form, ``adapt``,
    forgetting, ``eta0``, ``beta``, ``p0``, ``p_max``). ``pretraining``: the offline fit
    (:class:`PretrainOptions`; deterministic and memoised per process). ``teacher``: the
    corrected SMC (default ``smc()`` with its default gains). ``width``: initial MF width
    in scaled units (default half the centre spacing). ``input_scales`` and
    ``output_scales`` normalise the errors and the correction (eq. 21).
    """
    if not isinstance(options, NNFZOptions):
        raise ValueError(f"options must be an NNFZOptions, got {type(options).__name__}.")
    if not isinstance(pretraining, PretrainOptions):
        raise ValueError(
            f"pretraining must be a PretrainOptions, got {type(pretraining).__name__}."
        )
    rls, adapt, pretrain = options.rls, options.adapt, pretraining.pretrain
    structure = rule_base(rules, n_mfs)
    if rls not in RLS_FORMS:
        raise ValueError(f"rls must be 'local' or 'global', got {rls!r}.")
    forgetting = number_in_range(
        options.forgetting, "forgetting", 0.0, 1.0, low_open=True, allowed="in (0, 1]"
    )
    eta0 = number_in_range(
        options.eta0, "eta0", 0.0, math.inf, low_open=False, allowed="a finite learning rate >= 0"
    )
    beta = number_in_range(
        options.beta, "beta", 0.0, math.inf, low_open=False, allowed="a finite decay factor >= 0"
    )
    p0 = number_in_range(
        options.p0, "p0", 0.0, math.inf, low_open=True, allowed="a positive finite covariance"
    )
    p_max = number_in_range(
        options.p_max, "p_max", p0, math.inf, low_open=False, allowed=f"finite and >= p0 = {p0}"
    )
    if width is not None:
        width = number_in_range(
            width, "width", 0.0, math.inf, low_open=True, allowed="a positive finite number"
        )
    for name, scales, size in (
        ("input_scales", input_scales, 3),
        ("output_scales", output_scales, 2),
    ):
        values = np.asarray(scales, np.float64)
        if values.shape != (size,) or not (np.all(np.isfinite(values)) and np.all(values > 0)):
            raise ValueError(f"{name} must be {size} positive finite numbers, got {scales!r}.")
    epochs = positive_int(pretraining.epochs, "epochs")
    samples = positive_int(pretraining.samples, "samples")
    seed = pretraining.seed
    n_consequents = 4 * structure.n_rules
    if pretrain and samples < 4 * n_consequents:
        raise ValueError(
            f"samples must be at least 4 x the {n_consequents} consequents per channel "
            f"({4 * n_consequents}) for a well-posed pre-training fit, got {samples}."
        )
    if teacher is None:
        teacher = smc()
    if not isinstance(teacher, Controller) or teacher.name != "smc":
        shown = repr(teacher.name) if isinstance(teacher, Controller) else type(teacher).__name__
        raise ValueError(f"teacher must be the corrected SMC (smc()), got {shown}.")
    if not isinstance(teacher.params, SMCGains):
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


def nnfz_from_settings(**settings: Any) -> Controller:
    """:func:`nnfz` from flat keyword settings, each routed to :class:`NNFZOptions`,
    :class:`PretrainOptions` or ``nnfz``'s own arguments by its name: the registry's
    builder, so ``evaluate.py --gain nnfz.eta0=0.05`` sets ``NNFZOptions.eta0``. An
    unknown name raises ``TypeError`` (as a keyword ``nnfz`` does not take)."""
    online, offline, rest = split_settings(settings)
    return nnfz(options=NNFZOptions(**online), pretraining=PretrainOptions(**offline), **rest)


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
