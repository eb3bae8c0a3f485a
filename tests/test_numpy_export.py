"""The NumPy export (``python -m jaxtrack.export RUN OUT --format numpy``, docs/DEPLOY.md):
the exported controller drives the JAX plant along the same 60 s closed loop as the JAX
controller in ``simulate``, to 1e-5 m in position; it imports without JAX; bad input is
refused with one sentence."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtrack as jt
from jaxtrack import export
from jaxtrack import numpy_controller as nc
from jaxtrack.controllers.base import Controller, stateless_init
from jaxtrack.numpy_export import resolve
from jaxtrack.references import sample
from jaxtrack.rollout import control_step, init_robot, resolve_scenario

MODEL = "models/hybrid-seed0"
DURATION = 60.0
ROBOTS = 2
OFFSETS = np.array([[0.2, -0.1, 0.3], [-0.15, 0.25, -0.4]], np.float32)
#: (source, scenario) cells: the trained hybrid under nominal, noise and force; the
#: baselines under ``combined`` (force, parameter change and noise together).
CELLS = [
    (MODEL, "nominal"),
    (MODEL, "noise"),
    (MODEL, "force"),
    ("kanayama", "combined"),
    ("smc", "combined"),
    ("lqr", "combined"),
]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``{source: OUT}`` of ``python -m jaxtrack.export SOURCE OUT --format numpy``."""
    root = tmp_path_factory.mktemp("numpy-export")
    out = {}
    for source in dict.fromkeys(s for s, _ in CELLS):
        target = root / source.replace("/", "_")
        assert export.main([source, str(target), "--format", "numpy"]) == 0
        out[source] = target
    return out


