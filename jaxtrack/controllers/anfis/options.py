"""The NNFZ's settings (docs/NNFZ.md): online learning (:class:`NNFZOptions`, eq. 22-24)
and offline pre-training (:class:`PretrainOptions`), each a small frozen dataclass whose
defaults are Table 2's, so ``nnfz()`` with no arguments is the paper's baseline and a call
site names only what it changes, e.g. ``nnfz(options=NNFZOptions(adapt=False))``.

The fields hold the values as given; :func:`jaxtrack.controllers.anfis.nnfz` checks them
(one sentence per bad value), so an options object can be built before it is used.
"""

from __future__ import annotations

import dataclasses

#: Offline pre-training defaults.
PRETRAIN_SAMPLES = 4096
PRETRAIN_EPOCHS = 20
PRETRAIN_SEED = 0


@dataclasses.dataclass(frozen=True)
class NNFZOptions:
    """Online learning of the NNFZ (eq. 22-24).

    ``rls``: ``"local"`` (default; one 4 x 4 covariance per rule) or ``"global"``;
    ``adapt=False`` freezes the pre-trained ANFIS. ``forgetting`` in (0, 1] is the RLS
    forgetting factor; ``eta0 = 0.01`` (Table 2) and ``beta`` set the premise learning
    rate ``eta0 / (1 + beta sqrt(k))`` of eq. 24; ``p0`` is the initial RLS covariance
    ``P = p0 I`` and ``p_max`` the per-parameter trace bound (``>= p0``)."""

    rls: str = "local"
    adapt: bool = True
    forgetting: float = 0.995
    eta0: float = 0.01
    beta: float = 0.1
    p0: float = 1.0
    p_max: float = 100.0


@dataclasses.dataclass(frozen=True)
class PretrainOptions:
    """Offline pre-training by Jang's hybrid learning on the SMC teacher (deterministic,
    memoised per process on these settings).

    ``pretrain=False`` keeps the initial grid with zero consequents; otherwise
    ``samples`` teacher points (at least 16 per rule), ``epochs`` epochs of Jang's rule,
    teacher data drawn from ``seed``."""

    pretrain: bool = True
    epochs: int = PRETRAIN_EPOCHS
    samples: int = PRETRAIN_SAMPLES
    seed: int = PRETRAIN_SEED


def split_settings(settings: dict[str, object]) -> tuple[dict, dict, dict]:
    """Flat ``{name: value}`` settings (as ``evaluate.py --gain nnfz.eta0=0.05`` gives
    them) as the fields of :class:`NNFZOptions`, those of :class:`PretrainOptions`, and
    the rest (``nnfz``'s own keywords)."""
    groups: tuple[dict, dict, dict] = ({}, {}, {})
    online = {f.name for f in dataclasses.fields(NNFZOptions)}
    offline = {f.name for f in dataclasses.fields(PretrainOptions)}
    for name, value in settings.items():
        index = 0 if name in online else 1 if name in offline else 2
        groups[index][name] = value
    return groups
