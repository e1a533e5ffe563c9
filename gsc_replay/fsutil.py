"""Atomic file output: write under a temporary name in the target directory, then rename.

A reader never sees a half-written file under the final name, and an
interrupted write leaves nothing behind (a killed one leaves ``.NAME.*.tmp``,
which :func:`remove_stale_temporaries` removes on the next run). Also the
checks every command makes before it works: logs are regular files, outputs
are writable and never an input, and one writer per directory (:func:`lock_dir`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import stat
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from gsc_replay.errors import GscError, LockedError, LogFormatError, OutputWriteError

LOCK_NAME = ".gsc-replay.lock"
"""The lock file a writing command holds in its output directory (its content: the holder's pid and command)."""
STALE_TMP_S = 60.0
"""A temporary file untouched this long is a left-over of a killed writer (a live one writes or renames sooner)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable, binary: bool = True) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it and rename it to ``path``."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputWriteError(f"cannot write {path}: {_reason(exc)}") from None
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):  # a full disk, an I/O error: one line, and nothing under the final name
            raise OutputWriteError(f"cannot write {path}: {_reason(exc)}; nothing was written under that name") \
                from None
        raise
    return path


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def probe_writable(directory: Path, out: str | os.PathLike) -> None:
    """Create and remove a file in ``directory`` (an existing one): the only check that holds for root, a
    read-only filesystem and /proc alike.

    Raises:
        OutputWriteError: one line naming ``out`` and the reason.
    """
    try:
        fd, probe = tempfile.mkstemp(prefix=".gsc-replay-probe.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise OutputWriteError(f"cannot write {out}: {_reason(exc)} in {directory}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def ensure_dir(directory: str | os.PathLike) -> Path:
    """``mkdir -p`` with a one-line error (under a regular file, /proc, a read-only filesystem), then a probe.

    Raises:
        OutputWriteError: the directory cannot be made or written.
    """
    d = Path(directory)
    anc = d
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise OutputWriteError(f"cannot write {d}: {anc} is a file, not a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputWriteError(f"cannot create the directory {d}: {_reason(exc)}") from None
    probe_writable(d, d)
    return d


_TMP_RE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")


def remove_stale_temporaries(directory: str | os.PathLike, max_age_s: float = STALE_TMP_S) -> list[Path]:
    """Remove the ``.NAME.XXXXXXXX.tmp`` files :func:`atomic_write` leaves when its process is killed (SIGKILL,
    a power cut), in ``directory`` and below, once they are ``max_age_s`` old. Call it with the directory's lock
    held, so that no live writer's temporary file is removed.

    Returns:
        The files removed.
    """
    removed = []
    now = time.time()
    for p in Path(directory).rglob(".*.tmp"):
        try:
            if _TMP_RE.match(p.name) and p.is_file() and now - p.stat().st_mtime >= max_age_s:
                p.unlink()
                removed.append(p)
        except OSError:
            continue
    return removed


@contextlib.contextmanager
def lock_dir(directory: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``directory`` (made if missing) while writing it: ``fcntl.flock`` on its
    :data:`LOCK_NAME` file, which names the holder. The lock goes with the process (a killed holder frees it).

    Raises:
        LockedError: another process holds it (the message names its pid and command).
        OutputWriteError: the directory cannot be made or written.
    """
    d = ensure_dir(directory)
    lock = d / LOCK_NAME
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise OutputWriteError(f"cannot write {lock}: {_reason(exc)}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise OutputWriteError(f"cannot lock {lock}: {_reason(exc)}") from None
            holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip() or "another process"
            raise LockedError(f"{d} is being written by {holder}; wait for it to finish (or stop it) and run "
                              f"this {what} again") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({what})\n".encode(), 0)
        yield d
    finally:
        os.close(fd)  # releases the lock; the file stays (removing it would race a second writer)


def require_log_path(path: str | os.PathLike) -> Path:
    """Refuse, without opening it, a log path that is neither a regular file nor a directory (a bag).

    A FIFO, a device or a socket would make a reader block or read forever; ``os.stat`` does not open it.

    Raises:
        LogFormatError: the path is a special file.
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return path  # a missing path is reported by the reader, which knows what it expected
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device or special file"
        raise LogFormatError(f"{path} is {kind}, not a log; give a regular .mcap, .bag or .db3 file or a bag directory")
    return path


def check_outputs(inputs: list[str | os.PathLike], outputs: list[str | os.PathLike | None]) -> None:
    """Before any work: refuse an output that is one of the inputs (or inside an input directory), two outputs
    to the same path, and an output whose directory cannot be created or written.

    Raises:
        GscError: one line naming the path and what would be valid.
    """
    ins = [Path(p).resolve() for p in inputs]
    seen: dict[Path, Path] = {}
    for out in outputs:
        if out is None:
            continue
        o = Path(out).resolve()
        for i in ins:
            if o == i or i in o.parents:
                raise GscError(f"output {out} would overwrite the input {i}; give another output path")
        if o in seen:
            raise GscError(f"two outputs go to {out}; give each output its own path")
        seen[o] = Path(out)
        anc = o.parent
        while not anc.exists():
            anc = anc.parent
        if not anc.is_dir():
            raise OutputWriteError(f"cannot write {out}: {anc} is a file, not a directory")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise OutputWriteError(f"cannot write {out}: no write permission in {anc}")
        probe_writable(anc, out)
