"""Atomic file output: write under a temporary name in the target directory, then rename.

A reader never sees a half-written file under the final name, and an
interrupted write leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

from gsc_replay.errors import GscError, LogFormatError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable, binary: bool = True) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it and rename it to ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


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
            raise GscError(f"cannot write {out}: {anc} is a file, not a directory")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise GscError(f"cannot write {out}: no write permission in {anc}")
