"""Streaming evaluation: metrics in the scan carry equal the recorded path, mean curves
and traces equal those of stored trajectories, and sweep results depend neither on how
cells are batched nor on the device count."""

import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import batch, evaluation, metrics

DURATION, ROBOTS, TRANSIENT = 3.0, 4, 1.0
CONTROLLERS = {
    "kanayama": jt.controllers.kanayama,
    "smc": jt.controllers.smc,
    "lqr": jt.controllers.lqr,
    "pd": jt.controllers.pd,
    "nnfz": jt.controllers.nnfz,
}


def assert_metrics_close(got, want):
    assert set(got) == set(want)
    np.testing.assert_array_equal(got["diverged"], want["diverged"])
    for name in metrics.METRICS:
        a, b = np.asarray(got[name]), np.asarray(want[name])
        # The time metrics are multiples of Ts: equal; sums agree to float32 rounding.
        np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-7, err_msg=name)


@pytest.mark.parametrize("plant, scenario", [("dynamic", "combined"), ("kinematic", "noise")])
@pytest.mark.parametrize("name", list(CONTROLLERS))
@pytest.mark.slow
def test_streaming_metrics_equal_summarize_of_the_recorded_rollout(
    name, plant, scenario, feasible_references
):
    kwargs = dict(
        duration=DURATION,
        plant=plant,
        scenario=scenario,
        robots=ROBOTS,
        key=5,
    )
    controller = CONTROLLERS[name]()
    reference = feasible_references["figure_eight"]
    rollout = jt.simulate(controller, reference, **kwargs)
    recorded = metrics.summarize(rollout, transient=TRANSIENT)
    streamed = jt.evaluate_metrics(controller, reference, transient=TRANSIENT, **kwargs)
    assert_metrics_close(streamed, recorded)
    # Random offsets and noise: the robots differ, so the comparison is not vacuous.
    assert np.ptp(np.asarray(recorded["rmse"])) > 1e-3


@pytest.mark.slow
def test_mean_curves_and_traces_from_the_scan_equal_those_of_stored_trajectories(
    feasible_references,
):
    """Two cells (circle paper / feasible) in one grouped streaming run against two
    recorded runs with the same draws; one robot is made to diverge and is left out of its
    cell's curves from the sample where it does."""
    robot = jt.RobotParams()
    steps, trace = 300, 2
    names = ("circle",)
    curve = evaluation.SwitchedCurve((jt.references.circle().curve,))
    refs = [evaluation.reference_variant("circle", v, robot) for v in ("paper", "feasible")]
    members = [evaluation.as_member(r, 0, curve, names) for r in refs]
    kanayama = jt.controllers.kanayama()
    params = jax.tree_util.tree_map(lambda x: jax.numpy.full((2 * ROBOTS,), x), kanayama.params)
    controller = kanayama.replace(params=params.replace(kx=params.kx.at[1].set(np.nan)))
    draws = [evaluation.cell_draws(0, "circle", v, ROBOTS) for v in ("paper", "feasible")]
    offsets = np.concatenate([d[0] for d in draws])
    keys = jax.numpy.concatenate([d[1] for d in draws])
    scenario = jt.rollout.resolve_scenario("noise", "dynamic")
    spec = batch.build_spec(
        controller,
        evaluation._stack(members),
        batch.Request(
            duration=steps * robot.ts,
            scenario=scenario,
            initial_offset=offsets,
            robots=2 * ROBOTS,
            robot=robot,
            robot_keys=keys,
            axes=batch.Axes(controller=True, reference="groups"),
            groups=2,
        ),
    )
    final, stream = batch.run_batch(
        spec, batch.Streaming(metrics.MetricConfig(robot.ts, steps), trace=trace)
    )
    assert np.asarray(final.diverged).tolist() == [False, True] + [False] * (2 * ROBOTS - 2)
    for g, reference in enumerate(refs):
        block = slice(g * ROBOTS, (g + 1) * ROBOTS)
        rollout = jt.simulate(
            controller.replace(
                params=jax.tree_util.tree_map(lambda x, b=block: x[b], controller.params)
            ),
            reference,
            duration=steps * robot.ts,
            scenario="noise",
            robots=ROBOTS,
            initial_offset=offsets[block],
            robot_keys=keys[block],
            batched_controller=True,
        )
        pe = np.asarray(rollout.position_error)
        he = np.abs(np.asarray(rollout.error[..., 2]))
        effort = np.sum(np.asarray(rollout.command) ** 2, -1)
        # Not yet diverged after sample k: the state after the step and the command finite.
        pose = np.asarray(rollout.pose)
        finite = np.isfinite(effort)
        finite[:, :-1] &= np.isfinite(pose[:, 1:]).all(-1)
        finite[:, -1] &= ~np.asarray(rollout.diverged)
        keep = np.logical_and.accumulate(finite, axis=1)
        assert not keep[1].any() if g == 0 else keep.all()
        for i, x in enumerate((pe, he, effort)):
            want = np.where(keep, x, 0).sum(0) / keep.sum(0)
            np.testing.assert_allclose(stream.mean_curves[g, :, i], want, rtol=2e-5, atol=1e-7)
        np.testing.assert_allclose(
            stream.traces[g], np.asarray(rollout.pose[:trace, :, :2]), rtol=1e-6, atol=1e-6
        )
        assert_metrics_close(
            {
                k: np.asarray(v)[block]
                for k, v in {**stream.metrics, "diverged": final.diverged}.items()
            },
            metrics.summarize(rollout),
        )


