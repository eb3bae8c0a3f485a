"""What a hybrid controller does along a rollout: gains, fusion weights, fuzzy rules and
the Lyapunov value (paper eq. 14, 18-21, 31-33, 36; docs/DESIGN.md, "The hierarchy and
the environment").

:func:`trace` runs the same closed loop as :func:`jaxtrack.rollout.simulate` (it calls
the one batch runner, :func:`jaxtrack.batch.run`, with the :class:`jaxtrack.batch.Traces`
output and an observe hook), with the same per-robot draws for the same key, and
records at every sample what the hybrid used: the 10 gains of eq. 14 and the 3 fusion
logits in force (a trained policy's decoded decision, or ``hybrid-fixed``'s constants),
the fusion weights ``softmax(alpha)`` (eq. 32), the normalised NNFZ rule activations
(eq. 20) of the measured error under the premises the NNFZ used at that sample, the
external force and the Lyapunov value of eq. 33. The NNFZ premises and consequents
before (pre-trained) and after (each robot's, at the end) online adaptation come back
too. The notebook ``notebooks/learned_gains.ipynb`` and the figures of
:mod:`jaxtrack.inspection_plots` read a :class:`Trace`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtrack import batch
from jaxtrack import disturbances as dist
from jaxtrack.checks import positive_int
from jaxtrack.controllers import REGISTRY
from jaxtrack.controllers.anfis import NNFZParams, NNFZState, Premise, RuleBase, anfis_forward
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.hybrid import HybridParams
from jaxtrack.controllers.policy import PolicyParams
from jaxtrack.controllers.structures import GAIN_FIELDS, GAIN_SIZES, HybridStructureParams
from jaxtrack.env import scenario_table
from jaxtrack.metrics import lyapunov_candidate, summarize
from jaxtrack.records import Rollout
from jaxtrack.references import Reference
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import simulate
from jaxtrack.sharding import unpad_robots
from jaxtrack.tracking import tracking_error

Array = jax.Array

#: Labels (with units) of the 13 recorded gains, in :data:`GAIN_FIELDS` order (eq. 14, 32).
GAIN_LABELS = (
    "Kp1 (1/s)",
    "Kp2 (rad/(m s))",
    "Kp3 (1/s)",
    "Kd1 (-)",
    "Kd2 (rad/m)",
    "Kd3 (-)",
    "lambda1 (1/s)",
    "lambda2 (rad/(m s))",
    "eta1 (m/s)",
    "eta2 (rad/s)",
    "alpha_TD3 (-)",
    "alpha_NNFZ (-)",
    "alpha_SMC (-)",
)
#: Index ranges of each gain group in the flat (13,) gains.
GAIN_SLICES = {
    name: slice(
        sum(GAIN_SIZES[n] for n in GAIN_FIELDS[:i]),
        sum(GAIN_SIZES[n] for n in GAIN_FIELDS[: i + 1]),
    )
    for i, name in enumerate(GAIN_FIELDS)
}


@struct.dataclass
class Trace:
    """A recorded batch of hybrid rollouts, ``(robots, steps, ...)`` per sample.

    ``gains`` (13,) per sample are the gains in force (:data:`GAIN_LABELS`), ``weights``
    (3,) the fusion weights over (u_TD3, u_NNFZ, u_SMC), ``firing`` ``(2, R)`` the
    normalised rule activations of the v and w channels, ``force`` the external force
    magnitude (N), ``curvature`` the reference's ``w_d / v_d`` (1/m), ``lyapunov`` eq. 33.
    ``premise_before``/``consequents_before`` are the pre-trained NNFZ, ``*_after`` each
    robot's at the end (leading robot axis); ``consequents`` are ``(2, 4, R)``."""

    rollout: Rollout
    gains: Array
    weights: Array
    firing: Array
    force: Array
    curvature: Array
    lyapunov: Array
    offsets: Array
    premise_before: Premise
    premise_after: Premise
    consequents_before: Array
    consequents_after: Array
    rules: RuleBase = struct.field(pytree_node=False)


