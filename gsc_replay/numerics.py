"""Portable numerics: the same floats, and so the same bytes, on any x86-64 CPU.

numpy, OpenBLAS, torch (its ATen kernels and MKL) and glibc's libm (which PyBullet's and Pinocchio's
trigonometry goes through) each pick SIMD code for the CPU they run on, at run time, and those picks round
differently (FMA or not, 4 or 8 lanes in a reduction). A recording made on one CPU then differs from the
manifest made on another from its first slots on. Each library has a documented switch that fixes its pick;
this module sets every one of them to code that every x86-64 CPU numpy supports runs:

========================  ==========================================  ========================================
switch                    value                                        effect
========================  ==========================================  ========================================
NPY_DISABLE_CPU_FEATURES  numpy's dispatch targets above its baseline  numpy's loops run their baseline build
OPENBLAS_CORETYPE         ``Nehalem``                                  one OpenBLAS kernel set (SSE4.2)
ATEN_CPU_CAPABILITY       ``default``                                  torch's kernels without AVX
MKL_CBWR                  ``COMPATIBLE``                               MKL's conditional numerical reproducibility
GLIBC_TUNABLES            ``glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX``   libm's sin, cos, exp, ... without FMA
========================  ==========================================  ========================================

numpy, OpenBLAS and torch read their switch when they are loaded, and glibc only when a process starts. So:

* ``import gsc_replay`` sets the switches in ``os.environ`` (for numpy and torch when this import comes first,
  and for every process started from here: spawned workers, a local Ray instance);
* the ``gsc-replay`` command (and the test suite) starts itself again under them when it was not started so
  (:func:`reexec_if_needed`), so that it is portable whatever imported what first;
* :func:`status` tells whether this process runs under them, from what the libraries report.

``GSC_REPLAY_NUMERICS=native`` keeps each library's own pick: faster on some CPUs, and the bytes of a
recording, a training or a sweep then hold only on CPUs of the same kind. Why these values and what they cost:
docs/decisions/0001-portable-numerics.md. This module imports neither numpy nor torch at import time.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import shlex
import sys
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path

MODE_VAR = "GSC_REPLAY_NUMERICS"
"""``portable`` (the default) or ``native``."""

_REEXEC_MARK = "GSC_REPLAY_NUMERICS_REEXEC"
"""Set in a process started again by :func:`reexec_if_needed`, so that it never starts itself a second time."""

OPENBLAS_CORE = "Nehalem"
"""The OpenBLAS kernel set every process uses: SSE4.2, which numpy's own baseline (x86-64-v2) already needs."""

LIBM_MASK = "-AVX2,-FMA,-FMA4,-AVX"
"""CPU features glibc may not choose libm variants for (its FMA variants of sin, cos, exp, log, pow, atan
round differently from the SSE2 ones)."""


def _numpy_dispatch_targets() -> str:
    """numpy's run-time dispatch targets above its baseline (without importing numpy)."""
    try:
        major, minor = (int(x) for x in version("numpy").split(".")[:2])
    except Exception:  # noqa: BLE001 - no numpy metadata: the current names
        major, minor = 2, 4
    if (major, minor) >= (2, 4):  # the x86-64 microarchitecture levels over the X86_V2 baseline
        return "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
    return ("SSSE3 SSE41 POPCNT SSE42 AVX F16C FMA3 AVX2 AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX "
            "AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR")


def _merge_tunables(current: str | None) -> str:
    """``GLIBC_TUNABLES`` with :data:`LIBM_MASK` in its ``glibc.cpu.hwcaps`` (other tunables kept)."""
    parts = [p for p in (current or "").split(":") if p]
    out, found = [], False
    for p in parts:
        name, _, value = p.partition("=")
        if name == "glibc.cpu.hwcaps":
            have = [v for v in value.split(",") if v]
            value = ",".join(have + [m for m in LIBM_MASK.split(",") if m not in have])
            found = True
        out.append(f"{name}={value}")
    if not found:
        out.append(f"glibc.cpu.hwcaps={LIBM_MASK}")
    return ":".join(out)


def portable_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """The switches' values for a process started with environment ``base`` (default: this process's)."""
    base = dict(os.environ) if base is None else base
    return {
        "NPY_DISABLE_CPU_FEATURES": _numpy_dispatch_targets(),
        "OPENBLAS_CORETYPE": OPENBLAS_CORE,
        "ATEN_CPU_CAPABILITY": "default",
        "MKL_CBWR": "COMPATIBLE",
        "GLIBC_TUNABLES": _merge_tunables(base.get("GLIBC_TUNABLES")),
    }


