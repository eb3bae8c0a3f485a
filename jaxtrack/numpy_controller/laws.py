"""The tracking errors (eq. 5-9) and the fixed laws in NumPy: Kanayama's, the PD of eq. 14,
the corrected SMC (eq. 25-30) and the scheduled LQR, on the :class:`Measurement` and
:class:`Reference` a robot gives at each control step.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

F32 = np.float32
_PI = math.pi


class Measurement(NamedTuple):
    """What the controller sees: measured pose ``(x, y, theta)`` and body ``(v, w)``."""

    pose: Any
    velocity: Any


class SMCGains(NamedTuple):
    """The corrected SMC's gains ``(lambda, eta, phi)`` (eq. 25-30), each ``(..., 2)``:
    the NNFZ's teacher (``jaxtrack.controllers.smc.SMCGains``)."""

    lam: Any
    eta: Any
    phi: Any


class Reference(NamedTuple):
    """The reference at this control step: pose, speeds ``v_d, w_d`` and their rates."""

    x: Any
    y: Any
    theta: Any
    v: Any
    w: Any
    dv: Any
    dw: Any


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
    ex, ey, theta = ref.x - pose[..., 0], ref.y - pose[..., 1], pose[..., 2]
    c, s = np.cos(theta), np.sin(theta)
    return _stack(c * ex + s * ey, -s * ex + c * ey, wrap_angle(ref.theta - theta))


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
    p, d = kp * e, kd * rates  # the six products, per error component
    v = ff[..., 0] + p[..., 0] + d[..., 0]
    w = ff[..., 1] + (p[..., 1] + p[..., 2]) + (d[..., 1] + d[..., 2])
    return _stack(v, w)


def _clip(x, low, high):
    return np.minimum(np.maximum(x, low), high)


def smc_command(lam, eta, phi, e, ref, ff=None):
    """The corrected SMC (eq. 25-30; ``jaxtrack.controllers.smc``): ``u_eq`` of eq. 27,
    ``s = de(u_eq) + lambda e`` and ``u = u_eq + eta sat(s / phi)`` (``ff``: the
    feed-forward, if already computed)."""
    ff = feed_forward(e, ref) if ff is None else ff
    e1, e2 = e[..., 0], e[..., 1]
    lam_e = lam * e[..., :2]  # (lambda1 e1, lambda2 e2)
    u_eq = ff + lam_e
    v_eq, w_eq = u_eq[..., 0], u_eq[..., 1]
    # ff[..., 0] is v_d cos e3
    s = _stack(e2 * w_eq - v_eq + ff[..., 0], -e1 * w_eq + ref.v * np.sin(e[..., 2])) + lam_e
    return u_eq + eta * _clip(s / phi, -1, 1)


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
    z = np.exp(x - np.maximum.reduce(x, axis=-1, keepdims=True))
    return z / np.add.reduce(z, axis=-1, keepdims=True)