def flat_gains(gains: Any) -> Array:
    """A HybridGains as the flat (13,) vector of :data:`GAIN_LABELS` (eq. 14, 32)."""
    return jnp.concatenate([jnp.ravel(getattr(gains, n)) for n in GAIN_FIELDS])


def _view(controller: Controller) -> tuple[NNFZParams, Any]:
    """The controller's NNFZ parameters and ``state -> (flat gains, NNFZ state)``."""
    p = controller.params
    if isinstance(p, PolicyParams) and isinstance(p.held.structure.params, HybridStructureParams):
        return p.held.structure.params.layers.nnfz, lambda s: (
            flat_gains(s.held.decoded),
            s.held.inner,
        )
    if isinstance(p, HybridParams):
        return p.layers.nnfz, lambda s: (flat_gains(p.gains), s)
    raise ValueError(
        "trace needs a trained hybrid policy (jaxtrack.learned.load_controller of a 'hybrid' run) "
        f"or hybrid_fixed(), got the controller {controller.name!r}."
    )


def _nnfz_parts(nnfz: NNFZParams, state: Any) -> tuple[Premise, Any, int | None]:
    if isinstance(state, NNFZState):
        return state.premise, state.consequents, None
    return nnfz.premise, nnfz.consequents, 1


def _observe(controller: Controller, scenario: dist.Scenario, robot: RobotParams, obs):
    """The :class:`jaxtrack.batch.Traces` hook of :func:`trace`: what the hybrid used at
    one sample of one robot (gains in force, NNFZ rule activations of the measured error,
    external force, eq. 33)."""
    nnfz, view = _view(controller)
    state, ref = obs.before, obs.reference
    t = state.step.astype(jnp.float32) * robot.ts
    premise, consequents, axis = _nnfz_parts(nnfz, view(state.controller)[1])
    x = tracking_error(obs.measured, ref) / nnfz.input_scales
    _, firing = anfis_forward(premise, consequents, x, nnfz.rules, coefficient_axis=axis)
    gains = view(obs.after.controller)[0]  # the decision taken at this sample is in force
    if scenario.force:
        force = jnp.linalg.norm(dist.world_force(scenario, state.disturbance, t)[0])
    else:
        force = jnp.zeros((), jnp.float32)
    ref_vel = jnp.stack([ref.v, ref.w])
    return {
        "gains": gains,
        "firing": firing,
        "force": force,
        "lyapunov": lyapunov_candidate(obs.error, state.plant.velocity, ref_vel),
    }


TRACES = batch.Traces(_observe)


@dataclass(frozen=True)
class TraceOptions:
    """The keyword options of :func:`trace`: the ``plant`` and the robot's parameters."""

    plant: str = "dynamic"
    robot: RobotParams | None = None


