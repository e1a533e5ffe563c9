"""Where a sweep's stages and a dataset build's episodes run: spawned processes here, or tasks on a Ray cluster.

Both executors run the same module-level stage functions and return :class:`concurrent.futures.Future`
objects, so that the caller keeps one loop for both (dependencies, progress lines, what a failed stage does).
Which executor ran a stage enters neither its key nor its files: the stages write the same bytes either way.

With Ray every stage is one task of one CPU. A task whose worker dies (killed, out of memory, its node lost) is
run again by Ray, up to :data:`STAGE_RETRIES` times; a task that raises (bad input: a ``GscError``) is not
retried, its error goes back to the caller. Before the first stage, :func:`open_pool` checks what would
otherwise fail hours later, each as a one-line :class:`~gsc_replay.errors.GscError`: Ray not installed, an
address that does not answer, workers that cannot import the package, directories the workers cannot see.

Local workers die with the process that started them (:func:`die_with_parent`: a SIGKILLed sweep leaves no
worker writing its stages), and are named in the lock file of the directory it writes
(:func:`gsc_replay.fsutil.note_workers`), which a later run does not take while one of them lives.

A base module: it imports nothing of the study or the recorders (both use it), and Ray only inside functions
(the optional ``cluster`` extra).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import importlib
import os
import secrets
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Protocol

from gsc_replay import numerics
from gsc_replay.errors import ConfigError, GscError
from gsc_replay.fsutil import note_workers

EXECUTORS = ("local", "ray")
"""``local``: spawned worker processes on this machine (no Ray needed); ``ray``: tasks on a Ray cluster."""
RAY_INSTALL = "pip install 'gsc-replay[cluster]'"
STAGE_RETRIES = 3
"""Times Ray runs a stage again whose worker died (not one that raised: that fails once)."""
CONNECT_TIMEOUT_S = 5.0
"""How long an ``--address`` HOST:PORT may take to accept a TCP connection before it counts as unreachable."""
PROBE_TIMEOUT_S = 120.0
"""How long the workers' check (one task per node) may take, worker start-up included."""
PROBE_FILE = ".gsc-replay-probe"


@dataclass(frozen=True)
class ExecutorConfig:
    """Which executor runs the stages; it changes where they run, never what they compute."""

    kind: str = "local"
    """``local`` or ``ray`` (:data:`EXECUTORS`)."""
    address: str | None = None
    """With ``ray``: the cluster to join, ``auto`` (the one started on this machine by ``ray start``) or the head's
    HOST:PORT; None: start a Ray instance on this machine with as many CPUs as the command's ``--jobs``."""

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"unknown executor {self.kind!r}; executors: {', '.join(EXECUTORS)}")
        if self.address is not None and self.kind != "ray":
            raise ConfigError("--address is the Ray cluster's address: give it with --executor ray")


class Pool(Protocol):
    """What the sweep and the build submit their stages to."""

    workers: int
    """How many stages can run at once (processes, or the cluster's CPUs)."""
    where: str
    """Where they run, for the log ("2 processes", "a Ray cluster of 64 CPUs")."""

    def submit(self, fn: Callable[..., Any], *args: Any, name: str = "") -> Future[Any]: ...

    def close(self) -> None:
        """Wait for what was submitted, then release the workers."""

    def abort(self) -> None:
        """Stop now (Ctrl-C, SIGTERM, an error): running stages are killed, queued ones cancelled. A stage is
        written atomically, so a killed one leaves nothing partial and the next run redoes it."""


@contextlib.contextmanager
def running(pool: Pool) -> Iterator[Pool]:
    """``pool`` closed when the block ends, aborted when it raises (Ctrl-C included)."""
    try:
        yield pool
    except BaseException:
        pool.abort()
        raise
    pool.close()


PR_SET_PDEATHSIG = 1
"""Linux ``prctl`` option: the signal a process gets when its parent ends (``<linux/prctl.h>``)."""
PARENT_POLL_S = 0.5
"""How often a worker checks that its parent still runs (where the kernel cannot tell it)."""


def die_with_parent(parent_pid: int) -> None:
    """A worker's initializer: end this process when ``parent_pid`` (the sweep or build that started it) ends.

    A SIGKILLed sweep runs no cleanup, and its workers would go on writing its stages beside a resumed sweep
    that took the freed lock. On Linux the kernel sends SIGKILL when the parent ends (``prctl(PR_SET_PDEATHSIG)``;
    the signal is tied to the thread that started the worker, and the pools here are started and used by the
    caller's thread, which outlives them); a parent that ended before that call is caught by comparing
    ``os.getppid()`` with ``parent_pid``, and a daemon thread keeps comparing them where ``prctl`` is not there.
    """
    with contextlib.suppress(OSError, AttributeError, TypeError):
        libc = ctypes.CDLL(None, use_errno=True)  # this process's own symbols, the C library's among them
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent ended before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="gsc-replay parent watch", daemon=True).start()


