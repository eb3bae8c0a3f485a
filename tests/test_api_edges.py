"""Edges of the Python API a new user hits: a custom curve of the wrong shape, the
plotting helpers' inputs, and plotting leaving a notebook's backend alone."""

import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import plotting
from jaxtrack.learned import load_controller


@pytest.mark.parametrize(
    "curve, message",
    [
        (lambda t: jnp.sin(t), "it returned arrays of shapes [()]."),
        (lambda t: (t, t, t), "it returned arrays of shapes [(), (), ()]."),
        (lambda t: (jnp.ones(3) * t, t), "it returned arrays of shapes [(3,), ()]."),
        (lambda t: float(t), "raised ConcretizationTypeError"),
        (lambda t: "north", "raised TypeError"),
    ],
    ids=["scalar", "triple", "vector-x", "not-jittable", "string"],
)
def test_custom_curve_of_the_wrong_kind_is_one_sentence(curve, message):
    with pytest.raises(ValueError, match="^custom reference curve must ") as info:
        jt.references.custom(curve)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_custom_curve_accepts_a_pair_or_a_stacked_pair():
    """(x, y) as two scalars or as one (2,) array give the same reference."""
    pair = jt.references.custom(lambda t: (0.1 * t, 0.5 * jnp.sin(0.2 * t)))
    stacked = jt.references.custom(lambda t: jnp.stack([0.1 * t, 0.5 * jnp.sin(0.2 * t)]))
    t = jnp.float32(3.0)
    expected = np.array([0.3, 0.5 * np.sin(0.6)], np.float32)
    np.testing.assert_allclose(pair.position(t), expected, rtol=1e-6)
    np.testing.assert_allclose(stacked.position(t), expected, rtol=1e-6)


def fake_rollout(robots=4, steps=10, pose_dim=3):
    """The two fields trajectory_figure reads, with known values."""
    t = np.linspace(0.0, 1.0, steps)
    reference = np.stack([t, t**2, 0 * t], -1)[None].repeat(robots, 0)
    pose = reference + np.arange(robots)[:, None, None] * 0.1
    return SimpleNamespace(pose=pose[..., :pose_dim], reference=reference)


def test_trajectory_figure_draws_the_reference_and_the_first_robots():
    rollout = fake_rollout()
    ax = plotting.trajectory_figure(rollout, robots=2)
    reference, *paths = ax.get_lines()
    np.testing.assert_array_equal(reference.get_xydata(), rollout.reference[0, :, :2])
    assert len(paths) == 2
    for line, pose in zip(paths, rollout.pose, strict=False):
        np.testing.assert_array_equal(line.get_xydata(), pose[:, :2])
    plt.close(ax.figure)


@pytest.mark.parametrize(
    "rollout, robots, message",
    [
        (fake_rollout(), 0, "robots must be a positive integer, got 0."),
        (fake_rollout(), 2.5, "robots must be a positive integer, got 2.5."),
        (fake_rollout(pose_dim=2), 8, "pose and reference are (robots, steps, 3) arrays"),
        (SimpleNamespace(pose=np.zeros((10, 3))), 8, "(robots, steps, 3) arrays"),
        ({"pose": np.zeros((1, 10, 3))}, 8, "needs a Rollout"),
    ],
    ids=["zero-robots", "fractional-robots", "2d-pose", "unbatched", "a-dict"],
)
def test_trajectory_figure_rejects_bad_input_in_one_sentence(rollout, robots, message):
    with pytest.raises(ValueError) as info:
        plotting.trajectory_figure(rollout, robots=robots)
    assert message in str(info.value) and "\n" not in str(info.value)


