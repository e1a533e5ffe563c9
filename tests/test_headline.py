"""The headline table's inputs: allowances on the Wired-to-Wireless gap's scale, infeasible cells and their
fallback, the final multipliers, and the matched-error comparison on a baseline family's validation frontier."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import pytest

from gsc_replay.results import (
    CONSTRAINTS,
    Fallback,
    MatchedBaseline,
    RecordError,
    ResultsStore,
    TaskResult,
    TrainingRecord,
    VariantSummary,
)
from gsc_replay.study.sweep import (
    SweepConfig,
    _matched_nets,
    _matched_records,
    allowances,
    fallback,
    learned_infeasible,
    match_on_frontier,
)
from gsc_replay.study.tables import headline, headline_html, headline_table, multipliers_text
from gsc_replay.study.training import selection_met

GOLDEN = Path(__file__).parent / "golden" / "sweep_ci_results.json"
STRICT = CONSTRAINTS["strict"]  # allows 0.002 (angle) and 0.005 (velocity) percentage points


def _pt(value: float, load: float, angle: float, velocity: float) -> dict:
    return {"value": value, "load_reduction_pct": load, "angle_error_increase_pct": angle,
            "velocity_error_increase_pct": velocity, "mean_angle_error": 1e-4, "mean_velocity_error": 1e-3,
            "met_fraction": {"strict": 1.0}}


# shares (the larger of angle / 0.002 and velocity / 0.005): 0.2, 0.6, 1.0, 1.4
FRONTIER = [_pt(4.0, 60.0, 0.0002, 0.005), _pt(1.0, 20.0, 0.0004, 0.001), _pt(2.0, 40.0, 0.0012, 0.001),
            _pt(8.0, 80.0, 0.0028, 0.001)]


def test_interpolation_on_a_synthetic_frontier_has_the_known_answer() -> None:
    # share 0.8 lies halfway between value 2 (0.6, 40 %) and 4 (1.0, 60 %): value 3, 50 %
    m = match_on_frontier(FRONTIER, STRICT, 0.8)
    assert m.value == pytest.approx(3.0) and m.evaluated == pytest.approx(3.0)
    assert m.load_reduction_pct == pytest.approx(50.0) and m.note is None
    # a quarter of the way from value 1 (0.2) to 2 (0.6): 1.25, 25 %; an integer family evaluates k = 1
    m = match_on_frontier(FRONTIER, STRICT, 0.3, integer=True)
    assert m.value == pytest.approx(1.25) and m.evaluated == 1.0 and m.load_reduction_pct == pytest.approx(25.0)
    # a share on a grid point is that point
    m = match_on_frontier(FRONTIER, STRICT, 1.0)
    assert m.value == pytest.approx(4.0) and m.load_reduction_pct == pytest.approx(60.0)
    # outside the frontier's range: no value, a note saying the range
    for share in (0.1, 2.0):
        m = match_on_frontier(FRONTIER, STRICT, share)
        assert m.value is None and m.evaluated is None and "0.2 to 1.4" in (m.note or "")


def test_of_several_crossings_the_one_with_the_most_load_reduction_is_kept() -> None:
    # the error peaks at value 2 and falls again: share 0.5 is crossed between 1 and 2 and between 2 and 4
    bumpy = [_pt(1.0, 10.0, 0.0, 0.0), _pt(2.0, 30.0, 0.002, 0.0), _pt(4.0, 70.0, 0.0, 0.0)]
    m = match_on_frontier(bumpy, STRICT, 0.5)
    assert m.value == pytest.approx(3.0) and m.load_reduction_pct == pytest.approx(50.0)  # not 1.5 (20 %)


def _validation(angle: float) -> dict[str, VariantSummary]:
    return {"fs_ppdqn_sc": VariantSummary(mean={"mean_angle_error": 1e-4, "angle_error_increase_pct": angle,
                                                "mean_velocity_error": 1e-3, "velocity_error_increase_pct": 0.0},
                                          constraint=STRICT)}


def test_matched_nets_and_records_from_a_synthetic_tune_stage() -> None:
    cfg = SweepConfig(tasks=("t",), constraints=(STRICT,), dataset=Path("."), baselines=("periodic", "shadow"))
    tuned = {"periodic": {"strict": {"value": 2.0}, "frontier": FRONTIER}, "shadow": {"strict": {"value": 1.0}},
             "wall_s": 1.0}
    nets, per, note = _matched_nets(tuned, _validation(0.0016), cfg, {})
    assert list(nets) == ["fs_periodic_sc@matched"] and nets["fs_periodic_sc@matched"][0].args == ("periodic", 3.0)
    assert note is not None and "FS&Shadow-twin" in note and "no frontier" in note
    summary = VariantSummary(mean={"load_reduction_pct": 51.0}, ci95={"load_reduction_pct": 1.5}, runs=4)
    recs = _matched_records(per, cfg, {"fs_periodic_sc@matched": summary})
    (m,) = recs["fs_ppdqn_sc"]
    assert (m.family, m.learned, m.value) == ("periodic", "fs_ppdqn_sc", 3.0) and m.share == pytest.approx(0.8)
    assert m.validation_load_reduction_pct == pytest.approx(50.0) and m.summary == summary
    # no family with a frontier: nothing to evaluate, and the note says why; an infeasible cell is not matched
    nets, per, note = _matched_nets({"shadow": tuned["shadow"]}, _validation(0.0016),
                                    replace(cfg, baselines=("shadow",)), {})
    assert nets == {} and per == {} and note is not None
    nets, per, _ = _matched_nets(tuned, _validation(0.0016), cfg, {"fs_ppdqn_sc": "no candidate met"})
    assert nets == {} and per == {}


def test_allowances_on_the_gap_scale_and_no_gap() -> None:
    wl = VariantSummary(mean={"mean_angle_error": 2e-5, "mean_velocity_error": 1e-3})
    wired = VariantSummary(mean={"mean_angle_error": 1e-5, "mean_velocity_error": 1.2e-3})
    a = allowances(wl, [STRICT, CONSTRAINTS["strict-rel"]], wired)
    # strict allows 2e-5 of angle error over a gap of 1e-5: 2x; Wired's velocity error is above Wireless's: no gap
    assert a["strict"]["angle_x_gap"] == pytest.approx(2.0) and a["strict"]["velocity_x_gap"] is None
    assert a["strict"]["velocity_gap"] == pytest.approx(-2e-4)
    assert a["strict"]["angle_x_wireless"] == pytest.approx(1.0)
    # 1 % of Wireless's 2e-5 over the gap of 1e-5
    assert a["strict-rel"]["angle_x_gap"] == pytest.approx(0.02) and a["strict-rel"]["angle_x_wireless"] == 0.01
    # without Wired: only the multiples of Wireless's error, as before
    assert allowances(wl, [STRICT]) == {"strict": {"angle_x_wireless": pytest.approx(1.0),
                                                   "velocity_x_wireless": pytest.approx(0.05)}}


def _rec(worsts: list[float], any_met: bool | None = None, lambdas: tuple[float, ...] = (0.0, 0.0)) -> TrainingRecord:
    sel: dict = {"kept_episode": 0, "any_feasible": False,
                 "candidates": [{"episode": i, "load_reduction_pct": 100.0, "worst_increase_over_allowed": w,
                                 "feasible": w <= 0.8} for i, w in enumerate(worsts)]}
    if any_met is not None:
        sel["any_met"] = any_met
    return TrainingRecord("strict", "s", [], 1.0, list(lambdas), [], sel, variant="fs_ppdqn_sc")


def test_a_cell_is_infeasible_when_no_candidate_of_any_seed_met_its_constraint() -> None:
    assert selection_met(_rec([3.0, 0.9]).selection) is True  # within the allowance, outside the margin: met
    assert selection_met(_rec([3.0, 2.0]).selection) is False
    assert selection_met(_rec([0.1], any_met=False).selection) is False  # the recorded flag wins
    assert selection_met(None) is None
    assert learned_infeasible([_rec([3.0]), _rec([0.5])], STRICT) is None  # one seed met it
    why = learned_infeasible([_rec([3.0, 4.0]), _rec([5.0])], STRICT)
    assert why is not None and "3 over 2 training seeds" in why
    assert fallback(why, 0.97).sender == "fs" and fallback(why, 0.5).sender == "wireless"
    assert fallback(why, None).sender == "wireless"


def test_final_multipliers_say_whether_each_constraint_bound() -> None:
    store = ResultsStore.load(GOLDEN)
    t = store.tasks["push_pull"]
    assert isinstance(t, TaskResult)
    recs = {"a": replace(_rec([0.1], lambdas=(0.0, 0.5)), variant="fs_ppdqn_sc"),
            "b": replace(_rec([0.1], lambdas=(0.12, 0.25)), variant="fs_ppdqn_sc"),
            "c": replace(_rec([0.1], lambdas=(0.05, 0.0)), variant="fs_ppdqn_sc")}
    text = multipliers_text(replace(t, training=recs), "fs_ppdqn_sc")
    assert text == "λ1 > 0 in 2 of 3 seeds (max 0.12); λ2 > 0 in 2 of 3 (max 0.5)"


def _infeasible_store() -> tuple[ResultsStore, dict]:
    raw2 = copy.deepcopy(json.loads(GOLDEN.read_text()))
    t = raw2["tasks"]["push_pull"]
    t["variants"]["fs_ppdqn_sc"]["infeasible"] = Fallback(
        "no candidate network (4 over 2 training seeds) met strict on every validation run of its snapshot "
        "selection", "fs", "FS alone meets it on 100 % of the validation runs", 1.0).to_json()
    at_test = VariantSummary(mean={"load_reduction_pct": 51.0}, ci95={"load_reduction_pct": 1.5}, runs=4)
    t["matched"] = {"fs_ppdqn_sc": [MatchedBaseline("periodic", "fs_ppdqn_sc", 0.8, 3.0, 3.2, 50.0, at_test).to_json()]}
    return ResultsStore.from_json(raw2), raw2


def test_an_infeasible_learned_cell_shows_infeasible_and_its_fallbacks_figures() -> None:
    store, raw = _infeasible_store()
    fs = raw["tasks"]["push_pull"]["variants"]["fs"]
    table, notes = headline(store)
    (row,) = table.rows
    learned = row.cells[5].text  # the FS&PPDQN column (after the task label: constraint is cells[0])
    want = f"{fs['load_reduction_pct']:.1f}" + (f" ± {fs['load_reduction_pct_ci95']:.1f}"
                                                  if fs.get("load_reduction_pct_ci95") else "")
    assert learned == f"infeasible → FS alone {want} (fallback)"
    assert row.cells[11].text == "— (infeasible)" and row.cells[12].text == "—"  # no verdict
    assert row.cells[13].text == "— (learned infeasible)"
    assert any(n.startswith("- push_pull, strict: infeasible: no candidate network") and "fallback" in n
               for n in notes)
    md = headline_table(store)
    assert "infeasible → FS alone" in md and "| push_pull | strict |" in md
    assert "infeasible → FS alone" in headline_html(store)
    # Wireless as the fallback: every message, 0 % load reduction
    raw["tasks"]["push_pull"]["variants"]["fs_ppdqn_sc"]["infeasible"]["sender"] = "wireless"
    (row,) = headline(ResultsStore.from_json(raw))[0].rows
    assert row.cells[5].text.startswith("infeasible → Wireless 0.0")


def test_a_feasible_cell_shows_the_matched_error_baselines() -> None:
    _, raw = _infeasible_store()
    del raw["tasks"]["push_pull"]["variants"]["fs_ppdqn_sc"]["infeasible"]
    (row,) = headline(ResultsStore.from_json(raw))[0].rows
    assert row.cells[13].text == "Periodic 51.0 ± 1.5 (k = 3)"


def test_new_results_fields_round_trip() -> None:
    store, raw = _infeasible_store()
    assert store.to_json() == raw
    again = ResultsStore.from_json(json.loads(store.dumps()))
    # the same store, but the config's unbounded setting, which standard JSON writes as null
    assert again.dumps() == store.dumps()
    assert replace(again, config=store.config) == store
    t = again.tasks["push_pull"]
    assert isinstance(t, TaskResult)
    fb = t.variants["fs_ppdqn_sc"].infeasible
    assert fb is not None and fb.sender == "fs" and fb.fs_validation_met_fraction == 1.0
    assert t.matched is not None and t.matched["fs_ppdqn_sc"][0].interpolated_value == 3.2
    assert t.validation is not None and "fs" in t.validation  # the golden store's validation runs
    assert t.allowances is not None and "angle_x_gap" in t.allowances["strict"]
    # a wrong fallback sender is a one-line error naming the field
    raw["tasks"]["push_pull"]["variants"]["fs_ppdqn_sc"]["infeasible"]["sender"] = "fs_periodic_sc"
    with pytest.raises(RecordError, match="variants/fs_ppdqn_sc/infeasible/sender"):
        ResultsStore.from_json(raw)
    raw["tasks"]["push_pull"]["matched"] = {"fs_ppdqn_sc": [{"family": "periodic"}]}
    del raw["tasks"]["push_pull"]["variants"]["fs_ppdqn_sc"]["infeasible"]
    with pytest.raises(RecordError, match="matched/fs_ppdqn_sc"):
        ResultsStore.from_json(raw)