def _load_copied(directory):
    """The copied ``jaxtrack_controller/`` package of an export, imported from its files
    (registered first, so its modules' relative imports find it)."""
    spec = importlib.util.spec_from_file_location(
        f"jaxtrack_controller_{directory.name}", directory / nc.MODULE_FILE
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _numpy_closed_loop(controller, reference, scenario_name, keys, duration=DURATION):
    """The JAX plant (``rollout.control_step``, disturbances included) driven by the NumPy
    controller's commands, one jitted plant step per sample; the true poses ``(robots,
    steps, 3)`` before each step, as ``simulate`` records them."""
    robot = jt.RobotParams()
    scenario = resolve_scenario(scenario_name, "dynamic")
    steps = int(round(duration / robot.ts))
    replay = Controller(jnp.zeros((ROBOTS, 2)), stateless_init, lambda u, s, m, r: (u, s), "u")
    states = jax.vmap(init_robot, in_axes=(None, None, None, None, 0, 0, None))(
        replay, reference, scenario, robot, jnp.asarray(OFFSETS), keys, steps * robot.ts
    )

    def measure(state):
        pose = jt.disturbances.measure(scenario, state.disturbance, state.plant.pose, state.step)
        return pose, state.plant.velocity, state.plant.pose

    times = jnp.arange(steps, dtype=jnp.float32) * robot.ts
    jax_refs = jax.vmap(sample, in_axes=(None, 0))(reference, times)

    @jax.jit
    def advance(states, u, k):
        ref = jax.tree_util.tree_map(lambda f: f[k], jax_refs)

        def one(state, u):
            command = replay.replace(params=u)
            new, _, _ = control_step(command, scenario, robot, "dynamic", state, ref)
            return new, measure(new)

        return jax.vmap(one)(states, u)

    refs = [np.asarray(getattr(jax_refs, f)) for f in nc.Reference._fields]
    measured = jax.jit(jax.vmap(measure))(states)
    state = controller.init(robots=ROBOTS)
    poses = np.empty((ROBOTS, steps, 3), np.float32)
    for k in range(steps):
        pose, velocity, true_pose = (np.asarray(x) for x in measured)
        poses[:, k] = true_pose
        ref = nc.Reference(*(field[k] for field in refs))
        u, state = controller.step(state, nc.Measurement(pose, velocity), ref)
        states, measured = advance(states, u, k)
    return poses


def _gap_to_jax(exported, source, scenario, one_robot_each=False):
    """The NumPy export of ``source`` and its JAX controller in ``simulate`` along the same
    60 s closed loop: the largest distance between their positions (m) and the JAX poses.
    ``one_robot_each``: each robot its own single-robot NumPy controller."""
    reference = jt.references.feasible_variant(jt.references.figure_eight())
    keys = jax.random.split(jax.random.key(7), ROBOTS)
    jax_rollout = jt.simulate(
        resolve(source),
        reference,
        duration=DURATION,
        plant="dynamic",
        scenario=scenario,
        initial_offset=OFFSETS,
        robots=ROBOTS,
        robot_keys=keys,
    )
    assert not np.any(np.asarray(jax_rollout.diverged))
    controller = _load_copied(exported[source]).load(exported[source])
    if one_robot_each:
        controller = _OneRobotEach(controller)
    poses = _numpy_closed_loop(controller, reference, scenario, keys)
    jax_poses = np.asarray(jax_rollout.pose)
    return np.max(np.linalg.norm(poses[..., :2] - jax_poses[..., :2], axis=-1)), jax_poses


@pytest.mark.parametrize(("source", "scenario"), CELLS)
@pytest.mark.slow
def test_the_numpy_export_tracks_like_the_jax_controller(exported, source, scenario):
    gap, jax_poses = _gap_to_jax(exported, source, scenario)
    print(f"{source} under {scenario}: {gap:.3g} m apart at most")
    assert gap < 1e-5, f"{source} under {scenario}: {gap:.3g} m apart"
    # The loop is a real tracking run, not two robots standing still together.
    assert np.max(np.abs(jax_poses[:, -1, :2] - jax_poses[:, 0, :2])) > 0.5


class _OneRobotEach:
    """A batch's ``init(robots=N)`` and ``step`` run as N controllers of one robot each
    (``init()``, pose ``(3,)``, NumPy scalars inside): the path a deployed controller takes."""

    def __init__(self, controller):
        self.controller = controller

    def init(self, robots):
        return [self.controller.init() for _ in range(robots)]

    def step(self, states, measurement, reference):
        pose, velocity = measurement
        steps = [
            self.controller.step(state, nc.Measurement(pose[i], velocity[i]), reference)
            for i, state in enumerate(states)
        ]
        return np.stack([u for u, _ in steps]), [state for _, state in steps]


@pytest.mark.parametrize(
    ("source", "scenario"),
    [
        pytest.param(MODEL, "noise", marks=pytest.mark.slow),
        ("lqr", "combined"),
        ("kanayama", "combined"),
    ],
)
def test_one_robot_at_a_time_tracks_like_the_jax_controller(exported, source, scenario):
    """The single-robot path (NumPy scalars for the errors and laws, ``take`` for the
    NNFZ's gathers) in the closed loop of the batch test, each robot its own controller."""
    gap, _ = _gap_to_jax(exported, source, scenario, one_robot_each=True)
    print(f"{source} under {scenario}, one robot at a time: {gap:.3g} m apart at most")
    assert gap < 1e-5, f"{source} under {scenario}, one robot at a time: {gap:.3g} m apart"


def test_one_robot_computes_the_same_bits_as_a_batch(exported):
    """The errors, every fixed law and the hybrid's fusion weights on one robot's NumPy
    scalars equal, bit for bit, the same robots as one batch of arrays: at headings on
    both sides of +-pi (the wrap), sliding surfaces beyond the boundary layer (the
    saturation), speeds off the LQR table's grid, and a NaN pose."""
    from jaxtrack.numpy_controller.nnfz import _softmax

    rng = np.random.default_rng(3)
    n = 64
    pose = np.stack(
        [rng.normal(0, 0.5, n), rng.normal(0, 0.5, n), rng.uniform(-7, 7, n)], -1
    ).astype(np.float32)
    pose[:4, 2] = [np.pi, -np.pi, np.nextafter(np.float32(np.pi), 4), 3 * np.pi]
    pose[4] = np.nan
    velocity = rng.normal(0.1, 0.3, (n, 2)).astype(np.float32)
    ref = nc.Reference(*rng.normal(0.1, 0.4, (7, n)).astype(np.float32))
    ref = ref._replace(v=np.linspace(-0.3, 0.5, n, dtype=np.float32))  # the LQR grid's ends
    params = {source: nc.load(path).params for source, path in exported.items()}
    smc, lqr, kanayama = params["smc"], params["lqr"], params["kanayama"]
    logits = [rng.normal(0, 3, n).astype(np.float32) for _ in range(3)]

    def laws(pose, velocity, ref, logits):
        e = nc.tracking_error(pose, ref)
        rates = nc.error_rates(e, velocity, ref)
        gains = [nc.components(smc[name]) for name in ("lam", "eta", "phi")]
        kp, kd = [nc.components(np.float32([0.8, 2.0, 1.5]) * k) for k in (1, 0.1)]
        out = [
            e,
            rates,
            nc.kanayama_command(kanayama, e, ref),
            nc.pd_command(kp, kd, e, rates, ref),
            nc.smc_command(*gains, e, ref),
            nc.lqr_command(lqr, e, ref),
            _softmax(logits),
        ]
        assert all(type(x) is type(e[0]) for values in out for x in values)  # noqa: E721
        return np.concatenate([np.stack(np.broadcast_arrays(*x), -1) for x in out], -1)

    def bits(x):
        """The float32 bits, -0 apart from +0; every NaN one NaN (its sign bit is the SIMD
        loop's or the scalar's, not the law's)."""
        return np.where(np.isnan(x), np.float32(np.nan), x).view(np.uint32)

    batch = laws(pose, velocity, ref, logits)
    for i in range(n):
        ref_i = nc.Reference(*(f[i] for f in ref))
        assert type(nc.tracking_error(pose[i], ref_i)[0]) is np.float32  # scalars, not arrays
        one = laws(pose[i], velocity[i], ref_i, [x[i] for x in logits])
        np.testing.assert_array_equal(bits(one), bits(batch[i]), f"robot {i}")
    # and the fusion weights are the array softmax's
    weights = np.stack(_softmax(logits), -1)
    np.testing.assert_array_equal(bits(weights), bits(nc.softmax(np.stack(logits, -1))))


def test_the_exported_controller_runs_without_jax(exported, tmp_path):
    out = exported[MODEL]
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(out)!r})
        import jaxtrack_controller as jc

        controller = jc.load({str(out)!r})
        state = controller.init()
        for k in range(25):
            m = jc.Measurement(pose=[0.1, -0.1, 0.2], velocity=[0.1, 0.0])
            r = jc.Reference(x=0.01 * k, y=0.0, theta=0.0, v=0.2, w=0.1, dv=0.0, dw=0.0)
            u, state = controller.step(state, m, r)
        assert u.shape == (2,) and all(abs(x) < 10 for x in u), u
        assert "jax" not in sys.modules and "jaxtrack" not in sys.modules, sorted(sys.modules)
        print("ok", controller.kind, controller.structure)
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["ok", "policy", "hybrid"]