def trace(
    controller: Controller,
    reference: Reference,
    scenario: str | dist.Scenario = "nominal",
    duration: float = 30.0,
    robots: int = 8,
    key: Array | None = None,
    initial_offset: Any = None,
    **options: Any,
) -> Trace:
    """Simulate ``robots`` robots with a hybrid ``controller`` (a trained ``hybrid`` policy
    or ``hybrid_fixed()``) and record the :class:`Trace`. ``key``, ``initial_offset``
    (``None``: the random offsets of :func:`jaxtrack.rollout.simulate`), ``scenario`` and
    the options (:class:`TraceOptions`: ``plant``, ``robot``) mean what they mean for
    ``simulate``, which gives the same rollout."""
    o = TraceOptions(**options)
    robot = RobotParams() if o.robot is None else o.robot
    nnfz, _ = _view(controller)
    if isinstance(scenario, str):
        scenario = dist.scenario(scenario)
    scenario = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), scenario)
    robots = positive_int(robots, "robots")
    ok = isinstance(duration, int | float) and not isinstance(duration, bool)
    if not (ok and math.isfinite(duration) and duration >= robot.ts):
        raise ValueError(
            f"duration must be a number of seconds >= one sample ({robot.ts} s), got {duration!r}."
        )
    if initial_offset is not None:
        offsets = jnp.asarray(initial_offset, jnp.float32)
        if offsets.shape == (3,):
            offsets = jnp.tile(offsets, (robots, 1))
        if offsets.shape != (robots, 3) or not bool(jnp.all(jnp.isfinite(offsets))):
            raise ValueError(
                "initial_offset must be finite (dx, dy, dtheta) or an array of shape "
                f"({robots}, 3), got shape {tuple(offsets.shape)}."
            )
        initial_offset = offsets
    spec = batch.build_spec(
        controller,
        reference,
        batch.Request(
            duration=duration,
            plant=o.plant,
            scenario=scenario,
            initial_offset=initial_offset,
            robots=robots,
            key=jax.random.key(0) if key is None else key,
            robot=robot,
        ),
    )
    steps = spec.steps
    final, (record, out) = batch.run(spec, TRACES)
    rollout = Rollout(
        **vars(record),
        time=jnp.arange(steps, dtype=jnp.float32) * robot.ts,
        diverged=final.diverged,
        ts=float(robot.ts),
    )
    premise_after, consequents_after, axis = _nnfz_parts(
        nnfz, _view(controller)[1](final.controller)[1]
    )
    if axis is None:  # the adapting state's layout: 4 arrays (robots, 2, R)
        consequents_after = jnp.stack(consequents_after, axis=-2)
    else:
        premise_after = jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x, (robots, *x.shape)), premise_after
        )
        consequents_after = jnp.broadcast_to(consequents_after, (robots, *consequents_after.shape))
    v_d, w_d = rollout.reference_velocity[..., 0], rollout.reference_velocity[..., 1]
    logits = out["gains"][..., GAIN_SLICES["logits"]]
    return Trace(
        rollout=rollout,
        gains=out["gains"],
        weights=jax.nn.softmax(logits, axis=-1),
        firing=out["firing"],
        force=out["force"],
        curvature=w_d / jnp.maximum(jnp.abs(v_d), 1e-6),
        lyapunov=out["lyapunov"],
        offsets=unpad_robots(spec.offsets, robots),
        premise_before=nnfz.premise,
        premise_after=premise_after,
        consequents_before=nnfz.consequents,
        consequents_after=consequents_after,
        rules=nnfz.rules,
    )


def scenarios() -> dict[str, dist.Scenario]:
    """The five scenarios of section 5.4 as one superset scenario each (every component
    on, the inactive ones at magnitude zero, as the tracking environment draws them), so
    one compilation of :func:`trace` serves all five."""
    table = scenario_table()
    return {
        name: jax.tree_util.tree_map(lambda x, i=i: x[i], table)
        for i, name in enumerate(dist.SCENARIOS)
    }


def ring_offsets(key: Array, robots: int, radius: float, heading: float) -> Array:
    """Initial offsets ``(dx, dy, dtheta)`` at exactly ``radius`` (m) from the start, in
    a uniformly random direction, with the heading offset uniform in ``+-heading`` (rad)."""
    k_a, k_h = jax.random.split(key)
    angle = jax.random.uniform(k_a, (robots,), minval=-jnp.pi, maxval=jnp.pi)
    dtheta = jax.random.uniform(k_h, (robots,), minval=-heading, maxval=heading)
    return jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle), dtheta], axis=-1)


