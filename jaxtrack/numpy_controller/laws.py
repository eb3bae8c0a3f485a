"""The tracking errors (eq. 5-9) and the fixed laws in NumPy: Kanayama's, the PD of eq. 14,
the corrected SMC (eq. 25-30) and the scheduled LQR, on the :class:`Measurement` and
:class:`Reference` a robot gives at each control step.

The errors, their rates, the feed-forward, the gains and the commands are passed as lists of
their :func:`components` (``[e1, e2, e3]``, ``[v, w]``): float32 scalars for one robot,
``(robots,)`` arrays for many, so that one robot's cycle costs NumPy scalar arithmetic
rather than a NumPy call per small array, with the float32 operations of the array form.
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
    """The corrected SMC's gains ``(lambda, eta, phi)`` (eq. 25-30), each as its two
    :func:`components`: the NNFZ's teacher (``jaxtrack.controllers.smc.SMCGains``)."""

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
    """``np.stack(xs, -1)`` of float32 values, the shape of the first (the others
    broadcast to it), without ``np.stack``'s Python overhead."""
    out = np.empty(_shape(xs[0]) + (len(xs),), F32)
    for i, x in enumerate(xs):
        out[..., i] = x
    return out


def _shape(x) -> tuple:
    """``np.shape(x)`` of a NumPy value or Python number, at a tenth of its cost."""
    return getattr(x, "shape", ())


def components(x) -> list:
    """The last axis of ``x`` as a list: float32 scalars for one robot (``x`` of shape
    ``(n,)``), arrays of the leading shape for many (``(robots, n)``). The laws below
    compute on these components, so one robot's arithmetic runs on NumPy scalars (much
    cheaper than a NumPy call on a small array) and many robots' on arrays, with the same
    float32 operations in the same order either way."""
    t = x.T if x.ndim <= 2 else np.moveaxis(x, -1, 0)
    return [t[i] for i in range(t.shape[0])]


def _where(condition, a, b):
    """``np.where`` that stays a scalar for one robot."""
    if isinstance(condition, np.bool_):
        return a if condition else b
    return np.where(condition, a, b)


def _clip(x, low, high):
    """``min(max(x, low), high)``, NaN kept; a scalar for one robot."""
    if isinstance(x, np.floating):
        return min(max(x, low), high)
    return np.minimum(np.maximum(x, low), high)


_ONE = F32(1)


#: pi and 2 pi in float32: what NumPy 2 rounds the Python floats to next to a float32
#: value, and NumPy 1 would instead promote to float64 on the one-robot (scalar) path.
_PI_32, _TWO_PI_32 = F32(_PI), F32(2 * _PI)


def wrap_angle(a):
    """To (-pi, pi], as ``jaxtrack.robot.wrap_angle``: ``a - 2 pi round(a / 2 pi)``."""
    w = a - _TWO_PI_32 * np.rint(a / _TWO_PI_32)
    return _where(w <= -_PI_32, w + _TWO_PI_32, w)


def tracking_error(pose, ref) -> list:
    """Eq. 5-6: the robot-frame error ``[e1, e2, e3]`` (:func:`components`) of the pose
    ``(..., 3)``."""
    x, y, theta = components(pose)
    ex, ey = ref.x - x, ref.y - y
    c, s = np.cos(theta), np.sin(theta)
    return [c * ex + s * ey, -s * ex + c * ey, wrap_angle(ref.theta - theta)]


def error_rates(e, velocity, ref) -> list:
    """Eq. 7-9 at body velocity ``(v, w)`` (``(..., 2)``), as components."""
    v, w = components(velocity)
    e1, e2, e3 = e
    return [e2 * w - v + ref.v * np.cos(e3), -e1 * w + ref.v * np.sin(e3), ref.w - w]


def feed_forward(e, ref) -> list:
    """``[v_d cos e3, w_d]``."""
    return [ref.v * np.cos(e[2]), ref.w]


def kanayama_command(g, e, ref) -> list:
    """Kanayama's law: feed-forward plus ``(kx e1, v_d (ky e2 + ktheta sin e3))``."""
    ff_v, ff_w = feed_forward(e, ref)
    v = ff_v + g["kx"] * e[0]
    w = ff_w + ref.v * (g["ky"] * e[1] + g["ktheta"] * np.sin(e[2]))
    return [v, w]


def pd_command(kp, kd, e, rates, ref, ff=None) -> list:
    """The PD law of eq. 14 on the gains' components ``kp, kd`` (3 each):
    ``v = v_d cos e3 + Kp1 e1 + Kd1 de1``, ``w = w_d + Kp2 e2 + Kp3 e3 + Kd2 de2 + Kd3 de3``."""
    ff_v, ff_w = feed_forward(e, ref) if ff is None else ff
    p = [k * x for k, x in zip(kp, e, strict=True)]  # the six products, per error component
    d = [k * x for k, x in zip(kd, rates, strict=True)]
    return [ff_v + p[0] + d[0], ff_w + (p[1] + p[2]) + (d[1] + d[2])]


def smc_command(lam, eta, phi, e, ref, ff=None) -> list:
    """The corrected SMC (eq. 25-30; ``jaxtrack.controllers.smc``) on the gains'
    components (2 each): ``u_eq`` of eq. 27, ``s = de(u_eq) + lambda e`` and
    ``u = u_eq + eta sat(s / phi)`` (``ff``: the feed-forward, if already computed)."""
    ff_v, ff_w = feed_forward(e, ref) if ff is None else ff
    e1, e2, e3 = e
    lam_e1, lam_e2 = lam[0] * e1, lam[1] * e2
    v_eq, w_eq = ff_v + lam_e1, ff_w + lam_e2
    # ff_v is v_d cos e3
    s1 = e2 * w_eq - v_eq + ff_v + lam_e1
    s2 = -e1 * w_eq + ref.v * np.sin(e3) + lam_e2
    return [
        v_eq + eta[0] * _clip(s1 / phi[0], -_ONE, _ONE),
        w_eq + eta[1] * _clip(s2 / phi[1], -_ONE, _ONE),
    ]


def _locate(axis, x):
    x = _clip(x, axis[0], axis[-1])
    i = _clip(np.searchsorted(axis, x) - 1, 0, axis.shape[0] - 2)
    return i, (x - axis[i]) / (axis[i + 1] - axis[i])


def lqr_command(p, e, ref) -> list:
    """The scheduled LQR: ``(v_d cos e3, w_d) - K(max(v_d, v_floor), w_d) e`` with ``K``
    interpolated bilinearly in the exported gain table (clamped to its grid)."""
    v_sched = np.maximum(ref.v, p["lqr_v_floor"])
    i, a = _locate(p["lqr_v_axis"], v_sched)
    j, b = _locate(p["lqr_w_axis"], np.asarray(ref.w, F32))
    t = p["lqr_table"]
    a, b = a[..., None, None], b[..., None, None]
    k = (1 - a) * (1 - b) * t[i, j] + a * (1 - b) * t[i + 1, j]
    k = k + (1 - a) * b * t[i, j + 1] + a * b * t[i + 1, j + 1]
    return components(_stack(*feed_forward(e, ref)) - (k @ _stack(*e)[..., None])[..., 0])


def softmax(x):
    z = np.exp(x - np.maximum.reduce(x, axis=-1, keepdims=True))
    return z / np.add.reduce(z, axis=-1, keepdims=True)
