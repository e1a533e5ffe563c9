"""Atomic file output: write under a temporary name in the target directory, then rename.

A reader never sees a half-written file under the final name, and an
interrupted write leaves nothing behind (a killed one leaves ``.NAME.*.tmp``,
which the next write of that name, or :func:`remove_stale_temporaries` over a
directory, removes). Also the checks every command makes before it works: logs
are regular files, outputs are writable and never an input, and one writer per
directory (:func:`lock_dir`).

An output is a regular file or a new name. Because it is renamed into place, an
output that is a symlink, a FIFO, a device or a socket would be replaced by a
regular file (``--json /dev/null --force`` as root would replace /dev/null), so
:func:`check_output_target` refuses each of them, ``--force`` or not: there is no
writing through a link or into a device (write to a file and copy it). A
directory an output goes under, given on the command line, may be a symlink;
one a run directory holds (``stages/``) may not (:func:`ensure_subdir`), and a
path read from a stored file must stay inside its directory (:func:`inside`).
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
from collections.abc import Callable, Iterator, Sequence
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


def file_kind(mode: int) -> str:
    """What a file that is not a regular file is, for a message ("a FIFO", "a device", ...)."""
    if stat.S_ISLNK(mode):
        return "a symlink"
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "a special file"


def check_output_target(path: str | os.PathLike) -> None:
    """Refuse an output path that exists as anything but a regular file: a symlink, a FIFO, a device, a socket
    or a directory (``os.lstat``: a link is not followed). Outputs are renamed into place, so each of these would
    be replaced by a regular file; ``--force`` replaces regular files only.

    Raises:
        OutputWriteError: one line naming the path, what it is and what to give instead.
    """
    try:
        mode = os.lstat(path).st_mode
    except OSError:
        return  # missing (the usual case), or unreadable: the write itself reports it
    if stat.S_ISREG(mode):
        return
    what = file_kind(mode)
    if stat.S_ISLNK(mode):
        with contextlib.suppress(OSError):
            what += f" (to {os.readlink(os.fspath(path))})"
    raise OutputWriteError(f"cannot write {path}: it is {what}, and an output replaces what it names; give the "
                           "path of a regular file or a new one")


def _stale_temporaries_of(path: Path, max_age_s: float) -> list[Path]:
    """The ``.NAME.XXXXXXXX.tmp`` files of ``path``'s name beside it, at least ``max_age_s`` old."""
    prefix, out = f".{path.name}.", []
    now = time.time()
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return []
    for e in entries:
        n = e.name
        if not (n.startswith(prefix) and n.endswith(".tmp") and len(n) == len(prefix) + 12
                and _TMP_RE.match(n)):
            continue
        try:
            if e.is_file(follow_symlinks=False) and now - e.stat(follow_symlinks=False).st_mtime >= max_age_s:
                out.append(Path(e.path))
        except OSError:
            continue
    return out


def remove_stale_temporaries_of(path: str | os.PathLike, max_age_s: float = STALE_TMP_S) -> list[Path]:
    """Remove the temporary files a killed writer of ``path`` left beside it (``.NAME.XXXXXXXX.tmp``, at least
    ``max_age_s`` old: a live writer writes or renames sooner). :func:`atomic_write` calls it on every write, so
    an output written outside a locked directory (``--mcap-out``, ``--json``) loses its left-overs on the next run.

    Returns:
        The files removed.
    """
    removed = []
    for p in _stale_temporaries_of(Path(path), max_age_s):
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def _write_temporary(path: Path, write: Callable, binary: bool) -> str:
    """``write(f)`` into a new temporary file beside ``path``, flushed and fsync'ed; its name.

    Raises:
        OutputWriteError: the temporary file cannot be made or written (it is removed).
    """
    check_output_target(path)
    remove_stale_temporaries_of(path)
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
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):  # a full disk, an I/O error: one line, and nothing under the final name
            raise OutputWriteError(f"cannot write {path}: {_reason(exc)}; nothing was written under that name") \
                from None
        raise
    return tmp


def _rename_into_place(tmp: str, path: Path) -> None:
    try:
        check_output_target(path)  # made a link or a device while the file was written
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise OutputWriteError(f"cannot write {path}: {_reason(exc)}; nothing was written under that name") \
                from None
        raise