def mode() -> str:
    """``portable`` or ``native``, from :data:`MODE_VAR`."""
    return "native" if os.environ.get(MODE_VAR, "portable").strip().lower() == "native" else "portable"


def apply() -> None:
    """Set the switches in ``os.environ`` (nothing in native mode). Called by ``import gsc_replay``."""
    if mode() == "native":
        return
    os.environ.update(portable_env())


def _initial_environ() -> dict[str, str] | None:
    """The environment this process was started with (Linux), or None where it cannot be read."""
    try:
        raw = Path("/proc/self/environ").read_bytes()
    except OSError:
        return None
    env: dict[str, str] = {}
    for item in raw.split(b"\0"):
        k, sep, v = item.partition(b"=")
        if sep:
            env[k.decode(errors="replace")] = v.decode(errors="replace")
    return env


def started_portable() -> bool:
    """Whether this process was started with every switch set (so that even glibc uses them)."""
    env = _initial_environ()
    if env is None:  # not Linux: glibc's switch does not apply; numpy's and torch's were set by apply()
        return True
    want = portable_env(env)
    return all(env.get(k) == v for k, v in want.items())


def needs_reexec() -> bool:
    """Whether :func:`reexec_if_needed` would start this process again."""
    return not (mode() == "native" or os.environ.get(_REEXEC_MARK) or started_portable()
                or not getattr(sys, "orig_argv", None))


def reexec_if_needed() -> None:
    """Start this process again, with the same command line, under the switches, unless it already runs
    under them (or in native mode, or where it cannot: no ``/proc``, or once already)."""
    if not needs_reexec():
        return
    argv = list(getattr(sys, "orig_argv", []) or [])
    if not argv:
        return
    env = dict(os.environ)
    env.update(portable_env(_initial_environ() or env))
    env[_REEXEC_MARK] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *argv[1:]], env)
    except OSError:  # cannot start again (no permission, no executable): carry on, status() says so
        return


@dataclass(frozen=True)
class NumericsStatus:
    """Whether this process computes with the portable switches, library by library."""

    mode: str
    """``portable`` or ``native``."""
    problems: tuple[str, ...] = field(default=())
    """What is not as the portable switches ask (empty: portable)."""

    @property
    def portable(self) -> bool:
        return self.mode == "portable" and not self.problems

    def describe(self) -> str:
        if self.mode == "native":
            return f"native numerics ({MODE_VAR}=native): each library's own CPU dispatch"
        if not self.problems:
            return "portable numerics"
        return "not portable numerics: " + "; ".join(self.problems)


def _openblas_core() -> str | None:
    """The kernel set numpy's OpenBLAS runs, or None when it cannot be asked."""
    import numpy as np  # noqa: PLC0415 - loaded only after apply() has set its switch

    libs = Path(np.__file__).parent.with_name("numpy.libs")
    for path in sorted(libs.glob("*openblas*.so*")) if libs.is_dir() else []:
        try:
            lib = ctypes.CDLL(str(path))
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return None


def status() -> NumericsStatus:
    """What this process's numpy, OpenBLAS, torch (if loaded) and glibc report against the portable switches."""
    if mode() == "native":
        return NumericsStatus("native")
    problems: list[str] = []
    if not started_portable():
        problems.append("the process was not started with GLIBC_TUNABLES and the other switches set (start it "
                        "through the gsc-replay command, or import gsc_replay before numpy in a fresh process "
                        "started with the environment of `gsc-replay numerics` prints)")
    try:
        umath = importlib.import_module("numpy._core._multiarray_umath")
    except ImportError:
        pass
    else:
        on = [f for f in umath.__cpu_dispatch__ if umath.__cpu_features__.get(f)]
        if on:
            problems.append(f"numpy dispatches to {' '.join(on)} (numpy was loaded before gsc_replay set "
                            "NPY_DISABLE_CPU_FEATURES)")
    core = _openblas_core()
    if core is not None and core != OPENBLAS_CORE:
        problems.append(f"OpenBLAS runs its {core} kernels, not {OPENBLAS_CORE}")
    torch = sys.modules.get("torch")
    if torch is not None:
        cap = str(torch.backends.cpu.get_cpu_capability())
        if cap.upper() != "DEFAULT":
            problems.append(f"torch runs its {cap} kernels (torch was loaded before gsc_replay set "
                            "ATEN_CPU_CAPABILITY)")
    return NumericsStatus("portable", tuple(problems))



def shell_lines() -> list[str]:
    """Shell lines that start processes under the switches (a Ray node's ``ray start``, a notebook server, a
    script that imports numpy before gsc_replay)."""
    return [f"export {k}={shlex.quote(v)}" for k, v in portable_env(_initial_environ() or dict(os.environ)).items()]
