"""SoftMax fusion of the three control signals (eq. 31-32)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def fusion_weights(logits: Array) -> Array:
    """Eq. 32: ``w_i = exp(alpha_i) / sum_j exp(alpha_j)``."""
    return jax.nn.softmax(logits)


def fuse(logits: Array, commands: Array) -> Array:
    """Eq. 31: ``u = sum_i w_i u_i`` for ``commands`` of shape ``(3, 2)``
    ordered (u_TD3, u_NNFZ, u_SMC)."""
    return jnp.einsum("i,ij->j", fusion_weights(logits), commands)
