"""Multi-process runs (docs/EVALUATION.md, "Several processes"): two processes on localhost
give the per-robot metrics of one process; bad settings end with one sentence and exit code
2, within the timeout; the launcher's checks and its stopping of the rest."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxtrack import distributed, launch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402
import train  # noqa: E402

#: One cell of 7 robots (2 devices do not divide 7: one padded robot), 2 s.
SWEEP = [
    *("--controllers", "lqr", "--references", "figure_eight", "--variants", "feasible"),
    *("--scenarios", "combined", "--robots", "7", "--duration", "2"),
]
#: The time metrics are multiples of Ts: equal unless a threshold crossing moves.
TIME_METRICS = ("convergence_time", "settling_time")


def clean_env(**extra: str) -> dict[str, str]:
    """This environment without any multi-process setting, plus ``extra`` and the
    tests' compilation cache (tests/conftest.py)."""
    env = {k: v for k, v in os.environ.items() if k not in distributed.ENVIRONMENT.values()}
    env.pop("XLA_FLAGS", None)
    cache = {"JAX_COMPILATION_CACHE_DIR": str(ROOT / ".jax_cache")}
    cache.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.1")  # the sweep's small ops too
    return {**env, **cache, "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", **extra}


def per_robot(path: Path) -> dict[str, np.ndarray]:
    """The per-robot values of the only cell of a sweep's JSON (None: NaN)."""
    values = json.loads(path.read_text())["cells"][0]["per_robot"]
    return {k: np.array(v, dtype=float if k != "diverged" else bool) for k, v in values.items()}


@pytest.mark.slow
def test_two_processes_give_the_per_robot_metrics_of_one_process(tmp_path):
    """The same sweep (7 robots) as one process on one device and as two processes of one
    device each on localhost (robot axis padded to 8, sharded over both, gathered). Each
    process runs in its own directory with relative output paths, so anything process 1
    wrote would land in its directory: it must stay empty, and process 1 prints nothing.

    Measured here: every per-robot metric bitwise equal, the mean curves (not compared
    here) within 2e-7. Bitwise equality is not guaranteed: the two-process program is a
    module partitioned over two devices, which XLA's CPU compiler optimises differently
    from the one-device module (algebraic simplification, FMA contraction), the cause
    measured for several devices in one process (docs/DESIGN.md, "Scale"). Tolerance:
    1e-6 relative, as there."""
    dirs = {name: tmp_path / name for name in ("one", "p0", "p1")}
    for d in dirs.values():
        d.mkdir()
    outputs = ["--json", "out.json", "--per-robot", "--markdown", "out.md"]
    command = [sys.executable, str(ROOT / "evaluate.py"), *SWEEP, *outputs]
    run = dict(PYTHONPATH=str(ROOT), JAX_NUM_CPU_DEVICES="1")
    cluster = dict(
        JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{launch.free_port()}",
        JAXTRACK_NUM_PROCESSES="2",
        JAXTRACK_INIT_TIMEOUT="120",
        **run,
    )
    started = time.monotonic()
    procs = {
        "one": subprocess.Popen(command, cwd=dirs["one"], env=clean_env(**run)),
        **{
            name: subprocess.Popen(
                command,
                cwd=dirs[name],
                env=clean_env(**cluster, JAXTRACK_PROCESS_ID=name[1]),
                stdout=subprocess.PIPE,
                text=True,
            )
            for name in ("p0", "p1")
        },
    }
    stdout = {name: proc.communicate(timeout=240)[0] for name, proc in procs.items()}
    print(f"three processes in {time.monotonic() - started:.1f} s")
    assert {name: proc.returncode for name, proc in procs.items()} == dict(one=0, p0=0, p1=0)
    assert "Table 6" in stdout["p0"] and stdout["p1"] == ""
    assert list(dirs["p1"].iterdir()) == []
    assert (dirs["p0"] / "out.md").is_file()
    one, two = per_robot(dirs["one"] / "out.json"), per_robot(dirs["p0"] / "out.json")
    assert one.keys() == two.keys() and "rmse" in one
    assert one["rmse"].shape == (7,) and np.ptp(one["rmse"]) > 1e-4  # seven distinct robots
    for name, want in one.items():
        if want.dtype == bool or name in TIME_METRICS:
            np.testing.assert_array_equal(two[name], want, err_msg=name)
        else:
            np.testing.assert_allclose(two[name], want, rtol=1e-6, atol=0, err_msg=name)


