"""Portable numerics: a recording and a tiny sweep (training, tuning, evaluation) give the same bytes and the same
numbers whatever CPU dispatch the process would otherwise pick.

Another CPU is stood in for by restricting this one's: numpy limited to its baseline, torch's capability
``default``, OpenBLAS forced to its generic kernel and glibc's libm kept from its FMA and AVX variants, each by
the library's own documented switch, in a subprocess started the way a user starts the command (without the
switches this suite runs under). Without portable numerics the two differ from the first slots of a recording.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gsc_replay import numerics
from gsc_replay.logs.dataset import sha256_file
from gsc_replay.study.compare import differences
from tests.conftest import REPO

RESTRICTED = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
    "ATEN_CPU_CAPABILITY": "default",
    "OPENBLAS_CORETYPE": "Prescott",
    "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX512F,-AVX2,-FMA,-FMA4,-AVX,-BMI2,-SSE4_2",
}
"""A CPU of a lower SIMD level than this one, as each library's switch tells it."""

SWEEP = ["sweep", "--dataset", "datasets/bundled", "--tasks", "push_pull", "--constraints", "relaxed",
         "--episodes", "1", "--parallel", "1", "--train-seeds", "1", "--eval-seeds", "1", "--max-slots", "400",
         "--baselines", "periodic", "--jobs", "1"]


def fresh_env(**extra: str) -> dict[str, str]:
    """The environment of a shell that never ran gsc-replay (none of the switches), plus ``extra``."""
    env = {k: v for k, v in os.environ.items()
           if k not in numerics.portable_env() and not k.startswith("GSC_REPLAY_NUMERICS")}
    env.update(extra)
    return env


def run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "gsc_replay", *args], env=env, cwd=REPO, capture_output=True,
                       text=True, timeout=600, check=False)
    assert r.returncode in (0, 3), r.stderr
    return r


def test_merged_tunables_keep_other_settings() -> None:
    assert numerics._merge_tunables(None) == f"glibc.cpu.hwcaps={numerics.LIBM_MASK}"
    merged = numerics._merge_tunables("glibc.malloc.arena_max=2:glibc.cpu.hwcaps=-AVX512F,-FMA")
    name_values = dict(p.split("=", 1) for p in merged.split(":"))
    assert name_values["glibc.malloc.arena_max"] == "2"
    assert name_values["glibc.cpu.hwcaps"].split(",") == ["-AVX512F", "-FMA", "-AVX2", "-FMA4", "-AVX"]
    assert numerics._merge_tunables(merged) == merged  # idempotent: a started-again process sees its own value


def test_the_suite_runs_portable() -> None:
    """This process was started under the switches (the conftest starts pytest again when it was not)."""
    state = numerics.status()
    assert state.portable, state.describe()


def test_a_process_reports_what_it_runs() -> None:
    """Started without the switches and kept from starting itself again, a process says it is not portable."""
    code = ("import numpy, gsc_replay.numerics as n; s = n.status(); "
            "print(s.portable); print(s.describe())")
    r = subprocess.run([sys.executable, "-c", code], env=fresh_env(), capture_output=True, text=True, check=True)
    portable, describe = r.stdout.splitlines()
    assert portable == "False"
    assert "numpy dispatches to" in describe or "GLIBC_TUNABLES" in describe
    r = subprocess.run([sys.executable, "-c", code], env=fresh_env(GSC_REPLAY_NUMERICS="native"),
                       capture_output=True, text=True, check=True)
    assert r.stdout.splitlines() == ["False", "native numerics (GSC_REPLAY_NUMERICS=native): each library's own "
                                              "CPU dispatch"]


def test_recording_is_the_same_under_restricted_dispatch(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    out = {}
    for name, env in (("default", fresh_env()), ("restricted", fresh_env(**RESTRICTED))):
        path = tmp_path / f"{name}.mcap"
        run(["record", "--task", "pick_place", "--seed", "0", "--out", str(path), "--force"], env)
        out[name] = sha256_file(path)
    assert out["default"] == out["restricted"]
    manifest = json.loads((REPO / "datasets" / "default" / "manifest.json").read_text())
    assert out["default"] == next(e["sha256"] for e in manifest["episodes"] if e["file"] == "pick_place_seed0.mcap")


def test_tiny_sweep_is_the_same_under_restricted_dispatch(tmp_path: Path) -> None:
    """Training (the networks in torch and numpy), tuning and evaluation: the same results.json."""
    pytest.importorskip("torch")
    stores = {}
    for name, env in (("default", fresh_env()), ("restricted", fresh_env(**RESTRICTED))):
        run([*SWEEP, "--out", str(tmp_path / name), "--report-dir", str(tmp_path / f"{name}-report")], env)
        stores[name] = json.loads((tmp_path / name / "results.json").read_text())
    assert differences(stores["default"], stores["restricted"]) == []
    assert stores["default"]["provenance"]["numerics"] == "portable numerics"


def test_a_mismatch_says_why_and_what_to_do(tmp_path: Path) -> None:
    """A manifest made without portable numerics (no made_by.numerics): completing the dataset records the
    episode, keeps it for a look, and says in one line what differs and what to run."""
    pytest.importorskip("pybullet")
    from gsc_replay.errors import GscError  # noqa: PLC0415 - with the recorder only
    from gsc_replay.recorders.build import complete_dataset  # noqa: PLC0415 - optional: the sim extra

    entry = {"file": "pick_toss_seed0.mcap", "task": "pick_toss", "seed": 0, "sha256": "0" * 64,
             "sensor_profile": "franka"}
    (tmp_path / "manifest.json").write_text(json.dumps({"manifest_version": 1, "made_by": {"command": "x"},
                                                        "episodes": [entry]}))
    with pytest.raises(GscError) as err:
        complete_dataset(tmp_path, jobs=1)
    msg = str(err.value)
    assert "\n" not in msg
    assert "pick_toss_seed0.mcap" in msg and "does not say it was made with portable numerics" in msg
    assert f"gsc-replay dataset verify {tmp_path}" in msg and "made_by.command" in msg
    assert (tmp_path / "pick_toss_seed0.mcap").is_file()  # kept, not removed or overwritten
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["episodes"] == [entry]  # the manifest is untouched