@pytest.mark.slow
def test_importing_plotting_keeps_the_backend_and_use_file_backend_switches_it():
    """A notebook's inline backend survives ``import jaxtrack.plotting``; the CLIs'
    ``use_file_backend`` selects Agg. (A fresh process: the backend is global.)"""
    code = (
        "import matplotlib; matplotlib.use('svg'); import jaxtrack.plotting as p; "
        "print(matplotlib.get_backend()); p.use_file_backend(); print(matplotlib.get_backend())"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    assert [name.lower() for name in proc.stdout.split()] == ["svg", "agg"]


def one_sentence(info) -> str:
    message = str(info.value)
    assert "\n" not in message and message.endswith("."), message
    return message


@pytest.mark.parametrize(
    "curve, message",
    [
        (lambda t: (jnp.nan * t, t), "at t = 0 s it returned (x, y) = (nan, 0)."),
        (lambda t: (t, 1 / (t - 30.0)), "at t = 30 s it returned (x, y) = (30, inf)."),
    ],
    ids=["nan-from-the-start", "inf-later"],
)
def test_custom_curve_that_is_not_finite_is_refused_when_built(curve, message):
    with pytest.raises(ValueError, match="^custom reference curve must be finite; ") as info:
        jt.references.custom(curve)
    assert message in one_sentence(info)


def test_check_feasibility_names_where_the_reference_is_not_finite():
    """NaN after custom's check span (its first 60 s), found by check_feasibility."""
    late = jt.references.custom(lambda t: (0.1 * t, jnp.where(t >= 90.0, jnp.nan, 0.0 * t)))
    with pytest.raises(ValueError, match=r"not finite; its y is nan at t = 90 s\.$") as info:
        jt.check_feasibility(late, duration=100.0, samples=101)
    one_sentence(info)


@pytest.mark.parametrize("scale", [0, -1, float("nan"), float("inf")])
def test_with_time_scale_follows_the_constructors_rule(scale):
    with pytest.raises(ValueError, match="time_scale must be a positive finite number") as info:
        jt.references.circle().with_time_scale(scale)
    one_sentence(info)
    with pytest.raises(ValueError, match="time_scale must be a positive finite number"):
        jt.references.circle(time_scale=scale)


@pytest.mark.parametrize(
    "reference, robot, message",
    [
        ("circle", None, "check_feasibility needs a Reference such as jt.references.circle()"),
        (None, {"v_max": 0.26}, "check_feasibility needs robot to be a RobotParams, got dict."),
        (None, jt.RobotParams(v_max=jnp.float32(-1)), "v_max must be positive, got -1.0."),
    ],
    ids=["a-name", "a-dict-robot", "negative-v_max-array"],
)
def test_check_feasibility_refuses_what_is_not_a_reference_or_a_robot(reference, robot, message):
    reference = jt.references.circle() if reference is None else reference
    with pytest.raises(ValueError, match="^check_feasibility needs |^robot parameter ") as info:
        jt.check_feasibility(reference, robot, samples=11)
    assert message in one_sentence(info)


@pytest.mark.parametrize(
    "field, value, rule",
    [
        ("v_max", -1, "must be positive, got -1.0."),
        ("v_max", 0, "must be positive, got 0.0."),
        ("w_max", 0.0, "must be positive"),
        ("a_max", -0.5, "must be positive"),
        ("alpha_max", float("nan"), "must be positive, got nan."),
        ("mass", 0.0, "must be positive"),
        ("inertia", -0.03, "must be positive"),
        ("wheel_radius", 0, "must be positive"),
        ("wheel_separation", np.float32(-0.2), "must be positive"),
        ("torque_max", np.array([1.0, 0.0]), "must be positive, got 0.0."),
        ("b_v", float("inf"), "must be finite and >= 0, got inf."),
    ],
)
def test_robot_params_refuse_a_value_out_of_range_naming_the_field(field, value, rule):
    with pytest.raises(ValueError, match=f"^robot parameter {field} must be ") as info:
        jt.RobotParams(**{field: value})
    assert rule in one_sentence(info)


def test_robot_params_still_work_as_a_pytree_under_jit_vmap_and_tree_map():
    """Tracers, JAX arrays and the sentinels of vmap's axis handling are not checked."""
    robot = jt.RobotParams()
    masses = jax.vmap(lambda m: robot.replace(mass=m).mass)(jnp.array([1.0, 2.0]))
    np.testing.assert_array_equal(masses, [1.0, 2.0])
    doubled = jax.jit(lambda r: jax.tree.map(lambda x: 2 * x, r))(robot)
    assert float(doubled.v_max) == pytest.approx(0.52)
    batched = jax.tree.map(lambda x: jnp.full((2,), x), robot)
    out = jax.vmap(lambda r: r.v_max * r.mass, in_axes=(0,))(batched)
    np.testing.assert_allclose(out, [0.26 * 1.8] * 2, rtol=1e-6)
    assert jax.grad(lambda r: r.mass**2)(robot).v_max == 0.0
    assert robot.unlimited().v_max == float("inf")


@pytest.mark.parametrize(
    "per_robot, message",
    [
        ({}, "it is missing 'diverged' and a metric such as 'rmse' (got keys [])."),
        ({"rmse": np.ones(2)}, "it is missing 'diverged' (got keys ['rmse'])."),
        ({"diverged": np.zeros(2, bool)}, "it is missing a metric such as 'rmse'"),
        ({"rmse": np.ones(3), "diverged": np.zeros(2, bool)}, "'rmse' has shape (3,)"),
        ([("rmse", 1.0)], "the per-robot dict of metrics.summarize(rollout), got list."),
    ],
    ids=["empty", "no-diverged", "no-metric", "lengths", "a-list"],
)
def test_aggregate_names_what_its_input_lacks(per_robot, message):
    with pytest.raises(ValueError, match="^aggregate needs ") as info:
        jt.metrics.aggregate(per_robot)
    assert message in one_sentence(info)


def test_aggregate_of_a_summary_subset_still_works():
    out = jt.metrics.aggregate({"rmse": np.array([1.0, 3.0, 9.0]), "diverged": [0, 0, 1]})
    assert out["rmse"]["mean"] == 2.0 and out["rmse"]["n"] == 2
    assert out["diverged"] == {"count": 1, "robots": 3}


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: jt.controllers.kanayama(kx="abc"), "kanayama: kx must be a number >= 0"),
        (lambda: jt.controllers.kanayama(ky=None), "kanayama: ky must be a number > 0"),
        (lambda: jt.controllers.pd(kd="x"), "pd: kd must be 3 numbers (or one for all) >= 0"),
        (lambda: jt.controllers.smc(lam="fast"), "smc: lam must be 2 numbers"),
        (lambda: jt.controllers.lqr(r=("a", 1)), "lqr: r must be 2 numbers"),
        (lambda: jt.controllers.hybrid_fixed(kd="x"), "hybrid-fixed: kd must be 3 numbers"),
        (lambda: jt.controllers.hybrid_fixed(logits="x"), "hybrid-fixed: logits must be 3"),
    ],
    ids=["kanayama", "kanayama-none", "pd", "smc", "lqr", "hybrid-fixed", "hybrid-logits"],
)
def test_a_gain_that_is_not_a_number_is_named_with_its_controller(build, message):
    with pytest.raises(ValueError, match="^[a-z-]+: [a-z]+ must be ") as info:
        build()
    assert message in one_sentence(info) and "got " in str(info.value)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"options": jt.controllers.NNFZOptions(forgetting="abc")},
            "forgetting must be in (0, 1], got 'abc'.",
        ),
        ({"teacher": "smc"}, "teacher must be the corrected SMC (smc()), got str."),
    ],
    ids=["forgetting", "teacher"],
)
def test_nnfz_arguments_that_are_not_numbers_or_an_smc_are_one_sentence(kwargs, message):
    with pytest.raises(ValueError) as info:
        jt.controllers.nnfz(pretraining=jt.controllers.PretrainOptions(pretrain=False), **kwargs)
    assert one_sentence(info) == message


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: jt.controllers.smc(eta=1e30), "at most (26, 182) (m/s, rad/s), got 1e+30."),
        (lambda: jt.controllers.kanayama(kx=2001.0), "at most 2000 (1/s), got 2001."),
        (lambda: jt.controllers.pd(kp=(1.0, 4e4, 1.0)), "at most 32000, got 40000."),
        (lambda: jt.controllers.lqr(q=1e7), "at most 1e+06, got 1e+07."),
    ],
    ids=["smc-eta", "kanayama-kx", "pd-kp", "lqr-q"],
)
def test_a_gain_above_its_documented_range_is_refused(build, message):
    with pytest.raises(ValueError, match=r"must be .* and at most ") as info:
        build()
    assert message in one_sentence(info)


