"""Typed results records: JSON round trips, today's store read back byte for byte, and one-line shape errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gsc_replay.errors import GscError
from gsc_replay.results import (
    CONSTRAINTS,
    Condition,
    ConditionStudy,
    FailedTask,
    LearnedPoint,
    ParetoPoint,
    ParetoStudy,
    ResultsStore,
    RunRecord,
    TaskResult,
    TestStudy,
    TraceRef,
    TrainingRecord,
    TunedParameter,
    VariantSummary,
)

GOLDEN = Path(__file__).parent / "golden" / "sweep_ci_results.json"


def _summary(**kw: object) -> VariantSummary:
    base = {"mean": {"cumulative_load_bytes": 100.0, "load_reduction_pct": 50.0, "angle_error_increase_pct": 0.001},
            "ci95": {"cumulative_load_bytes": 2.5, "load_reduction_pct": 0.0}}
    return VariantSummary(**{**base, **kw})  # type: ignore[arg-type]


def _store() -> ResultsStore:
    rec = RunRecord(seed=3, metrics={"cumulative_load_bytes": 99.0, "fs_anomalies": 0}, episode="e.mcap")
    strict = CONSTRAINTS["strict"]
    variants = {
        "wired": _summary(runs=1, per_seed=(rec,)),
        "fs_periodic_sc": _summary(constraint=strict, constraint_met_fraction=0.5, constraint_met_on_mean=True, runs=1,
                                   per_seed=(rec,), tuned=TunedParameter("periodic", 3.0, 1.0, 80.0, 16, "k (slots)")),
        "fs_delta_sc": VariantSummary(constraint=strict, tuned=TunedParameter("delta", None, 0.0, None, 8),
                                      not_met="no threshold met it"),
    }
    task = TaskResult(
        variants=variants,
        training={"fs_ppdqn_sc": TrainingRecord("strict", "train_x", [{"episode": 0}], 1.5, [0.0, 0.2], ["a.mcap"],
                                                {"kept_episode": 0})},
        trace=TraceRef("stages/trace.npz", "e.mcap", 0), logs=["datasets/a.mcap"], train_episodes=["a.mcap"],
        eval_episodes=["e.mcap"], disjoint_episodes=True,
        pareto=ParetoStudy({"periodic": [ParetoPoint(2.0, _summary(runs=4))]},
                           [LearnedPoint("fs_ppdqn_sc", 1.0, _summary(constraint=strict, runs=4))], 2, ["e.mcap"], 3.0),
        test=TestStudy({"fs": _summary(runs=2, per_episode={"e.mcap": {"load_reduction_pct": 50.0}})}, ["e.mcap"],
                       "datasets/test", 2, 1.0),
        study=ConditionStudy([Condition("10% of ACKs lost", "acks", {"channel": {"ack_loss": 0.1}},
                                        {"fs": _summary(runs=1)})], "e.mcap", 1, 2.0),
    )
    return ResultsStore(config={"tasks": ["push_pull"]}, provenance={"git_revision": None}, wall_s={"total": 1.0},
                        tasks={"push_pull": task, "pick_toss": FailedTask("no episodes")},
                        failed={"pick_toss": "no episodes"})


def test_every_record_round_trips() -> None:
    store = _store()
    again = ResultsStore.from_json(json.loads(store.dumps()))
    assert again == store
    task = store.tasks["push_pull"]
    assert isinstance(task, TaskResult)
    for rec in [task.trace, task.pareto, task.test, task.study, *task.variants.values(), *task.training.values()]:
        assert type(rec).from_json(rec.to_json()) == rec  # type: ignore[union-attr]
    unmet = task.variants["fs_delta_sc"].to_json()
    assert list(unmet) == ["constraint", "tuned", "not_met"] and "parameter" not in unmet["tuned"]
    assert list(task.pareto.to_json()["families"]["periodic"][0])[:2] == ["value", "cumulative_load_bytes"]


def test_todays_store_reads_back_byte_for_byte() -> None:
    text = GOLDEN.read_text()
    store = ResultsStore.load(GOLDEN)
    assert store.dumps() == text
    assert ResultsStore.from_json(json.loads(text)) == store
    fs = store.tasks["push_pull"].variants["fs"]  # type: ignore[union-attr]
    assert fs.runs == len(fs.per_seed) == 2 and fs.per_seed[0].episode == "push_pull_seed10.mcap"


@pytest.mark.parametrize(("change", "field"), [
    (lambda d: d.update(format_version=2), "/format_version"),
    (lambda d: d.pop("format_version"), "/format_version"),
    (lambda d: d["tasks"]["push_pull"]["variants"]["fs"].update(runs="four"), "/tasks/push_pull/variants/fs/runs"),
    (lambda d: d["tasks"]["push_pull"].pop("trace"), "/tasks/push_pull/trace"),
    (lambda d: d["tasks"]["push_pull"]["variants"]["wired"].update(colour=1), "/tasks/push_pull/variants/wired/colour"),
    (lambda d: d["tasks"]["push_pull"]["variants"]["fs_ppdqn_sc"]["constraint"].update(angle_pct=-1),
     "/tasks/push_pull/variants/fs_ppdqn_sc/constraint"),
])
def test_a_wrong_store_is_a_one_line_error_naming_file_and_field(tmp_path: Path, change, field: str) -> None:
    d = json.loads(GOLDEN.read_text())
    change(d)
    path = tmp_path / "results.json"
    path.write_text(json.dumps(d))
    with pytest.raises(GscError) as exc:
        ResultsStore.load(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and f"field {field}" in msg


def test_not_json_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "results.json"
    path.write_text("{not json")
    with pytest.raises(GscError, match=r"results.json is not valid JSON"):
        ResultsStore.load(path)