def best_baseline(
    names: Any,
    reference: Reference,
    scenario: str | dist.Scenario = "nominal",
    duration: float = 30.0,
    robots: int = 8,
    key: Array | None = None,
) -> tuple[str, Rollout, dict[str, float]]:
    """The fixed-gain registry controller among ``names`` with the lowest mean RMSE
    (``jaxtrack.metrics``) on ``reference``, with the same draws as :func:`trace` for
    the same arguments: its name, its rollout and every candidate's mean RMSE (m)."""
    unknown = [n for n in names if n not in REGISTRY]
    if unknown or not names:
        raise ValueError(
            f"baselines must be registry controllers ({', '.join(REGISTRY)}), got {list(names)!r}."
        )
    key = jax.random.key(0) if key is None else key
    plant = "dynamic"
    runs, rmse = {}, {}
    for name in names:
        run = simulate(REGISTRY[name](), reference, duration, plant, scenario, None, robots, key)
        rows = np.asarray(summarize(run)["rmse"], np.float64)
        ok = ~np.asarray(run.diverged)
        runs[name] = run
        rmse[name] = float(rows[ok].mean()) if ok.any() else math.inf
    best = min(rmse, key=rmse.get)
    return best, runs[best], rmse


# --------------------------------------------------------------------------------------
# Summaries (NumPy; for the notebook's markdown and the figures)
# --------------------------------------------------------------------------------------


def binned(x: Any, y: Any, bins: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean of ``y`` in ``bins`` equal-count bins of ``x`` (both flattened; ``y`` may
    carry a trailing axis): bin centres (median ``x``), means and standard deviations.
    Non-finite samples are left out."""
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(x.size, -1)
    keep = np.isfinite(x) & np.all(np.isfinite(y), axis=1)
    x, y = x[keep], y[keep]
    bins = positive_int(bins, "bins")
    if x.size < bins:
        raise ValueError(f"binned needs at least {bins} finite samples, got {x.size}.")
    order = np.argsort(x, kind="stable")
    groups = np.array_split(order, bins)
    centres = np.array([np.median(x[g]) for g in groups])
    means = np.stack([y[g].mean(axis=0) for g in groups])
    stds = np.stack([y[g].std(axis=0) for g in groups])
    return centres, means, stds


def weight_summary(tr: Trace) -> dict[str, Any]:
    """How much the fusion weights move: their mean over robots and time, the mean over
    robots of each weight's standard deviation in time, and the largest change of any
    weight between two samples (converged robots only)."""
    w = np.asarray(tr.weights, np.float64)[~np.asarray(tr.rollout.diverged)]
    return {
        "mean": dict(zip(("td3", "nnfz", "smc"), w.mean(axis=(0, 1)).tolist(), strict=True)),
        "std_in_time": dict(
            zip(("td3", "nnfz", "smc"), w.std(axis=1).mean(axis=0).tolist(), strict=True)
        ),
        "max_step_change": float(np.max(np.abs(np.diff(w, axis=1)))) if w.shape[1] > 1 else 0.0,
    }


def gain_spread(tr: Trace, centre: Any) -> dict[str, float]:
    """Per gain (:data:`GAIN_LABELS`), the mean over samples of ``|g - centre|``, as a
    fraction of ``|centre|`` where ``centre != 0`` (else in the gain's units): how far the
    agent moves each gain from ``centre`` (the ``hybrid-fixed`` gains, eq. 14)."""
    g = np.asarray(tr.gains, np.float64)[~np.asarray(tr.rollout.diverged)]
    c = np.asarray(centre, np.float64)
    dev = np.abs(g - c).mean(axis=(0, 1))
    scale = np.where(c != 0, np.abs(c), 1.0)
    return dict(zip(GAIN_LABELS, (dev / scale).tolist(), strict=True))


def rules_fired(tr: Trace, threshold: float = 0.05) -> np.ndarray:
    """Per channel, the fraction of the rules whose normalised activation exceeds
    ``threshold`` at some sample of some robot (eq. 20)."""
    f = np.asarray(tr.firing)
    return (f.max(axis=(0, 1)) > threshold).mean(axis=-1)


# --------------------------------------------------------------------------------------
# The run to inspect
# --------------------------------------------------------------------------------------