@pytest.mark.slow
def test_the_paper_and_tuned_gains_lie_inside_the_ranges():
    """The paper's SMC gains, every corner of the tuning grids and the widest gains the
    hybrid's actions can decode to are admissible (the ranges refuse none of them)."""
    from jaxtrack import tuning
    from jaxtrack.controllers import hybrid_fixed
    from jaxtrack.controllers.structures import hybrid_ranges, split_gains

    assert jt.controllers.smc(literal=True).params.eta.tolist() == [10.0, 15.0]
    assert float(jt.controllers.kanayama(kx=2000.0).params.kx) == 2000.0
    for name, grid in tuning.GRIDS.items():
        for pick in (max, min):
            gains = {}
            for arg, components in grid.items():
                values = tuple(pick(c) for c in components)
                gains[arg] = values[0] if len(values) == 1 else values
            tuning.BUILDERS[name](**gains)  # raises if a corner is out of range
    ranges = hybrid_ranges(hybrid_fixed().params.gains)
    for edge in (ranges.low, ranges.high):
        g = split_gains(edge)
        hybrid_fixed(kp=g.kp, kd=g.kd, lam=g.lam, eta=g.eta, logits=g.logits)


@pytest.mark.parametrize("run_dir", [None, 3, ["runs/a"]], ids=["none", "an-int", "a-list"])
def test_load_controller_wants_a_path_to_a_run_directory(run_dir):
    with pytest.raises(TypeError, match="^run_dir must be a path to a run directory of train.py"):
        load_controller(run_dir)


