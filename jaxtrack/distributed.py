"""Joining a multi-process run through JAX's own runtime (``jax.distributed``).

docs/EVALUATION.md, "Several processes". Every process runs the same program; after
:func:`join` ``jax.devices()`` lists the devices of all processes, a ``Mesh`` over them
shards the robot axis, :func:`gather` brings a sharded result back to every process, and
only the main process (:func:`is_main_process`) prints and writes. Each setting comes from
a command-line option or else from an environment variable: JAX's own names where JAX
reads one (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_CPU_DEVICES``), ``JAXTRACK_*`` otherwise.
CPU collectives go through gloo, so two processes on one machine work without MPI.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

#: Environment variables, by field of :class:`DistributedConfig`.
ENVIRONMENT = {
    "coordinator": "JAX_COORDINATOR_ADDRESS",
    "processes": "JAXTRACK_NUM_PROCESSES",
    "process_id": "JAXTRACK_PROCESS_ID",
    "init_timeout": "JAXTRACK_INIT_TIMEOUT",
    "local_devices": "JAX_NUM_CPU_DEVICES",
}
#: Seconds to wait for every process to join when neither option nor variable says.
DEFAULT_TIMEOUT = 120
#: Extra seconds JAX's own deadline gets beyond ours, so that ours (one sentence, exit
#: code 2) always fires first: JAX's ends the process with a C++ fatal error.
_JAX_GRACE = 30
#: Exit code of a process that gave up joining (the CLIs' code for bad input).
EXIT_CODE = 2
#: Bytes of an error message that :func:`agree` sends from the main process.
_MESSAGE_BYTES = 1024


class DistributedError(ValueError):
    """A multi-process setting that does not fit, or a run that could not be joined."""


@dataclass(frozen=True)
class DistributedConfig:
    """How this process joins a run; ``None``: the environment variable in
    :data:`ENVIRONMENT`, else a single process."""

    coordinator: str | None = None
    """HOST:PORT of process 0, which every process connects to (JAX_COORDINATOR_ADDRESS)."""
    processes: int | None = None
    """Number of processes in the run, 1 or more (JAXTRACK_NUM_PROCESSES; default 1)."""
    process_id: int | None = None
    """This process's index, 0 to processes - 1 (JAXTRACK_PROCESS_ID; default 0)."""
    init_timeout: int | None = None
    """Seconds to wait for the coordinator and every process to join (JAXTRACK_INIT_TIMEOUT;
    default 120)."""
    local_devices: int | None = None
    """CPU devices of this process, for trials on one machine (JAX_NUM_CPU_DEVICES;
    default: JAX's, or evaluate.py's one per core)."""


def parse_address(address: str) -> tuple[str, int]:
    """``"host:port"`` (``"[::1]:port"`` for IPv6) -> ``(host, port)``, or DistributedError."""
    host, sep, port = address.strip().rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
        raise DistributedError(
            f"the coordinator address must look like HOST:PORT with a port from 1 to 65535, "
            f"got {address!r}."
        )
    return host, int(port)


def _integer(value: Any, flag: str) -> int | None:
    if value is None or isinstance(value, int):
        return value
    try:
        return int(value)
    except ValueError:
        raise DistributedError(f"{flag} must be an integer, got {value!r}.") from None


def resolve(
    config: DistributedConfig, environ: Mapping[str, str] | None = None
) -> DistributedConfig:
    """Every field of ``config`` filled (options first, then the environment, then the
    defaults) and checked; DistributedError with one sentence if one does not fit."""
    environ = os.environ if environ is None else environ
    values = {}
    for field, variable in ENVIRONMENT.items():
        given = getattr(config, field)
        flag = "--" + field.replace("_", "-")
        if given is None and environ.get(variable, "").strip():
            given, flag = environ[variable].strip(), variable
        values[field] = given if field == "coordinator" else _integer(given, flag)
    processes = 1 if values["processes"] is None else values["processes"]
    process_id = 0 if values["process_id"] is None else values["process_id"]
    timeout = DEFAULT_TIMEOUT if values["init_timeout"] is None else values["init_timeout"]
    if processes < 1:
        raise DistributedError(
            f"the number of processes (--processes, {ENVIRONMENT['processes']}) must be at "
            f"least 1, got {processes}."
        )
    if not 0 <= process_id < processes:
        raise DistributedError(
            f"the process id (--process-id, {ENVIRONMENT['process_id']}) must be from 0 to "
            f"{processes - 1} for {processes} processes, got {process_id}."
        )
    if timeout < 1:
        raise DistributedError(
            f"the initialisation timeout (--init-timeout, {ENVIRONMENT['init_timeout']}) "
            f"must be at least 1 second, got {timeout}."
        )
    if values["local_devices"] is not None and values["local_devices"] < 1:
        raise DistributedError(
            f"the local device count (--local-devices, {ENVIRONMENT['local_devices']}) must "
            f"be at least 1, got {values['local_devices']}."
        )
    if processes > 1 and not values["coordinator"]:
        raise DistributedError(
            f"a run of {processes} processes needs the coordinator's address (--coordinator "
            f"HOST:PORT or {ENVIRONMENT['coordinator']})."
        )
    if values["coordinator"]:
        parse_address(values["coordinator"])
    return replace(
        config,
        coordinator=values["coordinator"],
        processes=processes,
        process_id=process_id,
        init_timeout=timeout,
        local_devices=values["local_devices"],
    )


