"""A jaxtrack controller in NumPy alone, for deployment (docs/DEPLOY.md).

This file imports NumPy and the standard library only, and nothing of jaxtrack: ``python -m
jaxtrack.export RUN OUT --format numpy`` copies it into ``OUT/jaxtrack_controller.py``
beside the weights, ``OUT/controller.npz``, so a robot runs the controller with NumPy
installed and nothing else::

    import sys; sys.path.insert(0, "OUT")
    import jaxtrack_controller as jc

    controller = jc.load("OUT")  # the directory, or the .npz itself
    state = controller.init()  # one robot; init(robots=N) for N at once
    u, state = controller.step(state, jc.Measurement(pose, velocity), jc.Reference(...))

It mirrors the JAX interface ``init(params, key) -> state`` and ``apply(params, state,
measurement, reference_sample) -> (u, state)`` of ``jaxtrack.controllers.base``:
``measurement`` holds the measured pose ``(x, y, theta)`` and body velocities ``(v, w)``,
``reference`` the reference sample ``(x, y, theta, v, w, dv, dw)`` at this control step
(``jaxtrack.references.ReferenceSample``), and ``u = (v, w)`` is the raw command, before
the robot's saturation and rate limits. Every array may carry a leading robot axis
(``init(robots=N)``; then pose ``(N, 3)``, reference fields ``(N,)`` or scalars).

What it computes, in float32 like the JAX controller (the equations are the paper's):

* the errors of eq. 5-9 and the feed-forward ``(v_d cos e3, w_d)``;
* ``kanayama``, ``pd`` (eq. 14), the corrected ``smc`` (eq. 25-30), the scheduled ``lqr``
  (its gain table interpolated bilinearly), ``nnfz`` (the ANFIS of eq. 18-21 adapting
  online: local RLS on the consequents, the premise gradient step of eq. 22-24) and
  ``hybrid-fixed`` (PD, NNFZ and SMC fused by the SoftMax of eq. 31-32);
* a trained run (``policy``): every ``decision_interval`` samples the eq. 13 observation
  goes through the actor's MLP (ReLU layers, tanh output), the action is decoded into the
  structure's gains (``hybrid``), command (``td3``) or LQR residual (``lqr-rl``), and held
  in between; the error integral of eq. 13 advances every sample.

``tests/test_numpy_export.py`` checks it against the JAX controllers in closed loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

#: Version of the ``.npz`` layout; :func:`load` refuses any other.
FORMAT_VERSION = 1
#: File names that ``python -m jaxtrack.export --format numpy`` writes.
WEIGHTS_FILE = "controller.npz"
MODULE_FILE = "jaxtrack_controller.py"

F32 = np.float32
_PI = math.pi
#: Packed 4 x 4 symmetric covariance: the upper triangle, row by row (as jaxtrack's RLS).
PACKED = tuple((i, j) for i in range(4) for j in range(i, 4))
_UNPACK = np.array([[PACKED.index((min(i, j), max(i, j))) for j in range(4)] for i in range(4)])
_DIAG = np.array([PACKED.index((i, i)) for i in range(4)])
_PI_, _PJ_ = np.array([i for i, _ in PACKED]), np.array([j for _, j in PACKED])
#: Smallest membership-function width, log (jaxtrack.controllers.anfis.MIN_WIDTH = 0.05).
_LOG_MIN_WIDTH = F32(math.log(0.05))


class Measurement(NamedTuple):
    """What the controller sees: measured pose ``(x, y, theta)`` and body ``(v, w)``."""

    pose: Any
    velocity: Any


class Reference(NamedTuple):
    """The reference at this control step: pose, speeds ``v_d, w_d`` and their rates."""

    x: Any
    y: Any
    theta: Any
    v: Any
    w: Any
    dv: Any
    dw: Any


#: The adapting NNFZ's arrays (its premises, consequents, RLS settings and scales).
NNFZ_ARRAYS = (
    "nnfz_centres",
    "nnfz_log_widths",
    "nnfz_consequents",
    "nnfz_inputs",
    "nnfz_scalars",
    "nnfz_input_scales",
    "nnfz_output_scales",
    "nnfz_adapt",
)
#: Arrays every file of each kind must hold (besides ``format_version`` and ``kind``).
REQUIRED = {
    "kanayama": ("kx", "ky", "ktheta"),
    "pd": ("kp", "kd"),
    "smc": ("lam", "eta", "phi"),
    "lqr": ("lqr_table", "lqr_v_axis", "lqr_w_axis", "lqr_v_floor"),
    "nnfz": (
        *NNFZ_ARRAYS,
        "lam",
        "eta",
        "phi",
    ),
    "hybrid-fixed": (
        "hybrid_gains",
        "phi",
        *NNFZ_ARRAYS,
    ),
}
#: A trained run: the actor, the held decision and one structure's arrays.
POLICY_REQUIRED = (
    "structure",
    "actor_layers",
    "decision_interval",
    "ts",
    "obs_error_scale",
    "obs_rate_scale",
    "obs_integral_clip",
    "obs_reference_scale",
)
STRUCTURE_REQUIRED = {
    "hybrid": (
        "ranges_low",
        "ranges_centre",
        "ranges_high",
        "ranges_log",
        "phi",
        *NNFZ_ARRAYS,
    ),
    "td3": ("limits",),
    "lqr-rl": ("bound", "lqr_table", "lqr_v_axis", "lqr_w_axis", "lqr_v_floor"),
}


# --------------------------------------------------------------------------------------
# Errors (eq. 5-9) and the laws
# --------------------------------------------------------------------------------------


def _stack(*xs):
    """``np.stack(xs, -1)`` of float32 arrays, the shape of the first (the others
    broadcast to it), without ``np.stack``'s Python overhead."""
    out = np.empty(np.shape(xs[0]) + (len(xs),), F32)
    for i, x in enumerate(xs):
        out[..., i] = x
    return out


