"""The NNFZ in NumPy: the ANFIS forward pass and its online adaptation (eq. 18-24; local RLS
on the consequents, the premise gradient step), and the hybrid's SoftMax fusion of PD,
NNFZ and SMC (eq. 31-32).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .laws import (
    F32,
    Reference,
    SMCGains,
    _stack,
    components,
    error_rates,
    feed_forward,
    pd_command,
    smc_command,
    softmax,
)

#: Packed 4 x 4 symmetric covariance: the upper triangle, row by row (as jaxtrack's RLS).
PACKED = tuple((i, j) for i in range(4) for j in range(i, 4))
_UNPACK = np.array([[PACKED.index((min(i, j), max(i, j))) for j in range(4)] for i in range(4)])
_DIAG = np.array([PACKED.index((i, i)) for i in range(4)])
_PI_, _PJ_ = np.array([i for i, _ in PACKED]), np.array([j for _, j in PACKED])
#: Smallest membership-function width, log (jaxtrack.controllers.anfis.MIN_WIDTH = 0.05).
_LOG_MIN_WIDTH = F32(math.log(0.05))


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


#: ``x.sum(axis)`` without the Python wrapper of ``ndarray.sum`` (the same reduction).
_sum = np.add.reduce
try:  # ``np.einsum`` without its dispatch wrapper (NumPy 2; ``np.einsum`` calls it)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - other NumPy versions
    _einsum = np.einsum
#: For ``n`` inputs, the axes of the membership grid ``(..., n_mfs, ..., n_mfs)`` other than
#: each input's own (a channel reads one to three of the errors).
_OTHER_AXES = {n: [tuple(a - n for a in range(n) if a != i) for i in range(n)] for n in range(1, 4)}


def _gather(a, index, rank):
    """``a[..., index, :, ...]`` on the axis ``-rank``, for ``a`` of one robot (``rank``
    axes) or of many (one more, leading). One robot: ``a.take(index, -rank)``, a fifth of
    the cost of fancy indexing on arrays this small; many: fancy indexing, which is faster
    on large ones. The two lay the result out differently in memory, and the order in which
    a later reduction adds depends on that layout, so a robot alone and the same robot in
    a batch can differ by float32 rounding."""
    if a.ndim == rank:
        return a.take(index, -rank)
    return a[(Ellipsis, index) + (slice(None),) * (rank - 1)]


def _log_firing(log_mu):
    """Eq. 19 in log space on the grid (first input slowest): ``(..., channels, R)``."""
    total = log_mu[..., 0, :]
    for i in range(1, log_mu.shape[-2]):
        total = (total[..., :, None] + log_mu[..., i, None, :]).reshape(total.shape[:-1] + (-1,))
    return total


def _combine(coefficients, phi):
    """``sum_i coefficients[i] phi_i``: ``coefficients`` ``(..., 4, 2, R)``, ``phi`` (..., 4)."""
    return _einsum("...icr,...i->...cr", coefficients, phi)


def nnfz_step(p, s, x, target):
    """One online step of the ANFIS for scaled errors ``x`` (..., 3) and the teacher's
    normalised correction ``target`` (..., 2): the a-priori output ``y`` (..., 2), then the
    local RLS on the consequents and ``premise -= eta(k) dE/dpremise`` (eq. 22-24)."""
    centres, log_widths, theta = s["centres"], s["log_widths"], s["consequents"]
    x_rule = _gather(x, p["nnfz_inputs"], 1)  # (..., 2, n_in)
    phi = np.empty(x.shape[:-1] + (1 + x.shape[-1],), F32)  # (1, x)
    phi[..., 0], phi[..., 1:] = 1, x
    inv_var = np.exp(-2 * log_widths)
    offset = x_rule[..., None] - centres
    offset2 = offset**2
    wbar = softmax(_log_firing(-0.5 * offset2 * inv_var))  # (..., 2, R)
    f = _combine(theta, phi)
    y = _sum(wbar * f, -1)  # (..., 2), eq. 21
    if not p["adapt"]:
        return y, s
    # Premise gradient of E = 1/2 (target - y)^2 (eq. 23), in closed form.
    n_in, n_mfs = centres.shape[-2], centres.shape[-1]
    g = -(target - y)[..., None] * wbar * (f - y[..., None])
    g = g.reshape(g.shape[:-1] + (n_mfs,) * n_in)
    d_log_mu = np.empty(g.shape[:-n_in] + (n_in, n_mfs), F32)  # the batch of g, not the state's
    for i, others in enumerate(_OTHER_AXES[n_in]):  # sum over every input's membership but the i-th
        _sum(g, others, out=d_log_mu[..., i, :])
    # Local RLS with forgetting, P_j packed (jaxtrack.controllers.anfis.rls).
    cov = s["covariance"]  # (..., 10, 2, R)
    full = _gather(cov, _UNPACK, 3)  # (..., 4, 4, 2, R)
    p_phi = _einsum("...ijcr,...j->...icr", full, phi)  # (..., 4, 2, R)
    phi_b = phi[..., :, None, None]
    forgetting, p_max = p["forgetting"], p["p_max"]
    scale = wbar / (forgetting + wbar * _sum(p_phi * phi_b, -3))
    error = target[..., None] - f
    theta = theta + (scale * error)[..., None, :, :] * p_phi
    trace = _sum(_gather(cov, _DIAG, 3), -3) - scale * _sum(p_phi * p_phi, -3)
    factor = np.minimum(1 / forgetting, 4 * p_max / trace)
    outer = (factor * scale)[..., None, :, :]
    cov = factor[..., None, :, :] * cov - outer * _gather(p_phi, _PI_, 3) * _gather(p_phi, _PJ_, 3)
    # Eq. 22 with the rate of eq. 24, widths floored.
    eta = p["eta0"] / (1 + p["beta"] * np.sqrt(s["k"].astype(F32)))
    eta = eta[..., None, None, None]
    centres = centres - eta * (d_log_mu * offset * inv_var)
    log_widths = np.maximum(log_widths - eta * (d_log_mu * offset2 * inv_var), _LOG_MIN_WIDTH)
    new = {
        "centres": centres,
        "log_widths": log_widths,
        "consequents": theta,
        "covariance": cov,
        "k": s["k"] + 1,
    }
    return y, new


def nnfz_command(
    p: dict[str, Any],
    s: dict[str, np.ndarray],
    e: list,
    ref: Reference,
    teacher: SMCGains,
    ff: list | None = None,
    u_smc: list | None = None,
) -> tuple[list, dict[str, np.ndarray]]:
    """``u = (v_d cos e3, w_d) + OUTPUT_SCALES y`` (eq. 21 on the feed-forward) with the
    teacher SMC's gains ``teacher`` (its command ``u_smc``, if already computed) driving
    the update of eq. 22-24 (feedback-error learning); errors, gains and commands as
    :func:`~.laws.components`."""
    ff = feed_forward(e, ref) if ff is None else ff
    out = p["nnfz_output_components"]
    u_smc = smc_command(*teacher, e, ref, ff) if u_smc is None else u_smc
    target = _stack(*((u - f) / o for u, f, o in zip(u_smc, ff, out, strict=True)))
    y, s = nnfz_step(p, s, _stack(*e) / p["nnfz_input_scales"], target)
    return [f + o * y_c for f, o, y_c in zip(ff, out, components(y), strict=True)], s


def _softmax(logits: list) -> list:
    """:func:`~.laws.softmax` of the stacked ``logits``, on their components (the same
    float32 operations: the largest subtracted, ``exp``, the sum taken in order)."""
    top = logits[0]
    for x in logits[1:]:
        top = max(top, x) if isinstance(x, np.floating) else np.maximum(top, x)
    z = [np.exp(x - top) for x in logits]
    total = z[0]
    for x in z[1:]:
        total = total + x
    return [x / total for x in z]


def hybrid_command(p, gains, s, e, velocity, ref, rates=None):
    """Eq. 31-32: ``u = softmax(alpha) . (u_TD3, u_NNFZ, u_SMC)`` for the flat gains
    ``(kp 3, kd 3, lam 2, eta 2, logits 3)`` (eq. 14; an array ``(..., 13)``); the SMC with
    the agent's ``lambda, eta`` is also the NNFZ's teacher. ``u`` is an array ``(..., 2)``;
    the weighted sum is taken in the order of ``weights @ commands``."""
    g = components(gains)
    kp, kd, lam, eta, logits = g[0:3], g[3:6], g[6:8], g[8:10], g[10:13]
    phi = p["phi_components"]
    ff = feed_forward(e, ref)
    rates = error_rates(e, velocity, ref) if rates is None else rates
    u_td3 = pd_command(kp, kd, e, rates, ref, ff)
    u_smc = smc_command(lam, eta, phi, e, ref, ff)
    u_nnfz, s = nnfz_command(p, s, e, ref, SMCGains(lam, eta, phi), ff, u_smc)
    w_td3, w_nnfz, w_smc = _softmax(logits)
    u = [(w_td3 * a + w_nnfz * b) + w_smc * c for a, b, c in zip(u_td3, u_nnfz, u_smc, strict=True)]
    return _stack(*u), s
