"""The hybrid TD3-NNFZ-SMC command (paper section 3.2, Algorithm 2, eq. 14, 31-32).

Three control signals are computed from the same measured error and fused:

* ``u_TD3``: the PD law of :mod:`jaxtrack.controllers.pd` with the agent's ``Kp, Kd``;
* ``u_NNFZ``: the ANFIS of :mod:`jaxtrack.controllers.anfis`, adapting online per robot
  exactly as ``nnfz()`` does (RLS on the consequents, gradient steps on the premises,
  eq. 22-24); its teacher is ``u_SMC`` below, so the agent's ``lambda, eta`` also set
  what the NNFZ learns (feedback-error learning);
* ``u_SMC``: the corrected sliding-mode law of :mod:`jaxtrack.controllers.smc` with the
  agent's ``lambda, eta`` and a fixed boundary layer ``phi``;

``u = sum_i softmax(alpha)_i u_i`` (eq. 31-32, :mod:`jaxtrack.controllers.fusion`) over
(u_TD3, u_NNFZ, u_SMC). The gains pytree :class:`HybridGains` holds the 10 gains of eq. 14
and the 3 fusion logits ``alpha``; the fixed parts (the pre-trained ANFIS, ``phi``) are
:class:`HybridLayers`. :func:`hybrid_command` is the one implementation used by the
fixed-gain baseline ``hybrid-fixed`` here, by the tracking environment and by a trained
policy (docs/HYBRID.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtrack.controllers.anfis import NNFZParams, nnfz, nnfz_apply, nnfz_init
from jaxtrack.controllers.base import Controller
from jaxtrack.controllers.fusion import fuse
from jaxtrack.controllers.pd import PDGains, pd_command, pd_gain
from jaxtrack.controllers.smc import SMCGains, smc, smc_command, smc_gain
from jaxtrack.references import ReferenceSample
from jaxtrack.tracking import Measurement, error_rates, tracking_error

Array = jax.Array

#: Order of the fused signals (eq. 31) and of the fusion logits.
SIGNALS = ("td3", "nnfz", "smc")


@struct.dataclass
class HybridGains:
    """What the agent sets every decision interval: ``kp = (Kp1, Kp2, Kp3)``,
    ``kd = (Kd1, Kd2, Kd3)`` (PD, eq. 14), ``lam``, ``eta`` (SMC, eq. 25-29, per (v, w)
    channel) and the fusion logits ``alpha`` over (u_TD3, u_NNFZ, u_SMC) (eq. 32)."""

    kp: Array
    kd: Array
    lam: Array
    eta: Array
    logits: Array


@struct.dataclass
class HybridLayers:
    """The fixed parts of the hybrid: the pre-trained, online-adapting ANFIS (its
    ``teacher`` is replaced by the agent's SMC at every sample) and the SMC boundary
    layer ``phi`` (m/s, per channel)."""

    nnfz: NNFZParams
    phi: Array


@struct.dataclass
class HybridParams:
    """Parameters of the ``hybrid-fixed`` controller: fixed gains plus the layers."""

    gains: HybridGains
    layers: HybridLayers


def hybrid_command(
    gains: HybridGains,
    nnfz_state: Any,
    measurement: Measurement,
    reference_sample: ReferenceSample,
    layers: HybridLayers,
) -> tuple[Array, Any]:
    """The fused command ``u`` (2,) and the next NNFZ state (eq. 31-32).

    ``u_TD3 = pd_command(Kp, Kd)``, ``u_SMC = smc_command(lambda, eta, phi)`` and
    ``u_NNFZ`` from ``nnfz_apply`` with ``u_SMC``'s gains as its teacher."""
    ref = reference_sample
    error = tracking_error(measurement.pose, ref)
    smc_gains = SMCGains(lam=gains.lam, eta=gains.eta, phi=layers.phi)
    u_td3 = pd_command(
        PDGains(kp=gains.kp, kd=gains.kd), error, error_rates(error, measurement.velocity, ref), ref
    )
    u_smc = smc_command(smc_gains, error, ref)
    u_nnfz, nnfz_state = nnfz_apply(
        layers.nnfz.replace(teacher=smc_gains), nnfz_state, measurement, ref
    )
    return fuse(gains.logits, jnp.stack([u_td3, u_nnfz, u_smc])), nnfz_state


#: Centre gains of ``hybrid-fixed`` (the zero action of the learned ``hybrid`` structure):
#: the best point of ``python -m jaxtrack.tuning search --controllers hybrid-fixed``
#: (docs/HYBRID.md, "hybrid-fixed: the zero action, tuned").
DEFAULT_GAINS = {
    "kp": (4.0, 32.0, 8.0),
    "kd": (0.0, 0.0, 0.0),
    "lam": (2.0, 1.0),
    "eta": (0.0, 2.0),
    "logits": (0.0, 2.0, 0.0),
}
#: Boundary layer of the hybrid's SMC, the tuned ``smc()`` default (docs/TUNING.md).
DEFAULT_PHI = (0.2, 0.2)


def hybrid_gains(
    kp: Sequence[float] | Array = DEFAULT_GAINS["kp"],
    kd: Sequence[float] | Array = DEFAULT_GAINS["kd"],
    lam: Sequence[float] | Array = DEFAULT_GAINS["lam"],
    eta: Sequence[float] | Array = DEFAULT_GAINS["eta"],
    logits: Sequence[float] | Array = DEFAULT_GAINS["logits"],
) -> HybridGains:
    """Validated :class:`HybridGains`: ``kp``, ``kd`` in the admissible ranges of
    :func:`~jaxtrack.controllers.pd.pd`, ``lam``, ``eta`` in those of
    :func:`~jaxtrack.controllers.smc.smc`, logits finite."""
    try:
        logit_array = jnp.asarray(logits, jnp.float32)
    except (TypeError, ValueError):
        raise ValueError(
            f"hybrid-fixed: logits must be 3 finite numbers, got {logits!r}."
        ) from None
    finite = isinstance(logit_array, jax.core.Tracer) or bool(jnp.all(jnp.isfinite(logit_array)))
    if logit_array.shape != (3,) or not finite:
        shown = logits if logit_array.shape != (3,) else [float(x) for x in logit_array]
        raise ValueError(f"hybrid-fixed: logits must be 3 finite numbers, got {shown!r}.")
    return HybridGains(
        kp=pd_gain("kp", kp, controller="hybrid-fixed"),
        kd=pd_gain("kd", kd, controller="hybrid-fixed"),
        lam=smc_gain("lam", lam, controller="hybrid-fixed"),
        eta=smc_gain("eta", eta, controller="hybrid-fixed"),
        logits=logit_array,
    )


def hybrid_layers(
    gains: HybridGains,
    phi: Sequence[float] = DEFAULT_PHI,
    nnfz_controller: Controller | None = None,
) -> HybridLayers:
    """The fixed layers: ``nnfz_controller`` (default ``nnfz()`` pre-trained on the SMC
    teacher with ``gains``' ``lambda, eta`` and ``phi``) and ``phi``."""
    phi_array = smc_gain("phi", phi, positive=True, controller="hybrid-fixed")
    if nnfz_controller is None:
        teacher = smc(lam=gains.lam, eta=gains.eta, phi=phi_array)
        nnfz_controller = nnfz(teacher=teacher)
    if not isinstance(nnfz_controller.params, NNFZParams):
        raise ValueError(f"nnfz_controller must be built by nnfz(), got {nnfz_controller.name!r}.")
    return HybridLayers(nnfz=nnfz_controller.params, phi=phi_array)


def _init(params: HybridParams, key: Array) -> Any:
    return nnfz_init(params.layers.nnfz, key)


def _apply(params: HybridParams, state: Any, measurement: Measurement, ref: ReferenceSample):
    return hybrid_command(params.gains, state, measurement, ref, params.layers)


def hybrid_fixed(
    kp: Sequence[float] = DEFAULT_GAINS["kp"],
    kd: Sequence[float] = DEFAULT_GAINS["kd"],
    lam: Sequence[float] = DEFAULT_GAINS["lam"],
    eta: Sequence[float] = DEFAULT_GAINS["eta"],
    logits: Sequence[float] = DEFAULT_GAINS["logits"],
    phi: Sequence[float] = DEFAULT_PHI,
    nnfz_controller: Controller | None = None,
) -> Controller:
    """The hybrid with fixed gains (``"hybrid-fixed"``): the zero action of the learned
    ``hybrid`` structure, and a baseline that shows what the learning adds."""
    gains = hybrid_gains(kp, kd, lam, eta, logits)
    layers = hybrid_layers(gains, phi, nnfz_controller)
    return Controller(HybridParams(gains=gains, layers=layers), _init, _apply, "hybrid-fixed")
