"""Start N local processes of one program as a multi-process run, for trying it on one machine.

    python -m jaxtrack.launch --processes 2 -- evaluate.py --robots 1024 --json out.json
    python -m jaxtrack.launch --processes 2 --devices-per-process 2 --port 12345 -- evaluate.py

Every process gets the settings of :mod:`jaxtrack.distributed` in its environment
(coordinator 127.0.0.1:PORT, a free port unless ``--port``; the process count, its id, the
timeout and its CPU device count). Process 0's output is streamed as it is (its standard
error line by line); the others' standard output is dropped (they print nothing of their
own) and their standard error is shown with a ``[process i]`` prefix. The launcher waits
for all of them, stops the rest when one fails or on Ctrl-C, and exits with the failed
process's code (the lowest id's if several failed at once; 130 on Ctrl-C; 0 if none
failed). More processes than the machine holds (:func:`check_capacity`: cores and memory)
are refused before any starts.
docs/EVALUATION.md, "Several processes". argparse rather than tyro: everything after
``--`` goes to the program unparsed.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from jaxtrack.distributed import DEFAULT_TIMEOUT, ENVIRONMENT

#: Seconds a process gets to end after SIGTERM before it is killed.
TERMINATE_GRACE = 5.0


#: XLA CPU devices (threads that each want a core) the processes may have together, per
#: core: up to 4 per core the processes still make progress when tried on one machine
#: (the tests start 3 processes of 2 devices on 2 cores); beyond, they only contend.
DEVICES_PER_CORE = 4
#: Memory one JAX process needs, bytes: a tiny ``evaluate.py`` (2 robots, 1 s, smc)
#: peaked at 506 MiB resident on this project's machine (``/usr/bin/time -v``).
PROCESS_MEMORY = 512 * 2**20


class LaunchError(ValueError):
    """Launcher input that does not fit."""


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def environments(processes: int, devices: int, port: int, timeout: int) -> list[dict[str, str]]:
    """The environment of each process: this one's plus the run's settings."""
    shared = {
        ENVIRONMENT["coordinator"]: f"127.0.0.1:{port}",
        ENVIRONMENT["processes"]: str(processes),
        ENVIRONMENT["init_timeout"]: str(timeout),
        ENVIRONMENT["local_devices"]: str(devices),
    }
    return [{**os.environ, **shared, ENVIRONMENT["process_id"]: str(i)} for i in range(processes)]


def available_memory() -> int | None:
    """Bytes of memory available for new processes (``MemAvailable`` of /proc/meminfo,
    else free pages from ``os.sysconf``), or ``None`` where neither says."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def check_capacity(
    processes: int, devices: int, cores: int | None = None, memory: int | None = None
) -> None:
    """Refuse (``LaunchError``, one sentence) more processes than this machine holds:
    ``processes x devices`` at most :data:`DEVICES_PER_CORE` per core, and
    :data:`PROCESS_MEMORY` for each within the available memory. ``cores`` and ``memory``
    default to this machine's (``os.cpu_count()``, :func:`available_memory`)."""
    cores = (os.cpu_count() or 1) if cores is None else cores
    most = DEVICES_PER_CORE * cores
    if processes * devices > most:
        raise LaunchError(
            f"--processes {processes} x --devices-per-process {devices} = "
            f"{processes * devices} CPU devices is more than this machine's {cores} cores "
            f"hold (at most {DEVICES_PER_CORE} per core, {most} in all); start fewer."
        )
    memory = available_memory() if memory is None else memory
    if memory is not None and processes * PROCESS_MEMORY > memory:
        fit = memory // PROCESS_MEMORY
        raise LaunchError(
            f"{processes} processes need about {processes * PROCESS_MEMORY / 2**30:.1f} GiB "
            f"({PROCESS_MEMORY // 2**20} MiB each) but only {memory / 2**30:.1f} GiB of "
            f"memory is available; start at most {fit}."
        )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m jaxtrack.launch", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--processes", type=int, required=True, help="processes to start, >= 1")
    parser.add_argument(
        "--devices-per-process", type=int, default=1, help="CPU devices of each (default 1)"
    )
    parser.add_argument("--port", type=int, default=None, help="coordinator port (default: free)")
    parser.add_argument(
        "--timeout",
        type=int,
        default=DEFAULT_TIMEOUT,
        help=f"seconds for all processes to join (default {DEFAULT_TIMEOUT})",
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- SCRIPT.py [ARGS...]")
    return parser


def parse(argv: Sequence[str]) -> argparse.Namespace:
    """The launcher's options, checked; LaunchError with one sentence if one does not fit."""
    args = _parser().parse_args(list(argv))
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if args.processes < 1:
        raise LaunchError(f"--processes must be at least 1, got {args.processes}.")
    if args.devices_per_process < 1:
        raise LaunchError(
            f"--devices-per-process must be at least 1, got {args.devices_per_process}."
        )
    check_capacity(args.processes, args.devices_per_process)
    if args.port is not None and not 1 <= args.port <= 65535:
        raise LaunchError(f"--port must be from 1 to 65535, got {args.port}.")
    if args.timeout < 1:
        raise LaunchError(f"--timeout must be at least 1 second, got {args.timeout}.")
    if not command:
        raise LaunchError(
            "no script given; name it after --, e.g. python -m jaxtrack.launch --processes 2 "
            "-- evaluate.py --robots 64."
        )
    if not Path(command[0]).is_file():
        raise LaunchError(f"script {command[0]} not found.")
    args.command = command
    return args


def _relay(stream: IO[bytes], prefix: str) -> None:
    """Copy a process's standard error line by line, prefixed, to ours."""
    for line in iter(stream.readline, b""):
        sys.stderr.write(prefix + line.decode(errors="replace"))
        sys.stderr.flush()
    stream.close()


def _stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM every process still running, then SIGKILL those that outlive the grace."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + TERMINATE_GRACE
    for proc in procs:
        try:
            proc.wait(max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def launch(
    command: Sequence[str],
    processes: int,
    devices: int = 1,
    port: int | None = None,
    timeout: int = DEFAULT_TIMEOUT,
) -> int:
    """Run ``python command...`` as ``processes`` processes of one run; the exit code of
    the process that failed (module docstring), else 0."""
    envs = environments(processes, devices, free_port() if port is None else port, timeout)
    procs: list[subprocess.Popen] = []
    relays: list[threading.Thread] = []
    try:
        for i, env in enumerate(envs):
            proc = subprocess.Popen(
                [sys.executable, *command],
                env=env,
                stdout=subprocess.DEVNULL if i else None,
                stderr=subprocess.PIPE,
            )
            procs.append(proc)
            # every stderr goes through us line by line, so that lines never interleave
            prefix = f"[process {i}] " if i else ""
            assert proc.stderr is not None
            relay = threading.Thread(target=_relay, args=(proc.stderr, prefix), daemon=True)
            relay.start()
            relays.append(relay)
        while True:
            codes = [proc.poll() for proc in procs]
            failed = [code for code in codes if code not in (None, 0)]
            if failed:
                _stop(procs)
                return failed[0]
            if all(code == 0 for code in codes):
                return 0
            time.sleep(0.05)
    except KeyboardInterrupt:
        _stop(procs)
        return 130
    finally:
        for relay in relays:
            relay.join(timeout=TERMINATE_GRACE)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = parse(sys.argv[1:] if argv is None else argv)
    except LaunchError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return launch(args.command, args.processes, args.devices_per_process, args.port, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
