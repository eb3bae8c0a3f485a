"""NNFZ: the ANFIS (first-order TSK) controller of eq. 18-24 (Table 2; docs/NNFZ.md).

One module per job; every public name is re-exported here, so
``from jaxtrack.controllers.anfis import X`` works for all of them:

* :mod:`.structure`: sizes and scales, the rule base, the premise parameters (eq. 18-19);
* :mod:`.layers`: the forward pass, layers 1-5 (eq. 18-21);
* :mod:`.offline`: offline learning, Jang's hybrid rule (:func:`jang_hybrid_learning`)
  on teacher data from the corrected SMC;
* :mod:`.rls` and :mod:`.online`: online adaptation per robot, RLS on the consequents
  and the premise gradient step (eq. 22-24);
* :mod:`.options`: its settings, :class:`NNFZOptions` (online learning) and
  :class:`PretrainOptions` (offline pre-training);
* :mod:`.controller`: the controller, :func:`nnfz`.
"""

from jaxtrack.controllers.anfis.controller import (
    NNFZParams,
    nnfz,
    nnfz_apply,
    nnfz_from_settings,
    nnfz_init,
    replay_teacher_error,
)
from jaxtrack.controllers.anfis.layers import (
    anfis_forward,
    channel_forward,
    log_firing,
    log_memberships,
    normalized_firing,
    normalized_grid_firing,
    regressor,
)
from jaxtrack.controllers.anfis.offline import (
    TEACHER_SPEED,
    TEACHER_TURN_RATE,
    JangHybridResult,
    batch_loss,
    jang_hybrid_learning,
    least_squares_consequents,
    teacher_data,
    teacher_target,
)
from jaxtrack.controllers.anfis.online import (
    NNFZState,
    adapt_step,
    consequent_step,
    learning_rate,
    premise_gradient,
    premise_step,
)
from jaxtrack.controllers.anfis.options import (
    PRETRAIN_EPOCHS,
    PRETRAIN_SAMPLES,
    PRETRAIN_SEED,
    NNFZOptions,
    PretrainOptions,
)
from jaxtrack.controllers.anfis.rls import (
    PACKED,
    pack_symmetric,
    rls_global_update,
    rls_local_update,
    unpack_symmetric,
)
from jaxtrack.controllers.anfis.rule_base import (
    INPUT_SCALES,
    MIN_WIDTH,
    N_CHANNELS,
    N_INPUTS,
    OUTPUT_SCALES,
    RLS_FORMS,
    RULE_BASES,
    Premise,
    RuleBase,
    init_premise,
    rule_base,
)
from jaxtrack.tracking import feed_forward

__all__ = [
    "INPUT_SCALES",
    "MIN_WIDTH",
    "N_CHANNELS",
    "N_INPUTS",
    "NNFZOptions",
    "NNFZParams",
    "NNFZState",
    "OUTPUT_SCALES",
    "PACKED",
    "PRETRAIN_EPOCHS",
    "PRETRAIN_SAMPLES",
    "PRETRAIN_SEED",
    "Premise",
    "PretrainOptions",
    "RLS_FORMS",
    "RULE_BASES",
    "JangHybridResult",
    "RuleBase",
    "TEACHER_SPEED",
    "TEACHER_TURN_RATE",
    "adapt_step",
    "anfis_forward",
    "batch_loss",
    "channel_forward",
    "consequent_step",
    "feed_forward",
    "init_premise",
    "jang_hybrid_learning",
    "learning_rate",
    "least_squares_consequents",
    "log_firing",
    "log_memberships",
    "nnfz",
    "nnfz_apply",
    "nnfz_from_settings",
    "nnfz_init",
    "normalized_firing",
    "normalized_grid_firing",
    "pack_symmetric",
    "premise_gradient",
    "premise_step",
    "regressor",
    "replay_teacher_error",
    "rls_global_update",
    "rls_local_update",
    "rule_base",
    "teacher_data",
    "teacher_target",
    "unpack_symmetric",
]
