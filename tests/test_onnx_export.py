"""The ONNX export of a trained run's actor (``python -m jaxtrack.export RUN OUT --format
onnx``, docs/DEPLOY.md, "ONNX (the actor only)"): run by onnxruntime, the exported actor of
``models/hybrid-seed0`` equals the JAX actor to 1e-5 on random observations, at any batch
size; bad input is refused with one sentence.

The refusals run without the optional extra (``pip install -e ".[onnx]"``); the tests that
build or run a model skip where ``onnx`` or ``onnxruntime`` is not installed.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import export
from jaxtrack import onnx_export as ox
from jaxtrack.controllers.policy import observation_size, policy_controller
from jaxtrack.controllers.registry import structure as make_structure
from jaxtrack.env_config import EnvConfig
from jaxtrack.learned import load_run
from jaxtrack.numpy_export import controller_arrays
from jaxtrack.rl.networks import Actor, actor_from_params

MODEL = "models/hybrid-seed0"
#: Largest allowed |ONNX - JAX| per action (float32).
TOLERANCE = 1e-5


def _one_sentence(err: str) -> str:
    """The single ``error: ...`` line of a refusal (no traceback)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert lines[0].endswith("."), err
    return lines[0]


def _onnx():
    pytest.importorskip("onnx")
    return pytest.importorskip("onnxruntime")


def _session(path):
    ort = _onnx()
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


# refusals: these run without the extra


def test_a_baseline_is_refused_with_one_sentence(tmp_path, capsys):
    out = tmp_path / "out"
    assert export.main(["smc", str(out), "--format", "onnx"]) == 2
    line = _one_sentence(capsys.readouterr().err)
    assert "smc is a baseline, which has no actor" in line
    assert not out.exists()


