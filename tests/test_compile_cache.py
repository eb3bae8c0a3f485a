"""jaxtrack.compile_cache: where the command lines' persistent compilation cache lives, how it
is turned off, that a directory that cannot be made costs one note and no crash, and that every
command line turns it on."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxtrack import compile_cache

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402
import train  # noqa: E402
from jaxtrack import export, tuning  # noqa: E402


@pytest.mark.parametrize(
    ("environ", "expected"),
    [
        ({"HOME": "/h"}, Path.home() / ".cache" / "jaxtrack" / "xla"),
        ({"XDG_CACHE_HOME": "/x"}, Path("/x/jaxtrack/xla")),
        ({"XDG_CACHE_HOME": "/x", compile_cache.ENV: "/mine"}, Path("/mine")),
        ({compile_cache.ENV: "  "}, Path.home() / ".cache" / "jaxtrack" / "xla"),
        ({compile_cache.ENV: "off"}, None),
        ({compile_cache.ENV: "OFF"}, None),
        ({compile_cache.ENV: "0"}, None),
        ({compile_cache.ENV: "false"}, None),
    ],
)
def test_the_setting_names_the_directory(environ, expected):
    assert compile_cache.cache_directory(environ) == expected


def enable_in_a_fresh_process(tmp_path: Path, value: str) -> subprocess.CompletedProcess:
    """``compile_cache.enable()`` in a new interpreter with ``JAXTRACK_COMPILE_CACHE=value``
    and no cache setting of JAX's own; prints the returned directory and JAX's setting."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update({compile_cache.ENV: value, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)})
    code = (
        "import jax; from jaxtrack import compile_cache; d = compile_cache.enable(); "
        "print(d); print(jax.config.jax_compilation_cache_dir)"
    )
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )


def test_enable_points_jax_at_the_directory_or_nowhere(tmp_path):
    target = tmp_path / "deep" / "cache"
    on = enable_in_a_fresh_process(tmp_path, str(target))
    assert on.returncode == 0, on.stderr
    assert on.stdout.split() == [str(target)] * 2 and target.is_dir()
    off = enable_in_a_fresh_process(tmp_path, "off")
    assert off.returncode == 0, off.stderr
    assert off.stdout.split() == ["None", "None"]
    (tmp_path / "a-file").write_text("")
    blocked = enable_in_a_fresh_process(tmp_path, str(tmp_path / "a-file" / "cache"))
    assert blocked.returncode == 0, blocked.stderr
    assert blocked.stdout.split() == ["None", "None"]
    (note,) = blocked.stderr.strip().splitlines()
    assert note.startswith("note: no compilation cache") and compile_cache.ENV in note


def test_a_directory_set_for_jax_itself_wins(monkeypatch, tmp_path):
    import jax

    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "ours"))
    assert compile_cache.enable() == Path(jax.config.jax_compilation_cache_dir)
    assert not (tmp_path / "ours").exists()


class Stop(ValueError):
    pass


@pytest.mark.parametrize(
    ("main", "argv"),
    [
        (train.main, ["--out", "{tmp}/run"]),
        (evaluate.main, ["--robots", "2", "--duration", "1"]),
        (tuning.main, ["search"]),
        (tuning.main, ["check"]),
        (export.main, ["models/lqr-rl-seed0", "{tmp}/out"]),
    ],
)
def test_every_command_line_turns_the_cache_on_before_it_works(
    main, argv, monkeypatch, tmp_path, capsys
):
    """Each program calls ``compile_cache.enable`` after its arguments are read and before it
    compiles anything: here the call stops it (as a bad-input error would), with nothing done."""
    calls = []

    def stop(*args, **kwargs):
        calls.append(args)
        raise Stop("stopped at the cache")

    monkeypatch.setattr(compile_cache, "enable", stop)
    monkeypatch.chdir(ROOT)
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    assert calls == [()]
    assert "stopped at the cache" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