def wrap_angle(a):
    """To (-pi, pi], as ``jaxtrack.robot.wrap_angle``: ``a - 2 pi round(a / 2 pi)``."""
    w = a - 2 * _PI * np.round(a / (2 * _PI))
    return np.where(w <= -_PI, w + 2 * _PI, w)


def tracking_error(pose, ref):
    """Eq. 5-6: the robot-frame error ``(e1, e2, e3)``, shape ``(..., 3)``."""
    ex, ey = ref.x - pose[..., 0], ref.y - pose[..., 1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return _stack(c * ex + s * ey, -s * ex + c * ey, wrap_angle(ref.theta - pose[..., 2]))


def error_rates(e, velocity, ref):
    """Eq. 7-9 at body velocity ``(v, w)``."""
    v, w = velocity[..., 0], velocity[..., 1]
    e1, e2, e3 = e[..., 0], e[..., 1], e[..., 2]
    return _stack(e2 * w - v + ref.v * np.cos(e3), -e1 * w + ref.v * np.sin(e3), ref.w - w)


def feed_forward(e, ref):
    """``(v_d cos e3, w_d)``."""
    return _stack(ref.v * np.cos(e[..., 2]), ref.w)


def kanayama_command(g, e, ref):
    """Kanayama's law: feed-forward plus ``(kx e1, v_d (ky e2 + ktheta sin e3))``."""
    ff = feed_forward(e, ref)
    v = ff[..., 0] + g["kx"] * e[..., 0]
    w = ff[..., 1] + ref.v * (g["ky"] * e[..., 1] + g["ktheta"] * np.sin(e[..., 2]))
    return _stack(v, w)


def pd_command(kp, kd, e, rates, ref, ff=None):
    """The PD law of eq. 14: ``v = v_d cos e3 + Kp1 e1 + Kd1 de1``,
    ``w = w_d + Kp2 e2 + Kp3 e3 + Kd2 de2 + Kd3 de3``."""
    ff = feed_forward(e, ref) if ff is None else ff
    v = ff[..., 0] + kp[..., 0] * e[..., 0] + kd[..., 0] * rates[..., 0]
    w = (
        ff[..., 1]
        + (kp[..., 1] * e[..., 1] + kp[..., 2] * e[..., 2])
        + (kd[..., 1] * rates[..., 1] + kd[..., 2] * rates[..., 2])
    )
    return _stack(v, w)


def _clip(x, low, high):
    return np.minimum(np.maximum(x, low), high)


def smc_command(lam, eta, phi, e, ref, ff=None):
    """The corrected SMC (eq. 25-30; ``jaxtrack.controllers.smc``): ``u_eq`` of eq. 27,
    ``s = de(u_eq) + lambda e`` and ``u = u_eq + eta sat(s / phi)`` (``ff``: the
    feed-forward, if already computed)."""
    ff = feed_forward(e, ref) if ff is None else ff
    e1, e2, e3 = e[..., 0], e[..., 1], e[..., 2]
    v_eq = ff[..., 0] + lam[..., 0] * e1
    w_eq = ff[..., 1] + lam[..., 1] * e2
    s1 = (e2 * w_eq - v_eq + ref.v * np.cos(e3)) + lam[..., 0] * e1
    s2 = (-e1 * w_eq + ref.v * np.sin(e3)) + lam[..., 1] * e2
    v = v_eq + eta[..., 0] * _clip(s1 / phi[..., 0], -1, 1)
    w = w_eq + eta[..., 1] * _clip(s2 / phi[..., 1], -1, 1)
    return _stack(v, w)


def _locate(axis, x):
    x = _clip(x, axis[0], axis[-1])
    i = _clip(np.searchsorted(axis, x) - 1, 0, axis.shape[0] - 2)
    return i, (x - axis[i]) / (axis[i + 1] - axis[i])


def lqr_command(p, e, ref):
    """The scheduled LQR: ``(v_d cos e3, w_d) - K(max(v_d, v_floor), w_d) e`` with ``K``
    interpolated bilinearly in the exported gain table (clamped to its grid)."""
    v_sched = np.maximum(ref.v, p["lqr_v_floor"])
    i, a = _locate(p["lqr_v_axis"], v_sched)
    j, b = _locate(p["lqr_w_axis"], np.asarray(ref.w, F32))
    t = p["lqr_table"]
    a, b = a[..., None, None], b[..., None, None]
    k = (1 - a) * (1 - b) * t[i, j] + a * (1 - b) * t[i + 1, j]
    k = k + (1 - a) * b * t[i, j + 1] + a * b * t[i + 1, j + 1]
    return feed_forward(e, ref) - (k @ e[..., None])[..., 0]


def softmax(x):
    z = np.exp(x - x.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------
# The NNFZ: ANFIS forward pass and online adaptation (eq. 18-24)
# --------------------------------------------------------------------------------------


def nnfz_init_state(p, shape=()):
    """The pre-trained premises and consequents and ``P = p0 I`` (packed), ``k = 0``."""
    consequents = np.moveaxis(p["nnfz_consequents"], 1, 0)  # (4, 2, R)
    covariance = np.zeros((len(PACKED),) + consequents.shape[1:], F32)
    covariance[_DIAG] = p["p0"]
    tile = lambda x: np.array(np.broadcast_to(x, shape + x.shape))  # noqa: E731
    return {
        "centres": tile(p["nnfz_centres"]),
        "log_widths": tile(p["nnfz_log_widths"]),
        "consequents": tile(consequents),
        "covariance": tile(covariance),
        "k": np.zeros(shape, np.int32),
    }


def _log_firing(log_mu):
    """Eq. 19 in log space on the grid (first input slowest): ``(..., channels, R)``."""
    total = log_mu[..., 0, :]
    for i in range(1, log_mu.shape[-2]):
        total = (total[..., :, None] + log_mu[..., i, None, :]).reshape(total.shape[:-1] + (-1,))
    return total


def _combine(coefficients, phi):
    """``sum_i coefficients[i] phi_i``: ``coefficients`` ``(..., 4, 2, R)``, ``phi`` (..., 4)."""
    return np.einsum("...icr,...i->...cr", coefficients, phi)


def nnfz_step(p, s, x, target):
    """One online step of the ANFIS for scaled errors ``x`` (..., 3) and the teacher's
    normalised correction ``target`` (..., 2): the a-priori output ``y`` (..., 2), then the
    local RLS on the consequents and ``premise -= eta(k) dE/dpremise`` (eq. 22-24)."""
    centres, log_widths, theta = s["centres"], s["log_widths"], s["consequents"]
    x_rule = x[..., p["nnfz_inputs"]]  # (..., 2, n_in)
    phi = np.concatenate([np.ones(x.shape[:-1] + (1,), F32), x], -1)  # (..., 4)
    inv_var = np.exp(-2 * log_widths)
    offset = x_rule[..., None] - centres
    wbar = softmax(_log_firing(-0.5 * offset**2 * inv_var))  # (..., 2, R)
    f = _combine(theta, phi)
    y = (wbar * f).sum(-1)  # (..., 2), eq. 21
    if not p["adapt"]:
        return y, s
    # Premise gradient of E = 1/2 (target - y)^2 (eq. 23), in closed form.
    n_in, n_mfs = centres.shape[-2], centres.shape[-1]
    g = -(target - y)[..., None] * wbar * (f - y[..., None])
    g = g.reshape(g.shape[:-1] + (n_mfs,) * n_in)
    axes = [tuple(-n_in + a for a in range(n_in) if a != i) for i in range(n_in)]
    d_log_mu = np.stack([g.sum(axis=ax) for ax in axes], -2)
    # Local RLS with forgetting, P_j packed (jaxtrack.controllers.anfis.rls).
    cov = s["covariance"]  # (..., 10, 2, R)
    full = cov[..., _UNPACK, :, :]  # (..., 4, 4, 2, R)
    p_phi = np.einsum("...ijcr,...j->...icr", full, phi)  # (..., 4, 2, R)
    phi_b = phi[..., :, None, None]
    forgetting, p_max = p["forgetting"], p["p_max"]
    scale = wbar / (forgetting + wbar * (p_phi * phi_b).sum(-3))
    error = target[..., None] - f
    theta = theta + (scale * error)[..., None, :, :] * p_phi
    trace = cov[..., _DIAG, :, :].sum(-3) - scale * (p_phi * p_phi).sum(-3)
    factor = np.minimum(1 / forgetting, 4 * p_max / trace)
    outer = (factor * scale)[..., None, :, :]
    cov = factor[..., None, :, :] * cov - outer * p_phi[..., _PI_, :, :] * p_phi[..., _PJ_, :, :]
    # Eq. 22 with the rate of eq. 24, widths floored.
    eta = p["eta0"] / (1 + p["beta"] * np.sqrt(s["k"].astype(F32)))
    eta = eta[..., None, None, None]
    centres = centres - eta * (d_log_mu * offset * inv_var)
    log_widths = np.maximum(log_widths - eta * (d_log_mu * offset**2 * inv_var), _LOG_MIN_WIDTH)
    new = {
        "centres": centres,
        "log_widths": log_widths,
        "consequents": theta,
        "covariance": cov,
        "k": s["k"] + 1,
    }
    return y, new


def nnfz_command(p, s, e, ref, lam, eta, phi, ff=None, u_smc=None):
    """``u = (v_d cos e3, w_d) + OUTPUT_SCALES y`` with the teacher SMC ``(lam, eta, phi)``
    (its command ``u_smc``, if already computed) driving the update (feedback-error
    learning)."""
    ff = feed_forward(e, ref) if ff is None else ff
    out = p["nnfz_output_scales"]
    u_smc = smc_command(lam, eta, phi, e, ref, ff) if u_smc is None else u_smc
    target = (u_smc - ff) / out
    y, s = nnfz_step(p, s, e / p["nnfz_input_scales"], target)
    return ff + out * y, s


def hybrid_command(p, gains, s, e, velocity, ref, rates=None):
    """Eq. 31-32: ``u = softmax(alpha) . (u_TD3, u_NNFZ, u_SMC)`` for the flat gains
    ``(kp 3, kd 3, lam 2, eta 2, logits 3)`` (eq. 14); the SMC with the agent's
    ``lambda, eta`` is also the NNFZ's teacher."""
    kp, kd, lam = gains[..., 0:3], gains[..., 3:6], gains[..., 6:8]
    eta, logits = gains[..., 8:10], gains[..., 10:13]
    ff = feed_forward(e, ref)
    rates = error_rates(e, velocity, ref) if rates is None else rates
    u_td3 = pd_command(kp, kd, e, rates, ref, ff)
    u_smc = smc_command(lam, eta, p["phi"], e, ref, ff)
    u_nnfz, s = nnfz_command(p, s, e, ref, lam, eta, p["phi"], ff, u_smc)
    commands = np.stack([u_td3, u_nnfz, u_smc], -2)
    return (softmax(logits)[..., None, :] @ commands)[..., 0, :], s


# --------------------------------------------------------------------------------------
# A trained run: actor, decoding, held decision
# --------------------------------------------------------------------------------------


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
    ``rates`` (eq. 7-9 at the measured velocity) and the error integral; non-finite
    entries become 0."""
    clip = p["obs_integral_clip"]
    terms = np.stack(np.broadcast_arrays(ref.v, ref.w, ref.dv, ref.dw), -1)
    terms = np.broadcast_to(terms, e.shape[:-1] + (4,))
    obs = np.concatenate(
        [
            e / p["obs_error_scale"],
            rates / p["obs_rate_scale"],
            _clip(integral, -clip, clip) / clip,
            terms / p["obs_reference_scale"],
        ],
        -1,
    )
    return np.where(np.isfinite(obs), obs, F32(0))


# --------------------------------------------------------------------------------------
# The controller and its file
# --------------------------------------------------------------------------------------


def _as_f32(x):
    return np.asarray(x, F32)


def _reference(ref) -> Reference:
    get = ref.get if isinstance(ref, Mapping) else lambda name: getattr(ref, name)
    try:
        return Reference(*(_as_f32(get(name)) for name in Reference._fields))
    except (AttributeError, KeyError, TypeError):
        raise ValueError(
            f"reference must have the fields {', '.join(Reference._fields)}, got "
            f"{type(ref).__name__}."
        ) from None


def _measurement(m) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(m, Mapping):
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
                value = value.astype(F32)
            p[key] = value
        if "nnfz_scalars" in p:
            forgetting, p0, p_max, eta0, beta = (F32(x) for x in p["nnfz_scalars"])
            p.update(forgetting=forgetting, p0=p0, p_max=p_max, eta0=eta0, beta=beta)
            p["adapt"] = bool(p["nnfz_adapt"])
        if "ranges_log" in p:
            log = p["ranges_log"].astype(bool)
            safe = lambda x: np.where(log, x, F32(1))  # noqa: E731
            p["ranges_log"] = log
            p["log_up"] = np.log(safe(p["ranges_high"]) / safe(p["ranges_centre"]))
            p["log_down"] = np.log(safe(p["ranges_centre"]) / safe(p["ranges_low"]))
        if "actor_layers" in p:
            n = int(p["actor_layers"])
            p["layers"] = [(p[f"actor_kernel_{i}"], p[f"actor_bias_{i}"]) for i in range(n)]
            p["decision_interval"] = int(p["decision_interval"])
            p["ts"] = F32(p["ts"])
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
        return state

    def _action_size(self) -> int:
        return int(self.params[f"actor_bias_{int(self.params['actor_layers']) - 1}"].shape[0])

    def _decode(self, action):
        p = self.params
        if self.structure == "hybrid":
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
            return kanayama_command(p, e, ref), state
        if kind == "pd":
            return pd_command(p["kp"], p["kd"], e, error_rates(e, velocity, ref), ref), state
        if kind == "smc":
            return smc_command(p["lam"], p["eta"], p["phi"], e, ref), state
        if kind == "lqr":
            return lqr_command(p, e, ref), state
        if kind == "nnfz":
            u, s = nnfz_command(p, state["nnfz"], e, ref, p["lam"], p["eta"], p["phi"])
            return u, {**state, "nnfz": s}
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
        if np.any(decide):
            obs = observation(p, state["integral"], e, rates, ref)
            fresh = self._decode(actor(p["layers"], obs))
            decoded = np.where(decide[..., None], fresh, decoded) if np.ndim(decide) else fresh
        new = dict(state)
        if self.structure == "hybrid":
            u, new["nnfz"] = hybrid_command(p, decoded, state["nnfz"], e, velocity, ref, rates)
        elif self.structure == "td3":
            u = decoded
        else:
            u = lqr_command(p, e, ref) + decoded
        clip = p["obs_integral_clip"]
        new["integral"] = _clip(state["integral"] + p["ts"] * e, -clip, clip)
        new["decoded"] = decoded
        new["sample"] = sample + 1
        return u, new


def check_arrays(arrays: Mapping[str, np.ndarray], path: str = "<arrays>") -> None:
    """Refuse (one sentence, ``ValueError``) arrays of another format version, of an
    unknown kind or with a missing array."""
    if "format_version" not in arrays:
        raise ValueError(f"{path} is not a jaxtrack NumPy controller (no format_version).")
    version = int(arrays["format_version"])
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format version {version}, but this module reads version "
            f"{FORMAT_VERSION}; export the controller again with this jaxtrack."
        )
    kind = str(arrays["kind"]) if "kind" in arrays else None
    if kind == "policy":
        structure = str(arrays["structure"]) if "structure" in arrays else None
        if structure is not None and structure not in STRUCTURE_REQUIRED:
            raise ValueError(f"{path} holds an unknown policy structure {structure!r}.")
        needed = POLICY_REQUIRED + STRUCTURE_REQUIRED.get(structure, ())
        if "actor_layers" in arrays:
            n = int(arrays["actor_layers"])
            needed += tuple(f"actor_{w}_{i}" for i in range(n) for w in ("kernel", "bias"))
    elif kind in REQUIRED:
        needed = REQUIRED[kind]
    else:
        raise ValueError(f"{path} holds an unknown controller kind {kind!r}.")
    missing = [name for name in needed if name not in arrays]
    if missing:
        raise ValueError(
            f"{path} lacks the array(s) {', '.join(missing)} of a {kind!r} controller; export "
            "it again."
        )


def load(path: str | Path) -> NumpyController:
    """The controller in ``path``: an exported directory (its ``controller.npz``) or the
    ``.npz`` file. Refuses (one sentence, ``ValueError``) a missing or unreadable file,
    another format version, or a missing array."""
    path = Path(path)
    if path.is_dir():
        path = path / WEIGHTS_FILE
    if not path.is_file():
        raise ValueError(f"{path} does not exist; export a controller there first.")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"{path} is not a readable .npz file ({error}).") from None
    check_arrays(arrays, str(path))
    return NumpyController(arrays, str(path))