class WorkerPool(ProcessPoolExecutor):
    """A ``ProcessPoolExecutor`` of ``max_workers`` spawned processes (nothing inherited by fork: each worker
    imports what it needs) that die with this process (:func:`die_with_parent`) and are named in every lock file
    this process holds (:func:`gsc_replay.fsutil.note_workers`): a run started after this one was killed refuses
    the directory while one of them lives."""

    def __init__(self, max_workers: int) -> None:
        super().__init__(max_workers=max_workers, mp_context=get_context("spawn"), initializer=die_with_parent,
                         initargs=(os.getpid(),))

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut = super().submit(fn, *args, **kwargs)
        # the spawn context starts workers as stages are submitted; their pids are in the pool's private mapping
        note_workers(list(getattr(self, "_processes", None) or {}))
        return fut

    def worker_pids(self) -> list[int]:
        """The pids of the workers started so far."""
        return list(getattr(self, "_processes", None) or {})


class LocalPool:
    """``jobs`` spawned processes that die with this one (:class:`WorkerPool`)."""

    def __init__(self, jobs: int) -> None:
        self._ex = WorkerPool(jobs)
        self.workers = jobs
        self.where = f"{jobs} processes"

    def submit(self, fn: Callable[..., Any], *args: Any, name: str = "") -> Future[Any]:
        return self._ex.submit(fn, *args)

    def close(self) -> None:
        self._ex.shutdown()

    def abort(self) -> None:
        # The pool keeps its processes in a private mapping; terminating them is the only way to stop a
        # running stage (shutdown alone lets the queue run out).
        for proc in list(getattr(self._ex, "_processes", {}).values()):
            proc.terminate()
        self._ex.shutdown(wait=False, cancel_futures=True)


def run_in(cwd: str, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in directory ``cwd`` (the driver's), so that relative paths name the same files on a worker."""
    os.chdir(cwd)
    return fn(*args)


class RayPool:
    """Stages as Ray tasks of one CPU each (see the module docstring); made by :func:`open_pool`."""

    def __init__(self, ray: Any, owns: bool) -> None:
        self._ray = ray
        self._owns = owns
        self._refs: list[Any] = []
        self._cwd = os.getcwd()
        self._remote = ray.remote(num_cpus=1, max_retries=STAGE_RETRIES, retry_exceptions=False)(run_in)
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 0)))
        self.where = f"a Ray cluster of {self.workers} CPUs"

    def submit(self, fn: Callable[..., Any], *args: Any, name: str = "") -> Future[Any]:
        ref = self._remote.options(name=name or fn.__name__).remote(self._cwd, fn, *args)
        self._refs.append(ref)
        fut: Future[Any] = ref.future()
        return fut

    def close(self) -> None:
        if self._owns:
            self._ray.shutdown()

    def abort(self) -> None:
        for ref in self._refs:  # queued ones are dropped, running ones' workers killed (force)
            # finished already, or the cluster is gone: nothing to cancel
            with contextlib.suppress(Exception):
                self._ray.cancel(ref, force=True)
        self.close()