@pytest.mark.parametrize(
    "argv, env, message",
    [
        (
            ["--processes", "0"],
            {},
            "error: the number of processes (--processes, JAXTRACK_NUM_PROCESSES) must be at "
            "least 1, got 0.",
        ),
        (
            [],
            {"JAXTRACK_NUM_PROCESSES": "0"},
            "error: the number of processes (--processes, JAXTRACK_NUM_PROCESSES) must be at "
            "least 1, got 0.",
        ),
        (
            ["--processes", "2", "--process-id", "2", "--coordinator", "127.0.0.1:1234"],
            {},
            "error: the process id (--process-id, JAXTRACK_PROCESS_ID) must be from 0 to 1 "
            "for 2 processes, got 2.",
        ),
        (
            ["--processes", "2"],
            {"JAXTRACK_PROCESS_ID": "-1"},
            "error: the process id (--process-id, JAXTRACK_PROCESS_ID) must be from 0 to 1 "
            "for 2 processes, got -1.",
        ),
        (
            [],
            {"JAXTRACK_NUM_PROCESSES": "two"},
            "error: JAXTRACK_NUM_PROCESSES must be an integer, got 'two'.",
        ),
        (
            ["--processes", "2", "--process-id", "1"],
            {},
            "error: a run of 2 processes needs the coordinator's address (--coordinator "
            "HOST:PORT or JAX_COORDINATOR_ADDRESS).",
        ),
        (
            ["--processes", "2", "--coordinator", "localhost"],
            {},
            "error: the coordinator address must look like HOST:PORT with a port from 1 to "
            "65535, got 'localhost'.",
        ),
        (
            ["--processes", "2"],
            {"JAX_COORDINATOR_ADDRESS": "host:99999"},
            "error: the coordinator address must look like HOST:PORT with a port from 1 to "
            "65535, got 'host:99999'.",
        ),
        (
            ["--init-timeout", "0"],
            {},
            "error: the initialisation timeout (--init-timeout, JAXTRACK_INIT_TIMEOUT) must "
            "be at least 1 second, got 0.",
        ),
        (
            ["--local-devices", "0"],
            {},
            "error: the local device count (--local-devices, JAX_NUM_CPU_DEVICES) must be at "
            "least 1, got 0.",
        ),
    ],
)
def test_settings_that_do_not_fit_are_one_sentence(argv, env, message, monkeypatch, capsys):
    """Checked before JAX is touched, so in this process; options win over variables."""
    for variable in distributed.ENVIRONMENT.values():
        monkeypatch.delenv(variable, raising=False)
    for variable, value in env.items():
        monkeypatch.setenv(variable, value)
    assert evaluate.main([*SWEEP, *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [message]


def test_train_refuses_a_multi_process_run(monkeypatch, capsys):
    """train.py does not join several processes yet; it says what is missing."""
    monkeypatch.setenv("JAXTRACK_NUM_PROCESSES", "2")
    assert train.main(["--total-steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(
        "error: train.py runs in one process only, but JAXTRACK_NUM_PROCESSES asks for 2: its "
        "environments are split over this process's devices only, and its checkpoints"
    )
    monkeypatch.setenv("JAXTRACK_NUM_PROCESSES", "1")
    distributed.single_process_only("train.py", "unused")  # one process is fine


def test_an_option_wins_over_the_environment(monkeypatch):
    monkeypatch.setenv("JAXTRACK_NUM_PROCESSES", "0")
    monkeypatch.setenv("JAXTRACK_PROCESS_ID", "5")
    config = distributed.resolve(distributed.DistributedConfig(processes=1, process_id=0))
    assert (config.processes, config.process_id, config.coordinator) == (1, 0, None)


@pytest.mark.slow
def test_a_coordinator_that_cannot_be_reached_ends_within_the_timeout(tmp_path):
    """Process 1 with nobody at the coordinator's port, and process 0 whose partner never
    comes, each with a 3 s timeout: one sentence, exit code 2, no C++ fatal error or
    traceback (JAX's own deadline aborts the process), and back within the timeout plus
    Python's and JAX's start-up."""
    timeout, port, lonely_port = 3, launch.free_port(), launch.free_port()
    env = clean_env(PYTHONPATH=str(ROOT), JAX_NUM_CPU_DEVICES="1")

    def alone(process_id: int, port: int) -> subprocess.Popen:
        cluster = ["--processes", "2", "--process-id", str(process_id)]
        cluster += ["--coordinator", f"127.0.0.1:{port}", "--init-timeout", str(timeout)]
        command = [sys.executable, str(ROOT / "evaluate.py"), *SWEEP, *cluster]
        return subprocess.Popen(command, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True)

    started = time.monotonic()
    worker, coordinator = alone(1, port), alone(0, lonely_port)  # nobody at either's port
    errors = {name: p.communicate(timeout=60)[1] for name, p in (("1", worker), ("0", coordinator))}
    elapsed = time.monotonic() - started
    assert worker.returncode == 2 and coordinator.returncode == 2, errors
    assert errors["1"].strip().splitlines() == [
        f"error: cannot reach the coordinator at 127.0.0.1:{port} within {timeout} s; start "
        "process 0 there or check --coordinator and --init-timeout."
    ]
    lines = errors["0"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: process 0 waited 3 s at 127.0.0.1:")
    assert lines[0].endswith("for the other 1 process(es) to join, and not all of them did.")
    assert elapsed < timeout + 15, elapsed
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--processes", "2"], "error: no script given; name it after --, e.g. python -m"),
        (["--processes", "2", "--"], "error: no script given; name it after --, e.g. python -m"),
        (["--processes", "0", "--", "evaluate.py"], "error: --processes must be at least 1, got"),
        (["--processes", "2", "--", "nowhere.py"], "error: script nowhere.py not found."),
        (
            ["--processes", "2", "--devices-per-process", "0", "--", "evaluate.py"],
            "error: --devices-per-process must be at least 1, got 0.",
        ),
        (["--processes", "2", "--port", "0", "--", "x.py"], "error: --port must be from 1 to"),
    ],
)
def test_launcher_input_that_does_not_fit_is_one_sentence(argv, message, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert launch.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message), err


CHILD = """
import os, sys, time
me = int(os.environ["JAXTRACK_PROCESS_ID"])
print("id", me, os.environ["JAXTRACK_NUM_PROCESSES"], os.environ["JAX_COORDINATOR_ADDRESS"],
      os.environ["JAX_NUM_CPU_DEVICES"], os.environ["JAXTRACK_INIT_TIMEOUT"], flush=True)
if me == 2:
    print("process 2 gives up", file=sys.stderr, flush=True)
    sys.exit(3)
time.sleep(60)
"""


def test_launcher_sets_the_environment_and_stops_the_rest_when_one_fails(tmp_path):
    """Three processes of a script without JAX: process 2 fails at once with code 3; the
    launcher passes on its code, its stderr with a prefix, process 0's output as it is,
    and does not wait for the other two's 60 s."""
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    args = ["--processes", "3", "--devices-per-process", "2", "--port", "23456"]
    started = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "jaxtrack.launch", *args, "--timeout", "9", "--", str(script)],
        cwd=ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 3, proc.stderr
    assert time.monotonic() - started < 30
    assert proc.stdout.strip().splitlines() == ["id 0 3 127.0.0.1:23456 2 9"]
    assert "[process 2] process 2 gives up" in proc.stderr.splitlines()


@pytest.mark.slow
def test_when_process_0_refuses_its_output_every_process_stops(tmp_path):
    """An existing --json without --overwrite: process 0 says so, process 1 stops with the
    same sentence (it does not run on alone into collectives), the file is kept, exit 2."""
    out = tmp_path / "sweep.json"
    out.write_text("keep me")
    proc = subprocess.run(
        [sys.executable, "-m", "jaxtrack.launch", "--processes", "2", "--timeout", "60", "--"]
        + [str(ROOT / "evaluate.py"), *SWEEP, "--json", str(out)],
        cwd=ROOT,
        env=clean_env(PYTHONPATH=str(ROOT)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    sentence = f"{out} already exists; pass --overwrite to replace it."
    lines = proc.stderr.strip().splitlines()
    assert f"error: {sentence}" in lines
    assert f"[process 1] error: process 0 stopped the run: {sentence}" in lines, lines
    assert out.read_text() == "keep me" and list(tmp_path.iterdir()) == [out]


def test_launcher_refuses_more_processes_than_the_machine_holds(capsys, monkeypatch):
    """64 processes on a 2-core machine (this project's) are refused before any starts;
    the cap is checked alone for what fits, so no process is started here."""
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(launch.os, "cpu_count", lambda: 2)
    started = []
    monkeypatch.setattr(launch.subprocess, "Popen", lambda *a, **k: started.append(a))
    assert launch.main(["--processes", "64", "--", "evaluate.py"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: --processes 64 x --devices-per-process 1 = 64 CPU devices is more than this "
        "machine's 2 cores hold (at most 4 per core, 8 in all); start fewer."
    ]
    assert started == []
    with pytest.raises(launch.LaunchError, match=r"^40 processes need about 20.0 GiB \(512 MiB"):
        launch.check_capacity(40, 1, cores=64, memory=10 * 2**30)
    launch.check_capacity(2, 1, cores=2, memory=4 * 2**30)  # accepted
    launch.check_capacity(3, 2, cores=2, memory=4 * 2**30)  # the launcher test's 3 x 2
    launch.check_capacity(2, 1, memory=2 * 2**30)  # this machine's cores (cpu_count is 2)