def _wait_for_coordinator(host: str, port: int, deadline: float, timeout: int) -> None:
    """Connect to the coordinator's port until it answers or ``deadline`` passes: JAX's
    own client ends the process with a C++ fatal error when it cannot connect."""
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(min(left, 1.0), 0.01)):
                return
        except OSError:
            if time.monotonic() + 0.2 >= deadline:
                raise DistributedError(
                    f"cannot reach the coordinator at {host}:{port} within {timeout} s; "
                    "start process 0 there or check --coordinator and --init-timeout."
                ) from None
            time.sleep(0.2)


def _check_port_free(port: int) -> None:
    """Process 0 binds the coordinator's port on every interface; fail clearly if it is
    taken (JAX would end the process)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("", port))
        except OSError:
            raise DistributedError(
                f"process 0 cannot serve as the coordinator: port {port} is already in use "
                "on this machine; choose another --coordinator port."
            ) from None


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """File descriptor 1 pointed at 2 for the block, for output of C++ libraries: only
    the results of process 0 belong on standard output."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _give_up(message: str) -> None:
    """The watchdog's end: JAX's wait for the other processes cannot be interrupted."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    os._exit(EXIT_CODE)


def join(config: DistributedConfig | None = None) -> DistributedConfig:
    """Resolve ``config`` (:func:`resolve`) and, for more than one process, join the run
    with ``jax.distributed.initialize`` and gloo CPU collectives. Call it before anything
    else uses JAX (creates a backend). A process that cannot join within the timeout
    prints one sentence and exits with code 2 instead of hanging or aborting. Returns the
    resolved config."""
    import jax

    config = resolve(config or DistributedConfig())
    try:
        if config.local_devices not in (None, jax.config.jax_num_cpu_devices):
            jax.config.update("jax_num_cpu_devices", config.local_devices)
        if config.processes == 1:
            return config
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except RuntimeError:  # the backend exists: too late to change devices or join
        raise DistributedError(
            "the multi-process settings must be applied before anything uses JAX; call "
            "jaxtrack.distributed.join first."
        ) from None
    assert config.coordinator and config.init_timeout and config.processes
    host, port = parse_address(config.coordinator)
    timeout = config.init_timeout
    deadline = time.monotonic() + timeout
    if config.process_id == 0:
        _check_port_free(port)
        message = (
            f"process 0 waited {timeout} s at {config.coordinator} for the other "
            f"{config.processes - 1} process(es) to join, and not all of them did."
        )
    else:
        _wait_for_coordinator(host, port, deadline, timeout)
        message = (
            f"process {config.process_id} reached the coordinator at {config.coordinator}, "
            f"but the run of {config.processes} processes did not start within {timeout} s."
        )
    watchdog = threading.Timer(max(deadline - time.monotonic(), 0.1), _give_up, (message,))
    watchdog.daemon = True
    watchdog.start()
    try:
        jax.distributed.initialize(
            coordinator_address=config.coordinator,
            num_processes=config.processes,
            process_id=config.process_id,
            cluster_detection_method="deactivate",
            initialization_timeout=timeout + _JAX_GRACE,
        )
        from jax.experimental import multihost_utils

        # gloo prints a line on fd 1 of each process when its first collective connects
        with _stdout_to_stderr():
            multihost_utils.sync_global_devices("jaxtrack.distributed.join")
    except RuntimeError as error:
        raise DistributedError(f"could not join the run: {error}".rstrip(".") + ".") from None
    finally:
        watchdog.cancel()
    return config


def is_main_process() -> bool:
    """Whether this is process 0, the one that prints, writes results, checkpoints and
    figures (always true in a single-process run)."""
    import jax

    return jax.process_index() == 0


def gather(tree: Any) -> Any:
    """Every leaf as a NumPy array of its global value, on every process: a jax.Array
    sharded over devices of several processes is all-gathered
    (``multihost_utils.process_allgather``), anything else is converted where it is.
    Every process must call it with the same tree (it is a collective)."""
    import jax
    from jax.experimental import multihost_utils

    def one(x: Any) -> np.ndarray:
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(one, tree)


def agree(check: Callable[[], None]) -> None:
    """Run ``check`` on the main process only (e.g. whether an output path may be
    written) and share its verdict: the main process re-raises its ValueError, the other
    processes raise a DistributedError with the same sentence, so that no process goes
    on alone into collectives the others never reach. In a single process it is
    ``check()``."""
    import jax

    if jax.process_count() == 1:
        check()
        return
    from jax.experimental import multihost_utils

    failure: ValueError | None = None
    if is_main_process():
        try:
            check()
        except ValueError as error:
            failure = error
    text = "" if failure is None else str(failure)
    buffer = np.zeros(_MESSAGE_BYTES, np.uint8)
    encoded = text.encode()[:_MESSAGE_BYTES]
    buffer[: len(encoded)] = np.frombuffer(encoded, np.uint8)
    shared = np.asarray(multihost_utils.broadcast_one_to_all(buffer))
    if failure is not None:
        raise failure
    if shared.any():
        message = bytes(shared).rstrip(b"\0").decode(errors="replace")
        raise DistributedError(f"process 0 stopped the run: {message}")


def single_process_only(program: str, missing: str) -> None:
    """DistributedError if the environment (e.g. :mod:`jaxtrack.launch`) asks ``program``
    to run as one of several processes, which it does not support; ``missing`` says what
    it lacks."""
    variable = ENVIRONMENT["processes"]
    processes = _integer(os.environ.get(variable, "").strip() or None, variable)
    if processes is not None and processes > 1:
        raise DistributedError(
            f"{program} runs in one process only, but {variable} asks for {processes}: "
            f"{missing}; unset {variable} (several devices of one process are supported)."
        )
