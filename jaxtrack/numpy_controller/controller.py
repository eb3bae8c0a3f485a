"""A trained run's actor (ReLU MLP, tanh output), its decoding and held decision (and the
history of its last decisions when it was trained with one, ``jaxtrack.controllers.policy
.History``), and :class:`NumpyController`, which runs any exported controller one control
sample at a time.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .laws import (
    F32,
    Measurement,
    Reference,
    SMCGains,
    _clip,
    _stack,
    components,
    error_rates,
    kanayama_command,
    lqr_command,
    pd_command,
    smc_command,
    tracking_error,
)
from .nnfz import hybrid_command, nnfz_command, nnfz_init_state


def actor_layers(arrays) -> list:
    """``[(kernel (in, out), bias (out,)), ...]`` of an export's ``actor_kernel_i`` and
    ``actor_bias_i`` arrays (``actor_layers`` of them)."""
    n = int(arrays["actor_layers"])
    return [(arrays[f"actor_kernel_{i}"], arrays[f"actor_bias_{i}"]) for i in range(n)]


def actor(layers, obs):
    """The actor's MLP: ReLU hidden layers, tanh output (jaxtrack.rl.networks.Actor)."""
    x = obs
    for kernel, bias in layers[:-1]:
        x = np.maximum(x @ kernel + bias, 0)
    kernel, bias = layers[-1]
    return np.tanh(x @ kernel + bias)


def squash(p, a):
    """An action in [-1, 1] to the gains (``jaxtrack.controllers.structures.squash``)."""
    a = _clip(a, -1, 1)
    c = p["ranges_centre"]
    geometric = c * np.exp(a * np.where(a >= 0, p["log_up"], p["log_down"]))
    linear = c + a * np.where(a >= 0, p["ranges_high"] - c, c - p["ranges_low"])
    return np.where(p["ranges_log"], geometric, linear)


def observation(p, integral, e, rates, ref):
    """Eq. 13, scaled (``jaxtrack.tracking.observation``), for the error ``e``, its rates
    ``rates`` (eq. 7-9 at the measured velocity; both as :func:`~.laws.components`) and
    the error integral ``(..., 3)``; non-finite entries become 0."""
    clip = p["obs_integral_clip"]
    terms = (ref.v, ref.w, ref.dv, ref.dw)
    scaled = [
        *(x / scale for x, scale in zip(e, p["obs_error_scale"], strict=True)),
        *(x / scale for x, scale in zip(rates, p["obs_rate_scale"], strict=True)),
        *(_clip(x, -clip, clip) / clip for x in components(integral)),
        *(x / scale for x, scale in zip(terms, p["obs_reference_scale"], strict=True)),
    ]
    obs = _stack(*scaled)  # the batch shape of e1; the reference's terms broadcast
    return np.where(np.isfinite(obs), obs, F32(0))


def _as_f32(x):
    """``x`` as float32: a NumPy scalar where it has no axes (scalar arithmetic is the
    cheap kind), else an array."""
    if type(x) is F32:
        return x
    x = np.asarray(x, F32)
    return x[()] if x.ndim == 0 else x


def _reference(ref) -> Reference:
    if type(ref) is Reference:  # the common case, without the lookups by name
        return Reference(*map(_as_f32, ref))
    get = ref.get if isinstance(ref, Mapping) else lambda name: getattr(ref, name)
    try:
        return Reference(*(_as_f32(get(name)) for name in Reference._fields))
    except (AttributeError, KeyError, TypeError):
        raise ValueError(
            f"reference must have the fields {', '.join(Reference._fields)}, got "
            f"{type(ref).__name__}."
        ) from None


