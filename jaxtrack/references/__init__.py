"""Reference trajectories: pure curves ``t -> (x_d, y_d)`` with autodiff derivatives.

docs/DESIGN.md, "References". A :class:`Reference` is a pytree: its ``params`` (sizes,
rates, the time scale ``k``) are arrays, so a batch of references of one family can be
``vmap``-ed, and its curve function is static. Heading, speeds and their rates come from
``jax.jvp`` of the curve, never from hand derivations.

One module per job; every public name is re-exported here, so
``from jaxtrack.references import X`` works for all of them:

* :mod:`.sampling`: :class:`Reference`, :class:`ReferenceSample`, :func:`sample`,
  :func:`pose_at`;
* :mod:`.curves`: :func:`circle` (eq. 41), :func:`figure_eight` (eq. 42), :func:`line`,
  :func:`lemniscate`, :func:`random_smooth`, :func:`rose` (never used in training or
  tuning), :func:`custom` for any jittable ``t -> (x, y)``, and :data:`REFERENCES`, the one
  registry of named references (:func:`named_references` gives its views);
* :mod:`.distribution`: :func:`training_reference` draws one reference of the training
  distribution (a mixture of the five families, always feasible; docs/TUNING.md);
* :mod:`.feasibility`: :func:`check_feasibility` compares the peaks with the robot's
  limits; the paper's references are not feasible for the Waffle Pi (docs/DESIGN.md,
  "References").
"""

from jaxtrack.references.curves import (
    FINITE_CHECK_SAMPLES,
    FINITE_CHECK_SPAN,
    RANDOM_TERMS,
    REFERENCES,
    ROSE_PETALS,
    NamedReference,
    circle,
    custom,
    figure_eight,
    lemniscate,
    line,
    named_references,
    random_smooth,
    rose,
)
from jaxtrack.references.distribution import (
    EXCLUDED_CIRCLE_RADIUS,
    EXCLUDED_FIGURE_EIGHT_ASPECT,
    PEAK_SAMPLES,
    PEAK_SLACK,
    TRAINING_ASPECT,
    TRAINING_CROSS_AMPLITUDE,
    TRAINING_FAMILIES,
    TRAINING_HARMONICS,
    TRAINING_PROPORTIONS,
    TRAINING_SIZE,
    TRAINING_SPEED_FRACTION,
    max_time_scale,
    training_reference,
)
from jaxtrack.references.feasibility import (
    FEASIBLE_MARGIN,
    Feasibility,
    check_feasibility,
    feasible_variant,
)
from jaxtrack.references.sampling import Array, Curve, Reference, ReferenceSample, pose_at, sample

__all__ = [
    "REFERENCES",
    "NamedReference",
    "named_references",
    "EXCLUDED_CIRCLE_RADIUS",
    "EXCLUDED_FIGURE_EIGHT_ASPECT",
    "FEASIBLE_MARGIN",
    "FINITE_CHECK_SAMPLES",
    "FINITE_CHECK_SPAN",
    "PEAK_SAMPLES",
    "PEAK_SLACK",
    "RANDOM_TERMS",
    "ROSE_PETALS",
    "TRAINING_ASPECT",
    "TRAINING_CROSS_AMPLITUDE",
    "TRAINING_FAMILIES",
    "TRAINING_HARMONICS",
    "TRAINING_PROPORTIONS",
    "TRAINING_SIZE",
    "TRAINING_SPEED_FRACTION",
    "Array",
    "Curve",
    "Feasibility",
    "Reference",
    "ReferenceSample",
    "check_feasibility",
    "circle",
    "custom",
    "feasible_variant",
    "figure_eight",
    "lemniscate",
    "line",
    "max_time_scale",
    "random_smooth",
    "rose",
    "pose_at",
    "sample",
    "training_reference",
]