@pytest.fixture(scope="module")
def tiny_trainer():
    """A 2-env Pendulum trainer with 16-16 networks: nothing here trains."""
    from jaxtrack.rl import Pendulum, TD3Config, make_train

    config = TD3Config(
        num_envs=2,
        total_steps=40,
        batch_size=8,
        buffer_size=64,
        learning_starts=20,
        hidden_sizes=(16, 16),
        steps_per_chunk=10,
        checkpoint_every=1,
        keep_checkpoints=1,
        updates_per_step=1,
    )
    return make_train(config, Pendulum(max_episode_steps=10))


@pytest.mark.slow
def test_trainer_takes_an_integer_seed_as_simulate_does(tiny_trainer):
    from_int = tiny_trainer.init(7)
    from_key = tiny_trainer.init(jax.random.key(7))
    for a, b in zip(jax.tree.leaves(from_int), jax.tree.leaves(from_key), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("seed", [-1, 2**32, True], ids=["negative", "too-large", "a-bool"])
def test_trainer_refuses_a_seed_outside_the_seed_rule(tiny_trainer, seed):
    with pytest.raises(ValueError, match="^key must be an integer ") as info:
        tiny_trainer.train(seed, progress=False)
    if seed is True:  # a bool is not a seed
        assert one_sentence(info).endswith("or a key from jax.random.key, got bool.")
    else:
        assert one_sentence(info) == f"key must be an integer from 0 to 4294967295, got {seed}."


def test_simulate_refuses_a_negative_seed_with_the_seed_rule():
    from jaxtrack.seeds import seed_key

    with pytest.raises(
        ValueError, match=r"^key must be an integer from 0 to 4294967295, got -1\.$"
    ):
        jt.simulate(jt.controllers.pd(), jt.references.circle(), duration=0.02, key=-1)
    with pytest.raises(ValueError, match=r"^--seed must be an integer from 0 to 4294967295"):
        seed_key(-1, "--seed")  # the sentence evaluate.py gives for --seed -1


def test_train_into_a_file_says_it_is_a_file(tiny_trainer, tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("not a run")
    with pytest.raises(ValueError, match=r"^run_dir .*notes\.txt is a file, not a directory\.$"):
        tiny_trainer.train(0, run_dir=target, progress=False)
    with pytest.raises(ValueError, match=r"is a file, not a directory \(its parent .*notes\.txt"):
        tiny_trainer.train(0, run_dir=target / "run", progress=False)