SWEEP = dict(
    references=("circle", "figure_eight"),
    variants=("paper", "feasible"),
    scenarios=("nominal", "noise", "force"),
    robots=ROBOTS,
    duration=2.0,
)


def _cells(result):
    return {
        (c.controller, c.reference, c.variant, c.scenario): (c.metrics, c.mean_position_error)
        for c in result.cells
    }


@pytest.mark.slow
def test_sweep_does_not_depend_on_how_cells_are_batched_and_matches_per_cell_simulate():
    controllers = {"smc": jt.controllers.smc()}
    together = _cells(evaluation.sweep(controllers, **SWEEP))
    # A budget that fits about two cells per compiled batch.
    per_cell = batch.estimate(
        controllers["smc"],
        jt.references.circle(),
        jt.rollout.resolve_scenario("combined", "dynamic"),
        jt.RobotParams(),
        ROBOTS,
        200,
        batch.Streaming(metrics.MetricConfig(0.01, 200), trace=evaluation.TRACE_ROBOTS),
    )
    assert evaluation.plan_batches(12, per_cell, 2.5 * per_cell / 2**30) == [2] * 6
    assert evaluation.plan_batches(20, 1, None, evaluation.BATCH_STATE_BYTES // 7) == [5] * 4
    # two devices: the state limit is per device, and whole cells per device are preferred
    state = evaluation.BATCH_STATE_BYTES // 7
    assert evaluation.plan_batches(20, 1, None, state, devices=2) == [10] * 2
    assert evaluation.plan_batches(20, 1, None, 2 * evaluation.BATCH_STATE_BYTES // 5, 2) == [4] * 5
    assert evaluation.plan_batches(15, 1, None, state, devices=2) == [5] * 3  # no even divisor
    assert evaluation.plan_batches(20, 1, None, evaluation.BATCH_STATE_BYTES, 2) == [2] * 10
    # 2.5 cells: one pair with its 3 scenarios does not fit, so single cells; 3.5 cells:
    # one (reference, variant) pair with every scenario per call, 4 calls of one shape.
    lines = []
    apart = _cells(evaluation.sweep(controllers, max_memory_gb=2.5 * per_cell / 2**30, **SWEEP))
    by_pair = _cells(
        evaluation.sweep(
            controllers, max_memory_gb=3.5 * per_cell / 2**30, progress=lines.append, **SWEEP
        )
    )
    assert len(lines) == 4 and all("(3 cells x" in line for line in lines)
    for split in (apart, by_pair):
        assert together.keys() == split.keys() and len(together) == 12
        for key, (summary, curve) in together.items():
            np.testing.assert_allclose(curve, split[key][1], rtol=2e-6, atol=1e-8)
            for name in metrics.METRICS:
                a, b = summary[name]["mean"], split[key][0][name]["mean"]
                np.testing.assert_allclose(a, b, rtol=2e-6, err_msg=f"{key} {name}")
    # One cell the old way: simulate with the cell's key, record, summarize.
    template = jt.disturbances.union_flags(
        [jt.disturbances.scenario(s) for s in SWEEP["scenarios"]]
    )
    rollout = jt.simulate(
        controllers["smc"],
        evaluation.reference_variant("figure_eight", "feasible", jt.RobotParams()),
        duration=2.0,
        scenario=jt.disturbances.as_superset(jt.disturbances.scenario("noise"), template),
        robots=ROBOTS,
        key=evaluation.cell_key(0, "figure_eight", "feasible"),
    )
    old = metrics.aggregate(metrics.summarize(rollout))
    new = together["smc", "figure_eight", "feasible", "noise"][0]
    for name in metrics.METRICS:
        np.testing.assert_allclose(new[name]["mean"], old[name]["mean"], rtol=2e-6)


@pytest.mark.slow
def test_segmented_sweep_equals_per_cell_evaluate_metrics_in_every_scenario():
    """Each scenario is a static segment of one scan with only its own components; the
    stress cells' changed plants join the same program. Every cell equals the cell run
    on its own by ``evaluate_metrics`` with the cell's key (same draws)."""
    robots, duration = 3, 1.0
    result = evaluation.sweep(
        ["smc"],
        references=["circle", "figure_eight"],
        variants=["feasible"],
        scenarios=list(jt.disturbances.ALL_SCENARIOS),
        robots=robots,
        duration=duration,
    )
    assert [(c.reference, c.scenario) for c in result.cells[:6]] == [
        ("circle", "nominal"),
        ("circle", "force"),
        ("circle", "params"),
        ("circle", "noise"),
        ("circle", "combined"),
        ("figure_eight", "nominal"),
    ]
    assert len(result.cells) == 2 * len(jt.disturbances.ALL_SCENARIOS)
    for cell in result.cells:
        alone = jt.evaluate_metrics(
            jt.controllers.smc(),
            evaluation.reference_variant(cell.reference, cell.variant, jt.RobotParams()),
            duration=duration,
            scenario=cell.scenario,
            robots=robots,
            key=evaluation.cell_key(0, cell.reference, cell.variant),
        )
        assert_metrics_close(cell.per_robot, alone)
    # the stress cells are not the nominal ones: the segments kept their own plants
    by = {(c.reference, c.scenario): c.per_robot["rmse"] for c in result.cells}
    for stress in jt.disturbances.STRESS_SCENARIOS:
        assert not np.allclose(by["circle", stress], by["circle", "nominal"], rtol=1e-4)


@pytest.mark.slow
def test_every_scenario_of_a_reference_runs_the_same_robots():
    """Common random numbers: the scenarios of one (reference, variant) share their start
    offsets and per-robot keys. So SMC, which never sees the force, follows bitwise the
    same path in the nominal and force cells until each robot's first impulse (drawn from
    its key), and not after it; the noise and combined cells' robots start where the
    nominal ones do."""
    duration = 4.0  # the first impulse falls within 2-3 s
    scenarios = ["nominal", "force", "noise", "combined"]
    result = evaluation.sweep(
        ["smc"],
        references=["circle"],
        variants=["feasible"],
        scenarios=scenarios,
        robots=evaluation.TRACE_ROBOTS,
        duration=duration,
    )
    traces = {c.scenario: np.asarray(c.traces) for c in result.cells}
    for name in scenarios[1:]:
        np.testing.assert_array_equal(traces[name][:, 0], traces["nominal"][:, 0])
    _, keys = evaluation.cell_draws(0, "circle", "feasible", evaluation.TRACE_ROBOTS)
    force = jt.disturbances.scenario("force")
    time = np.arange(traces["nominal"].shape[1]) * jt.RobotParams().ts
    for i in range(evaluation.TRACE_ROBOTS):
        k_disturbance, _ = jax.random.split(keys[i])  # as closed_loop.init_robot splits it
        start = float(jt.disturbances.draw(force, k_disturbance, duration).impulse_start[0])
        assert 2.0 <= start <= 3.0
        before = time <= start
        np.testing.assert_array_equal(traces["force"][i, before], traces["nominal"][i, before])
        assert not np.array_equal(traces["force"][i, ~before], traces["nominal"][i, ~before])


@pytest.mark.slow
def test_segments_that_share_a_reference_equal_segments_that_sample_their_own():
    """``same_reference=True`` samples the first segment's reference for all: the same
    numbers as each segment sampling its own, bitwise; segments of another layout are
    refused."""
    reference = evaluation._stack(
        [jt.references.circle(), jt.references.circle().with_time_scale(0.5)]
    )

    def spec(scenario, robots=4):
        return batch.build_spec(
            jt.controllers.lqr(),
            reference,
            batch.Request(
                duration=0.5,
                scenario=scenario,
                robots=robots,
                key=7,
                axes=batch.Axes(reference="groups"),
                groups=2,
            ),
        )

    specs = (spec("nominal"), spec("noise"), spec("lag"))
    output = batch.Streaming(metrics.MetricConfig(0.01, 50), trace=2)
    shared = batch.run_segments(specs, output, same_reference=True)
    own = batch.run_segments(specs, output)
    chex.assert_trees_all_equal(shared, own)
    assert not np.allclose(shared[0][1].metrics["rmse"], shared[1][1].metrics["rmse"])
    with pytest.raises(ValueError, match="share a reference need the same robots and groups"):
        batch.run_segments((spec("nominal"), spec("noise", robots=6)), output, same_reference=True)


def test_segments_of_one_scan_need_the_same_number_of_steps():
    specs = tuple(
        batch.build_spec(
            jt.controllers.smc(),
            jt.references.circle(),
            batch.Request(duration=duration, robots=2),
        )
        for duration in (0.1, 0.2)
    )
    with pytest.raises(ValueError, match="segments of one scan need the same number of steps"):
        batch.run_segments(specs, batch.FINAL)


DEVICE_SCRIPT = """
import sys, numpy as np, jax, jaxtrack as jt
from jaxtrack import evaluation
jax.config.update("jax_compilation_cache_dir", sys.argv[3])
assert jax.device_count() == int(sys.argv[2])
ref = jt.references.feasible_variant(jt.references.figure_eight())
run = dict(duration=1.0, robots=7, scenario="combined", key=4)
out = {}
r = jt.simulate(jt.controllers.smc(), ref, **run)
out["pose"], out["diverged"] = np.asarray(r.pose), np.asarray(r.diverged)
m = jt.evaluate_metrics(jt.controllers.smc(), ref, **run)
out.update({"evaluate/" + k: np.asarray(v) for k, v in m.items()})
s = evaluation.sweep(["lqr"], references=["figure_eight"], variants=["feasible"],
                     scenarios=["nominal", "noise", "combined"], robots=3, duration=1.0)
for c in s.cells:
    out.update({c.scenario + "/" + k: np.asarray(v) for k, v in c.per_robot.items()})
    out[c.scenario + "/curves"] = np.stack(
        [c.mean_position_error, c.mean_heading_error, c.mean_effort_rate])
    out[c.scenario + "/traces"] = np.asarray(c.traces)
    for k, v in c.metrics.items():
        if k != "diverged":
            out[c.scenario + "/mean/" + k] = np.float64(v["mean"])
            out[c.scenario + "/ci95/" + k] = np.float64(v["ci95"])
np.savez(sys.argv[1], **out)
"""


@pytest.mark.slow
def test_rollout_and_sweep_results_do_not_depend_on_the_number_of_devices(tmp_path):
    """7 robots recorded and streamed, and a sweep of 3 cells x 3 robots (each cell its
    scenario's segment of one rollout), on 1, 2 and 4 forced CPU devices: neither 2 nor 4
    divides 7 or 3, so the robot axes are padded to 8 and 4 (docs/DESIGN.md, "Scale").
    Every per-robot output keeps exactly its robots, and no metric, mean, CI, curve or
    trace sees a padded one.

    The device counts agree to float32 rounding only: XLA's CPU compiler optimises a
    module partitioned over several devices differently (algebraic simplification and
    where multiply-adds are contracted to FMA), so the plant integration rounds
    differently by an ulp now and then (measured here: 7e-8 relative in the poses, up to
    1.9e-7 in a per-robot metric; with ``--xla_cpu_max_isa=SSE4_2
    --xla_disable_hlo_passes=algsimp`` 1 and 2 devices agreed bitwise on the rollouts).
    The per-device part of a segment differs too (2 and 1 of its 4 robots on 2 and 4
    devices), and the mean curves of a cell spread over several devices are sums of
    per-device partial sums, added in another order (2.5e-7 relative). Tolerance: 1e-6
    relative (poses and traces also 1e-7 m absolute, for coordinates near zero; a CI
    half-width, a standard deviation of 3 nearly equal numbers, also 1e-6 of its mean);
    the time metrics, multiples of Ts, could move by a sample if a threshold crossing
    fell within that rounding, and do not for these draws."""
    cache = str(Path(__file__).resolve().parent.parent / ".jax_cache")
    results = {}
    for devices in (1, 2, 4):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
        out = tmp_path / f"devices{devices}.npz"
        subprocess.run(
            [sys.executable, "-c", DEVICE_SCRIPT, str(out), str(devices), cache],
            env=env,
            check=True,
            timeout=300,
        )
        results[devices] = dict(np.load(out))
    one = results[1]
    assert one["pose"].shape == (7, 100, 3) and one["evaluate/rmse"].shape == (7,)
    assert one["noise/rmse"].shape == (3,) and one["noise/curves"].shape == (3, 100)
    assert np.ptp(one["evaluate/rmse"]) > 1e-3  # the robots differ: not a vacuous check
    for devices in (2, 4):
        assert results[devices].keys() == one.keys()
        for key, want in one.items():
            got = results[devices][key]
            assert got.shape == want.shape, key
            if want.dtype == bool:
                np.testing.assert_array_equal(got, want, err_msg=key)
                continue
            atol = 1e-7 if key == "pose" or key.endswith("/traces") else 0
            if "/ci95/" in key:
                atol = 1e-6 * abs(float(one[key.replace("/ci95/", "/mean/")]))
            np.testing.assert_allclose(
                got, want, rtol=1e-6, atol=atol, err_msg=f"{devices} devices: {key}"
            )


@pytest.mark.parametrize(
    "call, message",
    [
        (
            lambda: jt.simulate(
                jt.controllers.smc(), jt.references.circle(), duration=60.0, robots=1_000_000
            ),
            r"recording 1000000 robots for 6000 steps needs about \d+ GiB, above the memory "
            r"budget of 4 GiB; use fewer robots",
        ),
        (
            lambda: evaluation.sweep(["smc"], robots=100_000_000),
            r"one sweep cell of 100000000 robots for 6000 steps needs about .* above the memory",
        ),
        (
            lambda: evaluation.sweep(["smc"], robots=4, duration=1e7),
            r"one sweep cell of 4 robots for 1000000000 steps needs about .* above the memory",
        ),
        (
            lambda: jt.evaluate_metrics(
                jt.controllers.smc(), jt.references.circle(), metrics=["rmse", "iea"]
            ),
            r"unknown metric 'iea'; choose from rmse, iae",
        ),
        (
            lambda: jt.simulate(
                jt.controllers.smc(), jt.references.circle(), robots=2, max_memory_gb=-1.0
            ),
            r"max_memory_gb must be a positive number of GiB or None",
        ),
    ],
)
@pytest.mark.slow
def test_requests_over_the_memory_budget_and_unknown_metrics_fail_in_one_sentence(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_evaluate_metrics_selects_metrics_and_a_larger_budget_lets_a_run_through(
    feasible_references,
):
    ref = feasible_references["circle"]
    out = jt.evaluate_metrics(
        jt.controllers.smc(), ref, duration=1.0, robots=2, metrics=["rmse"], max_memory_gb=None
    )
    assert set(out) == {"rmse", "diverged"} and out["rmse"].shape == (2,)
