"""Recursive least squares with forgetting for the consequents (the online step's RLS).

Two forms (docs/NNFZ.md): :func:`rls_global_update`, exact RLS of a channel's global
output over all ``4 R`` consequents, and :func:`rls_local_update`, one 4 x 4 covariance
per rule (each rule's local linear model fitted with weight ``wbar_j``, as in evolving
Takagi-Sugeno systems), stored packed (:data:`PACKED`). Both bound the covariance trace
at ``p_max`` per parameter against wind-up in directions the data do not excite.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

from jaxtrack.controllers.anfis.layers import _combine

Array = jax.Array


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