def test_bad_input_is_refused_with_one_sentence(exported, tmp_path, capsys):
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    assert export.main([str(not_a_run), str(tmp_path / "o1"), "--format", "numpy"]) == 2
    assert "is not a training run" in capsys.readouterr().err

    with pytest.raises(SystemExit) as exit_info:
        export.main(["smc", str(tmp_path / "o2"), "--format", "tflite"])
    assert exit_info.value.code == 2
    capsys.readouterr()

    existing = exported["smc"]
    assert export.main(["smc", str(existing), "--format", "numpy"]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert export.main(["kanayama", str(existing), "--format", "numpy", "--overwrite"]) == 0
    assert nc.load(existing).kind == "kanayama"
    assert export.main(["smc", str(existing), "--format", "numpy", "--overwrite"]) == 0

    with np.load(existing / nc.WEIGHTS_FILE) as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(tmp_path / "v2.npz", **{**arrays, "format_version": np.asarray(2)})
    with pytest.raises(ValueError, match="format version 2, but this module reads version 1"):
        nc.load(tmp_path / "v2.npz")
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in arrays.items() if k != "eta"})
    with pytest.raises(ValueError, match=r"lacks the array\(s\) eta of a 'smc' controller"):
        nc.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="does not exist"):
        nc.load(tmp_path / "nowhere")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hybrid", "td3-pd"])
def test_a_policy_with_a_history_exports_and_tracks_like_the_jax_one(name):
    """A hybrid (and a td3-pd) policy with three decisions of history in its observation
    (random actor weights), exported and run in NumPy under noise: the same closed loop as
    in JAX, 5 s (50 decisions, so the history fills and rolls over). (With the weights
    scaled up 3x, the fed-back commands make a high-gain loop in which the rounding
    differences of NumPy and XLA grow to 4e-5 m within 2 s, so the check uses the weights
    as initialised.)"""
    from jaxtrack.controllers.policy import observation_size, policy_controller
    from jaxtrack.controllers.registry import structure as make_structure
    from jaxtrack.env_config import EnvConfig
    from jaxtrack.numpy_export import controller_arrays
    from jaxtrack.rl.networks import Actor

    config = EnvConfig(history=3)
    structure = make_structure(name, config.robot_params())
    actor = Actor(hidden_sizes=(16, 16), action_size=structure.action_size)
    obs = jnp.zeros((observation_size(structure.action_size, 3),))
    params = actor.init(jax.random.key(2), obs)
    policy = policy_controller(structure, actor.apply, params, config)
    exported = nc.NumpyController(controller_arrays(policy))
    reference = jt.references.feasible_variant(jt.references.figure_eight())
    keys = jax.random.split(jax.random.key(7), ROBOTS)
    duration = 5.0
    jax_rollout = jt.simulate(
        policy,
        reference,
        duration=duration,
        scenario="noise",
        initial_offset=OFFSETS,
        robots=ROBOTS,
        robot_keys=keys,
    )
    poses = _numpy_closed_loop(exported, reference, "noise", keys, duration)
    jax_poses = np.asarray(jax_rollout.pose)
    gap = np.max(np.linalg.norm(poses[..., :2] - jax_poses[..., :2], axis=-1))
    assert gap < 1e-5, f"{gap:.3g} m apart"
    # without the history the same weights drive another trajectory: the rows matter
    blind = nc.NumpyController({**controller_arrays(policy), "history": np.asarray(0)})
    with pytest.raises(ValueError, match="matmul|shapes|dimension"):
        _numpy_closed_loop(blind, reference, "noise", keys, 0.02)
