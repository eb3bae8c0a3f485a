"""The one runner (jaxtrack.batch): its outputs are views of the same scan. The final
states agree bitwise whatever the output, streaming metrics equal summarize of the record,
and an observe hook sees exactly what the record stores."""

import jax
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import batch, metrics
from jaxtrack.records import Rollout

ROBOTS, DURATION = 3, 1.5


def _spec(controller):
    request = batch.Request(duration=DURATION, scenario="combined", robots=ROBOTS, key=7)
    return batch.build_spec(controller, jt.references.figure_eight(), request)


def _assert_trees_equal(a, b):
    a_leaves, a_tree = jax.tree_util.tree_flatten(a)
    b_leaves, b_tree = jax.tree_util.tree_flatten(b)
    assert a_tree == b_tree
    for x, y in zip(a_leaves, b_leaves, strict=True):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _observe(controller, scenario, robot, obs):
    del controller, scenario, robot
    return {"command": obs.command, "error": obs.error, "pose": obs.before.plant.pose}


@pytest.mark.slow
def test_every_output_of_the_runner_is_a_view_of_the_same_scan():
    for controller in (jt.controllers.smc(), jt.controllers.nnfz()):
        spec = _spec(controller)
        final, _ = batch.run(spec, batch.FINAL)
        final_rec, record = batch.run(spec, batch.RECORD)
        config = metrics.MetricConfig(float(spec.robot.ts), spec.steps)
        final_stream, stream = batch.run(spec, batch.Streaming(config, trace=2))
        final_traced, (traced_record, observed) = batch.run(spec, batch.Traces(_observe))
        for other in (final_rec, final_stream, final_traced):
            _assert_trees_equal(final, other)
        rollout = Rollout(
            **vars(record),
            time=np.arange(spec.steps, dtype=np.float32) * spec.robot.ts,
            diverged=final_rec.diverged,
            ts=float(spec.robot.ts),
        )
        recorded = metrics.summarize(rollout)
        assert set(stream.metrics) | {"diverged"} == set(recorded)
        for name in metrics.METRICS:
            np.testing.assert_allclose(
                np.asarray(stream.metrics[name]), np.asarray(recorded[name]), rtol=2e-6, atol=1e-7
            )
        np.testing.assert_array_equal(np.asarray(stream.traces[0]), record.pose[:2, :, :2])
        _assert_trees_equal(traced_record, record)
        for name in ("command", "error", "pose"):
            np.testing.assert_array_equal(observed[name], getattr(record, name))
        # simulate is the same door: its record and final states are the runner's.
        args = (controller, spec.reference, DURATION, "dynamic", "combined", None, ROBOTS, 7)
        _assert_trees_equal(Step(jt.simulate(*args)), Step(rollout))
        _assert_trees_equal(jt.simulate(*args, record=False), final)


def Step(rollout):  # noqa: N802  (the Step fields of a Rollout)
    return {k: getattr(rollout, k) for k in ("pose", "reference", "command", "error", "velocity")}
