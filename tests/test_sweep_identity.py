"""The sweep's numbers are pinned: a small sweep must write the golden results.json exactly.

``golden/sweep_ci_results.json`` is the ``results.json`` of :data:`SWEEP_ARGS` on the bundled part of the
default dataset (franka sensor profile, evaluated on its validation split as a sweep without --final is, the
Kalman twin estimate), computed with portable numerics (gsc_replay.numerics), so it holds on any x86-64 CPU.
Only wall times, provenance and the git revision may differ; every other key and every number must be the same
(and in the same order). A change of a default that moves a number re-pins it: run the command with ``--out``
and copy its ``results.json`` here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.results import ResultsStore
from gsc_replay.study.compare import RERUN_KEYS, differences
from tests.conftest import REPO

GOLDEN = Path(__file__).parent / "golden" / "sweep_ci_results.json"

SWEEP_ARGS = ["sweep", "--dataset", "datasets/bundled", "--tasks", "push_pull", "--constraints", "strict",
              "--episodes", "2", "--parallel", "2", "--train-seeds", "2",
              "--eval-seeds", "2", "--max-slots", "800", "--baselines", "periodic,shadow,petc", "--study", "acks",
              "--study-seeds", "1", "--jobs", "1"]
"""The golden-1 command's flags (all in one place, for when the CLI's vocabulary changes); ``--out`` and
``--report-dir`` are added by the test."""

def _strip(x: Any) -> Any:
    """``x`` without the keys a re-run changes, at any depth (order kept)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in RERUN_KEYS}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


@pytest.mark.results
def test_golden_sweep_results_are_identical(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)  # the golden store records the dataset as the relative path datasets/default
    out = tmp_path / "run"
    r = CliRunner().invoke(main, [*SWEEP_ARGS, "--out", str(out), "--report-dir", str(tmp_path / "report")])
    assert r.exit_code == 0, r.output
    golden = json.loads(GOLDEN.read_text())
    new = json.loads((out / "results.json").read_text())
    assert differences(golden, new) == []
    # the same keys in the same order, wall times and provenance aside
    assert json.dumps(_strip(new)) == json.dumps(_strip(golden))
    ResultsStore.load(out / "results.json")  # and it reads back as a typed store