def test_an_existing_out_is_refused_without_overwrite(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert export.main([MODEL, str(out), "--format", "onnx"]) == 2
    assert "pass --overwrite" in _one_sentence(capsys.readouterr().err)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_a_missing_extra_is_named_in_one_sentence(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    out = tmp_path / "out"
    assert export.main([MODEL, str(out), "--format", "onnx"]) == 2
    line = _one_sentence(capsys.readouterr().err)
    assert 'pip install -e ".[onnx]"' in line
    assert not out.exists()


def test_the_layout_names_every_value_of_an_observation_with_a_history():
    """A td3 policy with three decisions of history (random actor weights): the
    layout of ``actor_onnx.json`` names eq. 13's 13 values, then each row's values."""
    config = EnvConfig(history=3)
    structure = make_structure("td3", config.robot_params())
    size = observation_size(structure.action_size, 3)
    actor = Actor(hidden_sizes=(8,), action_size=structure.action_size)
    params = actor.init(jax.random.key(0), jnp.zeros((size,)))
    arrays = controller_arrays(policy_controller(structure, actor.apply, params, config))
    info = ox.observation_info(arrays, "a policy")
    assert info["input"]["shape"] == ["batch", size] and info["history"] == 3
    names = info["observation"]
    assert len(names) == size and names[:13] == list(ox.OBSERVATION_NAMES)
    assert names[13] == "history row 0 (newest first): action[0]"
    assert names[-1] == "history row 2 (newest first): w / w_max"


# the model: these need onnx and onnxruntime


def test_a_directory_that_is_not_a_run_is_refused(tmp_path, capsys):
    _onnx()
    (tmp_path / "empty").mkdir()
    assert export.main([str(tmp_path / "empty"), str(tmp_path / "out"), "--format", "onnx"]) == 2
    assert "is not a training run" in _one_sentence(capsys.readouterr().err)


def test_a_small_actor_equals_its_flax_module(tmp_path):
    """actor_model alone (no run to load): a 5-16-8-3 actor with random weights."""
    _onnx()
    rng = np.random.default_rng(1)
    sizes = [5, 16, 8, 3]
    layers = [
        (rng.normal(size=(a, b)).astype(np.float32), rng.normal(size=b).astype(np.float32))
        for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    params = {"params": {f"Dense_{i}": {"kernel": k, "bias": b} for i, (k, b) in enumerate(layers)}}
    path = tmp_path / "small.onnx"
    path.write_bytes(ox.actor_model(layers).SerializeToString())
    obs = (2 * rng.normal(size=(64, 5))).astype(np.float32)
    got = _session(path).run([ox.OUTPUT_NAME], {ox.INPUT_NAME: obs})[0]
    want = np.asarray(actor_from_params(params, 3).apply(params, jnp.asarray(obs)))
    assert got.shape == (64, 3)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """OUT of ``--format onnx --overwrite`` of MODEL into a directory that already holds a
    stale ``actor.onnx`` and a file of the user's."""
    _onnx()
    out = tmp_path_factory.mktemp("onnx-export")
    (out / ox.ONNX_FILE).write_bytes(b"stale")
    (out / "notes.txt").write_text("mine")
    assert export.main([MODEL, str(out), "--format", "onnx", "--overwrite"]) == 0
    return out


@pytest.fixture(scope="module")
def jax_actor():
    """``obs -> action`` of MODEL's actor in JAX (``actor_from_params(...).apply``)."""
    params = load_run(MODEL).actor_params
    layers = params["params"]
    action_size = int(layers[f"Dense_{len(layers) - 1}"]["kernel"].shape[1])
    apply = jax.jit(actor_from_params(params, action_size).apply)
    return lambda obs: np.asarray(apply(params, jnp.asarray(obs, jnp.float32)))


def _observations(info: dict, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` observations: half normal with std 2, half eq. 13 of errors, rates, integrals
    and references drawn in physical units around the robot's range and scaled by the
    run's own scales (``OUT/actor_onnx.json``)."""
    size = info["input"]["shape"][1]
    wide = 2 * rng.normal(size=(n // 2, size))
    m = n - n // 2
    e = rng.uniform(-1, 1, (m, 3)) * [0.6, 0.6, np.pi]
    rates = rng.uniform(-1, 1, (m, 3)) * [0.5, 0.5, 2 * info["w_max"]]
    clip = info["obs_integral_clip"]
    integral = np.clip(rng.uniform(-1.5, 1.5, (m, 3)) * clip, -clip, clip)
    ref = np.stack(
        [
            rng.uniform(0, info["v_max"], m),
            rng.uniform(-info["w_max"], info["w_max"], m),
            rng.uniform(-info["a_max"], info["a_max"], m),
            rng.uniform(-info["alpha_max"], info["alpha_max"], m),
        ],
        -1,
    )
    limits = [info["v_max"], info["w_max"], info["a_max"], info["alpha_max"]]
    physical = np.concatenate(
        [
            e / info["obs_error_scale"],
            rates / info["obs_rate_scale"],
            integral / clip,
            ref / limits,
            rng.uniform(-1, 1, (m, size - 13)),  # a history's rows, where the run has one
        ],
        -1,
    )
    return np.concatenate([wide, physical]).astype(np.float32)


@pytest.mark.slow
def test_the_onnx_actor_equals_the_jax_actor(exported, jax_actor):
    info = json.loads((exported / ox.INFO_FILE).read_text())
    obs = _observations(info, 1024, np.random.default_rng(0))
    got = _session(exported / ox.ONNX_FILE).run([ox.OUTPUT_NAME], {ox.INPUT_NAME: obs})[0]
    want = jax_actor(obs)
    gap = float(np.max(np.abs(got - want)))
    print(f"max |onnxruntime - jax| over {len(obs)} observations: {gap:.3g}")
    assert got.shape == want.shape == (len(obs), info["output"]["shape"][1])
    assert np.all(np.abs(got) <= 1)
    assert gap <= TOLERANCE


@pytest.mark.slow
def test_the_batch_dimension_is_dynamic(exported, jax_actor):
    session = _session(exported / ox.ONNX_FILE)
    (given,), (taken,) = session.get_inputs(), session.get_outputs()
    assert (given.name, given.type, given.shape[0]) == (ox.INPUT_NAME, "tensor(float)", "batch")
    assert (taken.name, taken.shape[0]) == (ox.OUTPUT_NAME, "batch")
    rng = np.random.default_rng(2)
    for batch in (1, 256):
        obs = (2 * rng.normal(size=(batch, given.shape[1]))).astype(np.float32)
        got = session.run([ox.OUTPUT_NAME], {ox.INPUT_NAME: obs})[0]
        assert got.shape == (batch, taken.shape[1])
        np.testing.assert_allclose(got, jax_actor(obs), rtol=0, atol=TOLERANCE)


@pytest.mark.slow
def test_the_export_writes_the_model_and_its_layout_and_leaves_other_files(exported):
    import onnx

    model = onnx.load(exported / ox.ONNX_FILE)
    onnx.checker.check_model(model)
    assert [n.op_type for n in model.graph.node] == ["Gemm", "Relu", "Gemm", "Relu", "Gemm", "Tanh"]
    info = json.loads((exported / ox.INFO_FILE).read_text())
    assert info["input"] == {"name": "observation", "shape": ["batch", 13], "dtype": "float32"}
    assert info["output"]["name"] == "action" and info["structure"] == "hybrid"
    assert len(info["observation"]) == 13 and info["history"] == 0
    assert info["obs_error_scale"] == [0.3, 0.3, 0.5]
    assert (exported / "notes.txt").read_text() == "mine"
