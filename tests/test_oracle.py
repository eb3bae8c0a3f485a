"""The oracle plan (jaxtrack/oracle.py, docs/BOUNDS.md): admissible by construction,
between the certified floor and the baselines, measured through simulate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import floor, oracle
from jaxtrack.evaluation import cell_key
from jaxtrack.robot import RobotParams
from jaxtrack.rollout import initial_pose, random_offsets

ROBOT = RobotParams()
DURATION = 10.0


@pytest.fixture(scope="module")
def plan_cell(feasible_references):
    """Four robots of the nominal feasible circle, the evaluation's offsets, 10 s."""
    reference = feasible_references["circle"]
    k_offset, _ = jax.random.split(cell_key(0, "circle", "feasible"))
    offsets = random_offsets(k_offset, 4)
    plan = oracle.oracle_plan(reference, offsets, ROBOT, DURATION, steps=40)
    return reference, offsets, plan


@pytest.mark.slow
def test_plan_respects_every_actuator_limit(plan_cell):
    _, _, plan = plan_cell
    u = np.asarray(plan.commands, np.float64)
    rest = np.concatenate([np.zeros((u.shape[0], 1, 2)), u], axis=1)
    tol = 1e-6
    assert np.all(np.abs(u[..., 0]) <= ROBOT.v_max + tol)
    assert np.all(np.abs(u[..., 1]) <= ROBOT.w_max + tol)
    assert np.all(np.abs(np.diff(rest[..., 0], axis=1)) <= ROBOT.a_max * ROBOT.ts + tol)
    assert np.all(np.abs(np.diff(rest[..., 1], axis=1)) <= ROBOT.alpha_max * ROBOT.ts + tol)


@pytest.mark.slow
def test_plan_lies_between_the_floor_and_the_best_baseline(plan_cell):
    reference, offsets, plan = plan_cell
    starts = np.asarray(jax.vmap(lambda o: initial_pose(reference, o)[:2])(offsets))
    bound = floor.certified_floor(reference, starts, ROBOT, DURATION)
    assert np.all(plan.rmse >= bound.rmse_floor)
    at_or_below = plan.rmse <= plan.warm_start_rmse * (1 + 1e-6)
    assert np.mean(at_or_below) >= 0.95


def test_measured_rmse_matches_the_optimised_loss(plan_cell):
    """The RMSE simulate measures for the plan is the loss the optimiser minimised."""
    reference, offsets, plan = plan_cell
    z = jax.vmap(oracle.parameters_from_commands, in_axes=(None, 0))(ROBOT, plan.commands)
    loss = jax.vmap(oracle.mean_square_error, in_axes=(None, None, 0, 0))(
        ROBOT, reference, offsets, z
    )
    np.testing.assert_allclose(np.sqrt(np.asarray(loss)), plan.rmse, rtol=1e-4)


@pytest.mark.slow
def test_parameterisation_round_trip():
    """Any parameters give admissible commands, and admissible commands invert exactly."""
    z = jax.random.normal(jax.random.key(1), (300, 2)) * 2.0
    u = oracle.commands_from_parameters(ROBOT, z)
    back = oracle.commands_from_parameters(ROBOT, oracle.parameters_from_commands(ROBOT, u))
    np.testing.assert_allclose(np.asarray(back), np.asarray(u), atol=1e-6)
    assert float(jnp.max(jnp.abs(u[:, 0]))) <= ROBOT.v_max + 1e-7


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"offsets": np.zeros((2, 2))}, "shape \\(robots, 3\\)"),
        ({"offsets": np.full((1, 3), np.inf)}, "finite"),
        ({"steps": 0}, "positive integer"),
        ({"duration": float("nan")}, "positive number of seconds"),
    ],
)
def test_bad_input_one_sentence(kwargs, message):
    args = {"offsets": np.zeros((1, 3)), "duration": 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        oracle.oracle_plan(jt.references.line(), **args)
