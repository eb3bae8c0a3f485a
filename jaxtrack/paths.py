"""File-system checks of the command lines' output directories and the one atomic write,
without JAX (this module imports only the standard library, so a CLI runs its checks before
its heavy imports)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def first_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (the file system root at the latest)."""
    path = Path(path)
    return next(p for p in (path, *path.absolute().parents) if p.exists())


def check_creatable(path: Path, what: str = "--out ", instead: str = "another --out") -> None:
    """Refuse (``ValueError``, one sentence naming the path) a directory that cannot be
    created or written: a file on the way, a directory without write permission, a
    read-only file system. Asks the system (``os.access``) and then tries, with a probe
    directory in the deepest existing directory that is removed again, so nothing is left
    behind. ``what`` and ``instead`` word the sentence for the caller's option."""
    existing = first_existing(path)
    if not existing.is_dir():
        raise ValueError(
            f"cannot create {what}{path}: {existing} is a file, not a directory; choose {instead}."
        )
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(
            f"cannot create {what}{path}: {existing} is not writable (permission or a "
            f"read-only file system); choose {instead}."
        )
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".jaxtrack-probe-", dir=existing))
    except OSError as error:
        reason = error.strerror or str(error)
        raise ValueError(
            f"cannot create {what}{path}: {existing} refuses new files ({reason}); choose "
            f"{instead}."
        ) from None


def check_new_directory(target: Path, overwrite: bool | None = None) -> None:
    """Refuse (one sentence) a model directory that is a file, is not empty or cannot be
    created (``python -m jaxtrack.export``'s OUT). With ``overwrite`` given (the NumPy
    format, which may replace its files), a non-empty directory is refused only when it is
    False, and the sentence names ``--overwrite``."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise ValueError(f"{target} is a file; choose a new directory for the model.")
    if target.is_dir() and any(target.iterdir()):
        if overwrite is None:
            raise ValueError(f"{target} is not empty; choose a new directory for the model.")
        if not overwrite:
            raise ValueError(f"{target} exists and is not empty; pass --overwrite to replace it.")
    check_creatable(target, what="", instead="another directory")


def new_file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file: 0o666 less the process's umask (read
    from /proc on Linux; elsewhere by setting it, strictly, and putting it back at once)."""
    try:
        with open("/proc/self/status") as status:
            line = next(x for x in status if x.startswith("Umask:"))
        umask = int(line.split()[1], 8)
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0o777)
        os.umask(umask)
    return 0o666 & ~umask


def write_atomic(path: Path, data: str | bytes, *, durable: bool = False) -> None:
    """Write ``data`` (text or bytes) to ``path`` via a temporary file in the same directory
    and a rename, so a crash never leaves half a file; the file gets the mode of any other
    new file (tempfile's own is 0600). ``durable`` also flushes it to the disk before the
    rename (a checkpoint's manifest)."""
    path = Path(path)
    mode = "wb" if isinstance(data, bytes) else "w"
    newline = None if mode == "wb" else ""
    with tempfile.NamedTemporaryFile(
        mode, dir=path.parent, delete=False, suffix=".tmp", newline=newline
    ) as f:
        f.write(data)
        os.fchmod(f.fileno(), new_file_mode())
        if durable:
            f.flush()
            os.fsync(f.fileno())
    os.replace(f.name, path)
