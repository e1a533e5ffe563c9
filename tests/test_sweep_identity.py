"""The sweep's numbers are pinned: a small sweep must write the golden results.json exactly.

``golden/sweep_ci_results.json`` is the ``results.json`` of golden 1 (/work/golden/ci), written by the code
before results were typed (aea900e). Only wall times, provenance and the git revision may differ; every other
key and every number must be the same (and in the same order).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.results import ResultsStore
from tests.conftest import REPO

GOLDEN = Path(__file__).parent / "golden" / "sweep_ci_results.json"

SWEEP_ARGS = ["sweep", "--tasks", "push_pull", "--constraints", "strict", "--episodes", "2", "--parallel", "2",
              "--eval-seeds", "2", "--max-slots", "800", "--baselines", "periodic,shadow,petc", "--study", "acks",
              "--study-seeds", "1", "--jobs", "1"]
"""The golden-1 command's flags (all in one place, for when the CLI's vocabulary changes); ``--out`` and
``--report-dir`` are added by the test."""

IGNORED = {"wall_s", "provenance", "git_revision"}


def _strip(x: Any) -> Any:
    """``x`` without the ignored keys, at any depth (order kept)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in IGNORED}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _diff(a: Any, b: Any, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}/{k}: only in {'new' if k in b else 'golden'}" for k in set(a) ^ set(b)]
        for k in a:
            if k in b:
                out += _diff(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _diff(x, y, f"{path}[{i}]")]
    same = type(a) is type(b) and (a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)))
    return [] if same else [f"{path}: golden {a!r} != new {b!r}"]


def test_golden_sweep_results_are_identical(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)  # the golden store records the dataset as the relative path datasets/default
    out = tmp_path / "run"
    r = CliRunner().invoke(main, [*SWEEP_ARGS, "--out", str(out), "--report-dir", str(tmp_path / "report")])
    assert r.exit_code == 0, r.output
    golden = _strip(json.loads(GOLDEN.read_text()))
    new = _strip(json.loads((out / "results.json").read_text()))
    assert _diff(golden, new) == []
    assert json.dumps(new) == json.dumps(golden)  # the same keys in the same order
    ResultsStore.load(out / "results.json")  # and it reads back as a typed store