def atomic_write(path: str | os.PathLike, write: Callable, binary: bool = True) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it and rename it to ``path``.

    Stale temporaries of ``path``'s name are removed first (:func:`remove_stale_temporaries_of`).

    Raises:
        OutputWriteError: ``path`` is a symlink, FIFO, device, socket or directory (:func:`check_output_target`),
            or it cannot be written (nothing is left under its name).
    """
    path = Path(path)
    _rename_into_place(_write_temporary(path, write, binary), path)
    return path


def atomic_write_all(files: Sequence[tuple[str | os.PathLike, Callable, bool]]) -> list[Path]:
    """Write several files as one: every ``(path, write, binary)`` into its temporary file first, then all renamed
    into place in the order given (the last one last: a report's ``index.html``). When any write fails (a full
    disk), every temporary file is removed and nothing is renamed, so the old files all stay.

    Returns:
        The paths written.

    Raises:
        OutputWriteError: as :func:`atomic_write`, for the first file that fails.
    """
    done: list[tuple[str, Path]] = []
    try:
        for path, write, binary in files:
            p = Path(path)
            done.append((_write_temporary(p, write, binary), p))
    except BaseException:
        for tmp, _ in done:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise
    for k, (tmp, p) in enumerate(done):
        try:
            _rename_into_place(tmp, p)
        except BaseException:
            for rest, _ in done[k + 1:]:
                with contextlib.suppress(OSError):
                    os.unlink(rest)
            raise
    return [p for _, p in done]


def ensure_subdir(parent: str | os.PathLike, name: str) -> Path:
    """``parent/name`` as a directory inside ``parent`` (made if missing): a symlink there (``stages/`` linked
    elsewhere) is refused, so that a run never writes outside its directory.

    Raises:
        OutputWriteError: ``parent/name`` is a symlink or not a directory, or cannot be made.
    """
    d = Path(parent) / name
    try:
        mode = os.lstat(d).st_mode
    except FileNotFoundError:
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputWriteError(f"cannot create the directory {d}: {_reason(exc)}") from None
        mode = os.lstat(d).st_mode
    except OSError as exc:
        raise OutputWriteError(f"cannot write {d}: {_reason(exc)}") from None
    if stat.S_ISLNK(mode):
        target = ""
        with contextlib.suppress(OSError):
            target = f" (to {os.readlink(d)})"
        raise OutputWriteError(f"{d} is a symlink{target}; a run's {name}/ must be a directory inside {parent}, so "
                               "that nothing is written outside it: remove the link (or move what it points to "
                               "there)")
    if not stat.S_ISDIR(mode):
        raise OutputWriteError(f"cannot write {d}: it is {file_kind(mode)}, not a directory")
    return d


def inside(root: str | os.PathLike, rel: str, what: str) -> Path:
    """``root/rel`` for a relative path read from a stored file, refused unless it resolves inside ``root`` (no
    ``..`` out, no absolute path, no symlink out).

    Raises:
        GscError: one line naming the stored value and the directory.
    """
    base = Path(root).resolve()
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        raise GscError(f"{what} {rel!r} is not a path inside {root}")
    path = (base / rel).resolve()
    if base != path and base not in path.parents:
        raise GscError(f"{what} {rel!r} lies outside {root}; a stored file names its paths relative to its run "
                       "directory")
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


_HELD: dict[int, tuple[str, set[str]]] = {}
"""The lock files this process holds: descriptor -> (the command, the worker processes it named, ``pid:start``)."""


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command name (state first), or None (no such process, no /proc)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return None
    return text.rpartition(")")[2].split()


def process_id(pid: int) -> str:
    """``PID:START``: the pid and the process's start time (``/proc``), which tell it from a later process that
    gets the same pid; ``PID:`` where there is no ``/proc``."""
    fields = _proc_stat(pid)
    return f"{pid}:{fields[19] if fields and len(fields) > 19 else ''}"


def _alive(ident: str) -> bool:
    """Whether the process ``PID:START`` (:func:`process_id`) still runs (a zombie does not)."""
    pid_text, _, start = ident.partition(":")
    try:
        pid = int(pid_text)
        os.kill(pid, 0)
    except (ValueError, ProcessLookupError, OverflowError):
        return False
    except PermissionError:
        pass  # another user's process: it exists
    fields = _proc_stat(pid)
    if fields is None:
        return not os.path.isdir("/proc")  # no /proc here: kill(pid, 0) is all there is
    if fields[0] in ("Z", "X"):
        return False
    return not start or (len(fields) > 19 and fields[19] == start)


def note_workers(pids: Sequence[int]) -> None:
    """Name worker processes in every lock file this process holds (their pids and start times), so that a run
    started after this one was killed refuses the directory while they live: they could still be writing it.

    :mod:`gsc_replay.executors`' workers die with their parent within moments; this covers the moments (and a
    system where they cannot be made to).
    """
    for fd, (what, workers) in _HELD.items():
        workers.update(process_id(p) for p in pids)
        text = f"pid {os.getpid()} ({what})\nworkers {' '.join(sorted(workers))}\n"
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, text.encode(), 0)


def _live_workers(text: str) -> list[str]:
    """The worker processes a lock file names (``workers PID:START ...``) that still run."""
    for line in text.splitlines():
        if line.startswith("workers "):
            return [w for w in line.split()[1:] if _alive(w)]
    return []


@contextlib.contextmanager
def lock_dir(directory: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``directory`` (made if missing) while writing it: ``fcntl.flock`` on its
    :data:`LOCK_NAME` file, which names the holder (and its worker processes, :func:`note_workers`). The lock goes
    with the process (a killed holder frees it); the workers a killed holder named keep the directory locked
    while any of them lives.

    Raises:
        LockedError: another process holds it, or the workers of a killed holder still run (the message names
            the pids and the command).
        OutputWriteError: the directory cannot be made or written.
    """
    d = ensure_dir(directory)
    lock = d / LOCK_NAME
    try:
        # O_NOFOLLOW: a lock file linked elsewhere would be truncated and written through the link
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o666)
    except OSError as exc:
        raise OutputWriteError(f"cannot write {lock}: {_reason(exc)}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise OutputWriteError(f"cannot lock {lock}: {_reason(exc)}") from None
            text = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            holder = (text.splitlines() or [""])[0].strip() or "another process"
            raise LockedError(f"{d} is being written by {holder}; wait for it to finish (or stop it) and run "
                              f"this {what} again") from None
        before = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        alive = _live_workers(before)
        if alive:
            holder = (before.splitlines() or [""])[0].strip()
            pids = " ".join(w.partition(":")[0] for w in alive)
            raise LockedError(f"{d} is still being written by worker processes {pids} of {holder}, which was "
                              f"stopped; wait for them to end (or stop them: kill {pids}) and run this {what} "
                              "again")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({what})\n".encode(), 0)
        _HELD[fd] = (what, set())
        yield d
    finally:
        _HELD.pop(fd, None)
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
        check_output_target(out)
        anc = o.parent
        while not anc.exists():
            anc = anc.parent
        if not anc.is_dir():
            raise OutputWriteError(f"cannot write {out}: {anc} is a file, not a directory")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise OutputWriteError(f"cannot write {out}: no write permission in {anc}")
        probe_writable(anc, out)