def error_text(exc: BaseException) -> str:
    """A stage's error in one line, ``Type: message``; a Ray task's error is unwrapped to the stage's own."""
    exc = unwrap(exc)
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def unwrap(exc: BaseException) -> BaseException:
    """The exception the stage itself raised (Ray wraps it in a ``RayTaskError`` whose ``cause`` it is)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc


def open_pool(executor: ExecutorConfig, jobs: int, out: Path | None = None, files: Sequence[Path] = (),
              modules: Sequence[str] = (), extra: str = "") -> Pool:
    """The pool the stages go to; with Ray, joined (or started) and checked before any stage is submitted.

    Args:
        jobs: local worker processes, or the CPUs of a Ray instance started here (no ``address``).
        out: the directory the stages write (the run directory, the dataset being built): a file written
            into it here must read back on every node.
        files: files the stages read (a dataset's manifest): each must have the same bytes on every node.
        modules: what the stages import (checked on every node).
        extra: the package's extras the stages need (for the install hint), e.g. ``sim``.

    Raises:
        GscError: Ray is not installed, the address does not answer, a node's workers cannot import
            ``modules`` or do not see ``out`` and ``files`` (one line each).
    """
    if executor.kind == "local":
        return LocalPool(jobs)
    try:
        import ray  # noqa: PLC0415 - the optional cluster extra
    except ModuleNotFoundError:
        raise GscError(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    owns = not ray.is_initialized()
    if owns:
        _init(ray, executor.address, jobs)
    try:
        _check_workers(ray, out, list(files), modules, extra)
        return RayPool(ray, owns)
    except BaseException:
        if owns:
            ray.shutdown()
        raise


def _init(ray: Any, address: str | None, jobs: int) -> None:
    where = f"the Ray cluster at {address}"
    if address is not None and address != "auto":
        host, _, port = address.removeprefix("ray://").rpartition(":")
        if not host or not port.isdigit():
            raise GscError(f"--address {address!r} is not HOST:PORT (the head node's GCS port, 6379 by default) "
                           "or auto")
        try:
            socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            raise GscError(f"cannot reach {where} ({exc.strerror or exc}); is `ray start --head` running "
                           "there?") from None
    # Every worker is started under the portable numerics' switches, as this process is (gsc_replay.numerics).
    runtime_env = {"env_vars": numerics.portable_env()} if numerics.mode() == "portable" else None
    try:
        if address is None:
            # "local": a new instance, never a cluster that happens to run on this machine (which no address would join)
            ray.init(address="local", num_cpus=jobs, include_dashboard=False, log_to_driver=True,
                     runtime_env=runtime_env)
        else:
            ray.init(address=address, log_to_driver=True, runtime_env=runtime_env)
    except Exception as exc:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, ValueError...: one line each
        what = "start a local Ray instance" if address is None else f"join {where}"
        raise GscError(f"cannot {what}: {' '.join(str(exc).split())[:300]}") from None


def _check_workers(ray: Any, out: Path | None, files: list[Path], modules: Sequence[str], extra: str) -> None:
    """One task per alive node: it imports ``modules`` and reads ``out``'s probe file and ``files`` from the
    driver's directory."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy  # noqa: PLC0415 - optional

    token = secrets.token_hex(8)
    probe = None if out is None else out / PROBE_FILE
    if probe is not None:  # a fresh file in the directory the stages write must read back on every node
        probe.write_text(token)
    expect = [(str(f), hashlib.sha256(f.read_bytes()).hexdigest()) for f in ([probe] if probe else []) + files]
    check = _probe_function()
    nodes = [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU")]
    if not nodes:
        raise GscError("the Ray cluster has no alive node with CPUs")
    remote = ray.remote(num_cpus=0, max_retries=0)(check)
    try:
        refs = [remote.options(name="gsc-replay check", scheduling_strategy=NodeAffinitySchedulingStrategy(
            node_id=n["NodeID"], soft=False)).remote(os.getcwd(), list(modules), expect) for n in nodes]
        try:
            answers = ray.get(refs, timeout=PROBE_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            raise GscError(f"the Ray workers did not answer a check within {PROBE_TIMEOUT_S:.0f} s") from None
    finally:
        if probe is not None:
            probe.unlink(missing_ok=True)
    install = f"pip install 'gsc-replay[{extra}]'" if extra else "pip install gsc-replay"
    for node, problem in zip(nodes, answers, strict=True):
        if problem is None:
            continue
        kind, detail = problem
        host = node.get("NodeManagerAddress", node["NodeID"][:8])
        if kind == "import":
            raise GscError(f"the Ray workers on {host} cannot import the package ({detail}): install it on every "
                           f"node ({install}, the same version as here)")
        if kind == "numerics":
            raise GscError(f"the Ray workers on {host} do not compute with portable numerics ({detail}), so their "
                           "results would hold only on their CPU: start that node's `ray start` from a shell with "
                           "the environment `gsc-replay numerics` prints")
        raise GscError(f"the Ray workers on {host} do not see {detail} as this machine does: put the run directory "
                       "and the dataset on a filesystem every node mounts at the same path")


def _probe_function() -> Callable[..., Any]:
    """The check each node runs. Defined inside a function so that it is shipped by value: it must run (and say
    what is missing) on a worker that cannot import gsc_replay (the standard modules it names are imported
    there by name)."""

    def check(cwd: str, modules: list[str], expect: list[tuple[str, str]]) -> tuple[str, str] | None:
        if not os.path.isdir(cwd):
            return "dir", f"the working directory {cwd}"
        os.chdir(cwd)
        for m in modules:
            try:
                importlib.import_module(m)
            except Exception as exc:  # noqa: BLE001 - any import failure is the answer
                return "import", f"{m}: {type(exc).__name__}: {exc}"
        try:
            portable = importlib.import_module("gsc_replay.numerics")
        except Exception:  # noqa: BLE001 - a worker without the package was answered above when it needs it
            portable = None
        if portable is not None and portable.mode() == "portable":
            state = portable.status()
            if not state.portable:
                return "numerics", "; ".join(state.problems)
        for path, digest in expect:
            try:
                with open(path, "rb") as f:
                    if hashlib.sha256(f.read()).hexdigest() == digest:
                        continue
            except OSError:
                pass
            return "dir", os.path.dirname(path) or "."
        return None

    return check
