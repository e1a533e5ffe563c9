"""What a run records beside its results: package versions and the git revision of the code."""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from gsc_replay import __version__, numerics

PACKAGES = (
    "gsc-replay", "numpy", "pandas", "mcap", "mcap-ros2-support", "rosbags", "pin",
    "example-robot-data", "pybullet", "torch", "matplotlib", "click",
)


def package_versions() -> dict[str, str | None]:
    """Installed versions of the packages results depend on (None where not installed)."""
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


@functools.lru_cache(maxsize=1)
def git_revision() -> str | None:
    """``git describe``-style revision of the checkout this package runs from, ``+dirty`` if its code is modified
    (files under ``datasets/`` and ``reports/``, which runs write, aside)."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        # the code's state: the data the code writes into the checkout (datasets/, reports/) does not count
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!datasets",
                                ":!reports"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "")


def machine() -> dict[str, Any]:
    """The machine a run ran on: CPU model, logical cores, memory (GiB), OS and Python."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    with contextlib.suppress(ValueError, OSError, AttributeError):
        mem = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu or None, "cores": cores, "memory_gib": mem, "os": platform.platform(terse=True),
            "python": platform.python_version()}


def provenance(when: bool = False, command: str | None = None) -> dict[str, Any]:
    """What every writer records beside its results: ``gsc_replay`` version, ``git_revision``, ``packages`` and
    ``numerics`` (whether the process computed with portable numerics, :mod:`gsc_replay.numerics`).

    Args:
        when: also record ``when``, the UTC time of the call (ISO 8601, seconds), and the ``machine``.
        command: the command line that made the results, recorded as ``command``.
    """
    out: dict[str, Any] = {"gsc_replay": __version__, "git_revision": git_revision(), "packages": package_versions(),
                           "numerics": numerics.status().describe()}
    if when:
        out["when"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        out["machine"] = machine()
    if command is not None:
        out["command"] = command
    return out