def _measurement(m) -> tuple[np.ndarray, np.ndarray]:
    if type(m) is Measurement:  # the common case, first
        pose, velocity = m
    elif isinstance(m, Mapping):
        pose, velocity = m.get("pose"), m.get("velocity")
    elif hasattr(m, "pose"):
        pose, velocity = m.pose, getattr(m, "velocity", None)
    else:
        pose, velocity = m
    pose, velocity = _as_f32(pose), _as_f32(velocity)
    if pose.shape[-1:] != (3,) or velocity.shape[-1:] != (2,):
        raise ValueError(
            f"measurement needs pose (..., 3) and velocity (..., 2), got {pose.shape} and "
            f"{velocity.shape}."
        )
    return pose, velocity


class NumpyController:
    """A controller loaded from an exported ``.npz`` (:func:`load`).

    ``init(robots=None)`` -> state (a dict of arrays; leading axis ``robots`` if given);
    ``step(state, measurement, reference) -> (u, state)``, with ``u`` the raw command
    ``(v, w)`` (float32, ``(2,)`` or ``(robots, 2)``). ``step`` never changes the state it is
    given."""

    def __init__(self, arrays: dict[str, np.ndarray], path: str = "<arrays>"):
        self.path = path
        self.kind = str(arrays["kind"])
        self.structure = str(arrays["structure"]) if self.kind == "policy" else None
        self.name = str(arrays["name"]) if "name" in arrays else self.kind
        p: dict[str, Any] = {}
        for key, value in arrays.items():
            if value.dtype.kind == "f":
                value = _as_f32(value)
            p[key] = value
        if "nnfz_scalars" in p:
            forgetting, p0, p_max, eta0, beta = (F32(x) for x in p["nnfz_scalars"])
            p.update(forgetting=forgetting, p0=p0, p_max=p_max, eta0=eta0, beta=beta)
            p["adapt"] = bool(p["nnfz_adapt"])
            p["nnfz_output_components"] = components(p["nnfz_output_scales"])
        if "phi" in p:
            p["phi_components"] = components(p["phi"])
        if "ranges_log" in p:
            log = p["ranges_log"].astype(bool)
            safe = lambda x: np.where(log, x, F32(1))  # noqa: E731
            p["ranges_log"] = log
            p["log_up"] = np.log(safe(p["ranges_high"]) / safe(p["ranges_centre"]))
            p["log_down"] = np.log(safe(p["ranges_centre"]) / safe(p["ranges_low"]))
        if "actor_layers" in p:
            p["layers"] = actor_layers(p)
            p["decision_interval"] = int(p["decision_interval"])
            p["ts"] = F32(p["ts"])
            # exports written before the history existed have none
            p["history"] = int(p["history"]) if "history" in p else 0
        if "lqr_v_floor" in p:
            p["lqr_v_floor"] = F32(p["lqr_v_floor"])
        self.params = p

    def __repr__(self) -> str:
        what = f"policy-{self.structure}" if self.kind == "policy" else self.kind
        return f"NumpyController({what!r}, from {self.path!r})"

    # The state ---------------------------------------------------------------------------

    def init(self, robots: int | None = None) -> dict[str, np.ndarray]:
        """The per-robot state (``{}`` for memoryless laws) for one robot, or with a
        leading axis of ``robots``."""
        if robots is not None and (not isinstance(robots, int) or robots < 1):
            raise ValueError(f"robots must be a positive integer or None, got {robots!r}.")
        shape = () if robots is None else (robots,)
        p, state = self.params, {}
        if self.kind in ("nnfz", "hybrid-fixed") or self.structure == "hybrid":
            state["nnfz"] = nnfz_init_state(p, shape)
        if self.kind == "policy":
            zero = np.zeros(shape + (self._action_size(),), F32)
            state["decoded"] = self._decode(zero)
            state["integral"] = np.zeros(shape + (3,), F32)
            state["sample"] = np.zeros(shape, np.int64)
            if p["history"]:
                width = self._action_size() + 4
                state["history_rows"] = np.zeros(shape + (p["history"], width), F32)
                state["history_action"] = zero
                state["history_command"] = np.zeros(shape + (2,), F32)
        return state

    def _action_size(self) -> int:
        return int(self.params[f"actor_bias_{int(self.params['actor_layers']) - 1}"].shape[0])

    def _decode(self, action):
        p = self.params
        if self.structure in ("hybrid", "td3-pd"):
            return squash(p, action)
        bound = p["limits"] if self.structure == "td3" else p["bound"]
        return _clip(action, -1, 1) * bound

    # One control sample ------------------------------------------------------------------

    def step(self, state: dict, measurement: Any, reference: Any) -> tuple[np.ndarray, dict]:
        """The raw command ``u = (v, w)`` for this sample and the next state."""
        pose, velocity = _measurement(measurement)
        ref = _reference(reference)
        p, kind = self.params, self.kind
        e = tracking_error(pose, ref)
        if kind == "kanayama":
            return _stack(*kanayama_command(p, e, ref)), state
        if kind == "pd":
            kp, kd = components(p["kp"]), components(p["kd"])
            return _stack(*pd_command(kp, kd, e, error_rates(e, velocity, ref), ref)), state
        if kind == "smc":
            gains = SMCGains(*(components(p[name]) for name in SMCGains._fields))
            return _stack(*smc_command(*gains, e, ref)), state
        if kind == "lqr":
            return _stack(*lqr_command(p, e, ref)), state
        if kind == "nnfz":
            teacher = SMCGains(*(components(p[name]) for name in SMCGains._fields))
            u, s = nnfz_command(p, state["nnfz"], e, ref, teacher)
            return _stack(*u), {**state, "nnfz": s}
        if kind == "hybrid-fixed":
            u, s = hybrid_command(p, p["hybrid_gains"], state["nnfz"], e, velocity, ref)
            return u, {**state, "nnfz": s}
        return self._policy_step(state, e, velocity, ref)

    def _policy_step(self, state, e, velocity, ref):
        p = self.params
        sample = state["sample"]
        decide = sample % p["decision_interval"] == 0
        decoded = state["decoded"]
        rates = error_rates(e, velocity, ref)
        new = dict(state)
        if decide if isinstance(decide, np.bool_) else decide.any():
            obs = observation(p, state["integral"], e, rates, ref)
            if p["history"]:
                new["history_rows"] = self._pushed(state, velocity, decide & (sample > 0))
                rows = new["history_rows"]
                obs = np.concatenate([obs, rows.reshape(rows.shape[:-2] + (-1,))], -1)
            action = actor(p["layers"], obs)
            fresh = self._decode(action)
            decoded = np.where(decide[..., None], fresh, decoded) if np.ndim(decide) else fresh
            if p["history"]:
                held = state["history_action"]
                new["history_action"] = np.where(decide[..., None], action, held)
        if self.structure == "hybrid":
            u, new["nnfz"] = hybrid_command(p, decoded, state["nnfz"], e, velocity, ref, rates)
        elif self.structure == "td3":
            u = decoded
        elif self.structure == "td3-pd":
            gains = components(decoded)
            u = _stack(*pd_command(gains[:3], gains[3:], e, rates, ref))
        else:
            u = _stack(*lqr_command(p, e, ref)) + decoded
        clip = p["obs_integral_clip"]
        integral = zip(components(state["integral"]), e, strict=True)
        new["integral"] = _stack(*(_clip(i + p["ts"] * e_i, -clip, clip) for i, e_i in integral))
        new["decoded"] = decoded
        new["sample"] = sample + 1
        if p["history"]:
            new["history_command"] = np.asarray(u, F32)
        return u, new

    def _pushed(self, state, velocity, push):
        """The history's rows with the interval that ends now as the newest, where ``push``."""
        limits = self.params["obs_reference_scale"][:2]
        command = state["history_command"] / limits
        row = np.concatenate([state["history_action"], command, velocity / limits], -1)
        row = np.where(np.isfinite(row), row, F32(0)).astype(F32)
        rows = state["history_rows"]
        moved = np.concatenate([row[..., None, :], rows[..., :-1, :]], -2)
        return np.where(np.asarray(push)[..., None, None], moved, rows)
