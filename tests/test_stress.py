"""Stress cells (docs/EVALUATION.md, "Stress cells"): the sweep's latency, lag and heavy
cells are the same controllers on a changed true plant, equal to a rollout of that plant."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import disturbances as dist
from jaxtrack import evaluation
from jaxtrack import robot as rb
from jaxtrack.controllers import REGISTRY

ROBOTS, DURATION = 4, 2.0
SCENARIOS = ("nominal", "latency-2", "lag", "heavy")


@pytest.fixture(scope="module")
def stress_sweep():
    """One tiny sweep of the fixed-gain Kanayama over the nominal and three stress cells."""
    result = evaluation.sweep(
        ["kanayama"], ["circle"], ["feasible"], SCENARIOS, robots=ROBOTS, duration=DURATION
    )
    return {c.scenario: c for c in result.cells}


def _rollout(feasible_references, scenario, robot=None):
    """The per-robot RMSE of a plain rollout of the registry's Kanayama on the robots of
    the nominal cell (the stress cells share its draws)."""
    out = jt.evaluate_metrics(
        REGISTRY["kanayama"](),
        feasible_references["circle"],
        duration=DURATION,
        scenario=scenario,
        robots=ROBOTS,
        key=evaluation.cell_key(0, "circle", "feasible"),
        robot=robot,
    )
    return np.asarray(out["rmse"])


def test_every_stress_name_is_a_scenario_with_its_plant_change():
    changes = {name: dist.scenario(name).plant_change for name in dist.STRESS_SCENARIOS}
    assert changes == {
        "latency-2": (2, 0.0, 1.0, 1.0),
        "latency-5": (5, 0.0, 1.0, 1.0),
        "lag": (0, 0.1, 1.0, 1.0),
        "heavy": (0, 0.0, 1.3, 1.3),
    }
    robot = dist.true_robot(dist.scenario("latency-5"), rb.RobotParams(latency_steps=1))
    assert robot.latency_steps == 6  # added to the robot's own


@pytest.mark.parametrize(
    ("scenario", "robot"),
    [("latency-2", rb.RobotParams(latency_steps=2)), ("lag", rb.RobotParams(velocity_lag=0.1))],
)
@pytest.mark.slow
def test_actuator_cell_equals_a_rollout_of_that_robot(
    stress_sweep, feasible_references, scenario, robot
):
    cell = stress_sweep[scenario].per_robot["rmse"]
    np.testing.assert_allclose(cell, _rollout(feasible_references, "nominal", robot), rtol=1e-5)
    nominal = stress_sweep["nominal"].per_robot["rmse"]
    assert np.all(np.abs(cell - nominal) > 1e-5 * nominal)  # the same robots, another plant


@pytest.mark.slow
def test_heavy_cell_is_the_registry_controller_on_a_heavier_true_plant(
    stress_sweep, feasible_references
):
    heavy = dist.scenario("heavy")
    draw = dist.draw(heavy, jax.random.key(0), DURATION)
    load = dist.body_load(heavy, draw, rb.RobotParams(), jnp.float32(0.0), jnp.float32(0.0))
    np.testing.assert_allclose([load.mass, load.inertia], [1.3 * 1.8, 1.3 * 0.03], rtol=1e-6)
    cell = stress_sweep["heavy"].per_robot["rmse"]
    np.testing.assert_allclose(cell, _rollout(feasible_references, "heavy"), rtol=1e-5)
    nominal = stress_sweep["nominal"].per_robot["rmse"]
    assert np.all(np.abs(cell - nominal) > 1e-5 * nominal)


def test_heavy_plant_keeps_the_nominal_velocity_loop():
    """One sample from rest: the loop's force is computed with the NOMINAL mass,
    ``F = m (u/Ts + 2 wc u + wc^2 u Ts)``, and accelerates the 1.3 x heavier body:
    ``v = F/b_v (1 - exp(-b_v Ts / (1.3 m)))``."""
    robot = rb.RobotParams()
    heavy = dist.scenario("heavy")
    draw = dist.draw(heavy, jax.random.key(0), 1.0)
    load = dist.body_load(heavy, draw, robot, jnp.float32(0.0), jnp.float32(0.0))
    u, wc, ts = 0.005, robot.loop_bandwidth, robot.ts
    state = rb.dynamic_step(robot, rb.plant_init(jnp.zeros(3)), jnp.array([u, 0.0]), load)
    force = robot.mass * (u / ts + 2 * wc * u + wc**2 * u * ts)
    expected = force / robot.b_v * (1 - math.exp(-robot.b_v * ts / (1.3 * robot.mass)))
    assert float(state.v) == pytest.approx(expected, rel=1e-5)
