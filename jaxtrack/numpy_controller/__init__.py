"""A jaxtrack controller in NumPy alone, for deployment (docs/DEPLOY.md).

This package imports NumPy and the standard library only, and nothing of jaxtrack (its
modules import each other relatively): ``python -m jaxtrack.export RUN OUT --format numpy``
copies it into ``OUT/jaxtrack_controller/`` beside the weights, ``OUT/controller.npz``, so a
robot runs the controller with NumPy installed and nothing else::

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

The laws take the errors and gains as lists of their :func:`components` and return the
command the same way (NumPy scalars for one robot, so a cycle costs scalar arithmetic rather
than a NumPy call per small array; arrays for many); ``hybrid_command`` (the fusion) and
``step`` return ``u`` as an array. The NNFZ's and the hybrid's functions take a loaded
controller's ``params`` (:class:`NumpyController` derives some of their entries).

One module per job, every public name re-exported here: :mod:`.laws` (the errors and the
fixed laws), :mod:`.nnfz` (the adapting ANFIS and the hybrid's fusion), :mod:`.controller`
(a trained run's actor and :class:`NumpyController`) and :mod:`.files` (the ``.npz``
layout, :func:`check_arrays` and :func:`load`).

``tests/test_numpy_export.py`` checks it against the JAX controllers in closed loop.
"""

from .controller import NumpyController, actor, observation, squash
from .files import (
    FORMAT_VERSION,
    MODULE_DIR,
    MODULE_FILE,
    NNFZ_ARRAYS,
    POLICY_REQUIRED,
    REQUIRED,
    STRUCTURE_REQUIRED,
    WEIGHTS_FILE,
    check_arrays,
    load,
)
from .laws import (
    F32,
    Measurement,
    Reference,
    SMCGains,
    components,
    error_rates,
    feed_forward,
    kanayama_command,
    lqr_command,
    pd_command,
    smc_command,
    softmax,
    tracking_error,
    wrap_angle,
)
from .nnfz import PACKED, hybrid_command, nnfz_command, nnfz_init_state, nnfz_step

__all__ = [
    "F32",
    "FORMAT_VERSION",
    "MODULE_DIR",
    "MODULE_FILE",
    "NNFZ_ARRAYS",
    "PACKED",
    "POLICY_REQUIRED",
    "REQUIRED",
    "STRUCTURE_REQUIRED",
    "WEIGHTS_FILE",
    "Measurement",
    "NumpyController",
    "Reference",
    "SMCGains",
    "actor",
    "check_arrays",
    "components",
    "error_rates",
    "feed_forward",
    "hybrid_command",
    "kanayama_command",
    "load",
    "lqr_command",
    "nnfz_command",
    "nnfz_init_state",
    "nnfz_step",
    "observation",
    "pd_command",
    "smc_command",
    "softmax",
    "squash",
    "tracking_error",
    "wrap_angle",
]
