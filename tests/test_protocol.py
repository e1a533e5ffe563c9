"""The evaluation protocol: split hygiene, intervals against hand-computed values, relative constraints."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from gsc_replay.errors import ConfigError, GscError
from gsc_replay.policies.ppdqn import PPDQNConfig
from gsc_replay.results import (
    CONSTRAINTS,
    EPISODE_SEED_STRIDE,
    Constraint,
    RunRecord,
    constraint_from_json,
    constraint_met,
    constraint_to_json,
    parse_constraint,
    worst_share,
)
from gsc_replay.sim.metrics import clustered_mean_ci95
from gsc_replay.study.sweep import SweepConfig, _inputs, _train_stage, _tune_path, run_sweep_store
from gsc_replay.study.training import dataset_splits, paired_difference, summarise
from tests.conftest import BUNDLED_DATASET

# --- intervals ------------------------------------------------------------------------------------------------


def test_clustered_interval_balanced_is_the_t_interval_of_cluster_means() -> None:
    x = [1.0, 2.0, 3.0, 10.0, 11.0, 12.0, 4.0, 5.0, 6.0]
    g = ["a"] * 3 + ["b"] * 3 + ["c"] * 3
    st = clustered_mean_ci95(x, g)
    means = np.array([2.0, 11.0, 5.0])
    hand = 4.303 * means.std(ddof=1) / math.sqrt(3)  # t_{0.975, 2} = 4.303
    assert st["mean"] == pytest.approx(6.0) and st["ci95"] == pytest.approx(hand, rel=1e-9)
    assert st["clusters"] == 3 and st["n"] == 9
    # far wider than the naive interval over the 9 runs, which treats them as independent
    naive = 2.306 * np.std(x, ddof=1) / 3
    assert st["ci95"] > 1.5 * naive


def test_clustered_interval_unbalanced_matches_cr1_by_hand() -> None:
    x = [1.0, 3.0, 2.0, 8.0, 5.0]
    g = [0, 0, 1, 1, 1]
    m = sum(x) / 5  # 3.8
    s0 = (1 - m) + (3 - m)  # -3.6
    s1 = (2 - m) + (8 - m) + (5 - m)  # 3.6
    var = 2 / 1 * (s0 ** 2 + s1 ** 2) / 25
    st = clustered_mean_ci95(x, g)
    assert st["mean"] == pytest.approx(m)
    assert st["ci95"] == pytest.approx(12.706 * math.sqrt(var), rel=1e-9)


def test_one_cluster_falls_back_to_the_interval_over_runs() -> None:
    x = [1.0, 2.0, 4.0]
    st = clustered_mean_ci95(x, ["e"] * 3)
    assert st["ci95"] == pytest.approx(4.303 * np.std(x, ddof=1) / math.sqrt(3))


def _rec(ep: str, seed: int, load: float, dq: float = 0.0, j: int | None = None) -> RunRecord:
    return RunRecord(seed=seed, episode=ep, train_seed=j, metrics={
        "load_reduction_pct": load, "angle_error_increase_pct": 0.0, "velocity_error_increase_pct": dq,
        "mean_angle_error": 1e-5, "mean_velocity_error": 1e-3})


def test_across_seed_summary_is_the_t_interval_of_the_seeds_means() -> None:
    c = CONSTRAINTS["strict"]
    recs = []
    loads = {0: [50.0, 52.0, 54.0, 56.0], 1: [60.0, 60.0, 62.0, 62.0], 2: [40.0, 42.0, 44.0, 46.0]}
    for j, ls in loads.items():
        for k, load in enumerate(ls):
            # seed 2 breaks the velocity constraint on 2 of its 4 runs
            dq = 0.01 if (j == 2 and k < 2) else 0.0
            recs.append(_rec(f"ep{k % 2}", k, load, dq, j))
    s = summarise(recs, c, seeded=True, stages={"v#s1": "train_x_s1"}, base="v")
    per = [53.0, 61.0, 43.0]
    assert [x.mean["load_reduction_pct"] for x in s.train_seeds] == pytest.approx(per)
    assert s.mean["load_reduction_pct"] == pytest.approx(np.mean(per))
    # the interval is the two-way bootstrap of the (seed, episode) cell means, enumerated here by hand: every
    # draw of 3 seeds and of 2 episodes with replacement (27 x 4, equally likely), the 2.5 and 97.5 % points of
    # their means (inverse CDF)
    cells = np.array([[52.0, 54.0], [61.0, 61.0], [42.0, 44.0]])
    means = sorted(float(cells[np.ix_(r, e)].mean()) for r in itertools.product(range(3), repeat=3)
                   for e in itertools.product(range(2), repeat=2))
    lo, hi = means[math.ceil(0.025 * 108) - 1], means[math.ceil(0.975 * 108) - 1]
    tw = (s.two_way or {})["load_reduction_pct"]
    assert (tw["lo"], tw["hi"], tw["exact"]) == (pytest.approx(lo), pytest.approx(hi), True)
    assert s.ci95["load_reduction_pct"] == pytest.approx((hi - lo) / 2)
    assert "two-way bootstrap over 3 training seeds x 2 episodes" in (s.interval or "")
    assert [x.constraint_met_fraction for x in s.train_seeds] == [1.0, 1.0, 0.5]
    assert [x.meets for x in s.train_seeds] == [True, True, False]
    assert s.seeds_meeting == pytest.approx(2 / 3) and s.constraint_met_fraction == pytest.approx(10 / 12)
    assert s.train_seeds[1].stage == "train_x_s1"
    # each seed's own interval is over its channel seeds clustered by episode (2 episodes, t with 1 dof)
    ep_means = [np.mean([50.0, 54.0]), np.mean([52.0, 56.0])]
    assert s.train_seeds[0].ci95["load_reduction_pct"] == pytest.approx(
        12.706 * np.std(ep_means, ddof=1) / math.sqrt(2))


def test_paired_difference_by_hand() -> None:
    c = CONSTRAINTS["strict"]
    ref = summarise([_rec(f"ep{k}", s, 40.0 + k + s) for k in range(2) for s in range(2)], c)
    pol1 = summarise([_rec(f"ep{k}", s, 45.0 + k + 2 * s) for k in range(2) for s in range(2)], c)
    p = paired_difference(pol1, ref, "ref")
    assert p is not None and p.runs == 4 and p.against == "ref"
    d = [5.0, 6.0, 5.0, 6.0]  # (ep, seed): (0,0) 5, (0,1) 6, (1,0) 5, (1,1) 6
    assert p.mean["load_reduction_pct"] == pytest.approx(np.mean(d))
    assert p.ci95["load_reduction_pct"] == pytest.approx(0.0)  # both episodes' mean differences are 5.5
    # several training seeds: t across the seeds' mean differences
    recs = [_rec(f"ep{k}", s, 40.0 + k + s + (3.0 if j == 0 else 7.0), 0.0, j)
            for j in range(2) for k in range(2) for s in range(2)]
    p2 = paired_difference(summarise(recs, c, seeded=True), ref, "ref")
    assert p2 is not None and p2.mean["load_reduction_pct"] == pytest.approx(5.0)
    # two-way: the cells are 3, 3 (seed 0) and 7, 7 (seed 1); a draw of the seeds gives 3, 5, 5 or 7 whatever the
    # episodes, so the interval is [3, 7] (half-width 2) and no draw is at or below 0 (p = 0)
    assert p2.ci95["load_reduction_pct"] == pytest.approx(2.0)
    tw = (p2.two_way or {})["load_reduction_pct"]
    assert (tw["lo"], tw["hi"], tw["p"]) == (3.0, 7.0, 0.0)


# --- relative constraints --------------------------------------------------------------------------------------


def test_relative_constraint_accounting() -> None:
    c = parse_constraint("rel:1,10")
    assert c == Constraint("rel(1,10)", 1.0, 10.0, relative=True)
    assert CONSTRAINTS["strict-rel"].relative and CONSTRAINTS["relaxed-rel"].angle_pct == 10.0
    # a run whose Wireless twin had errors 2e-5 (angle) and 1e-4 (velocity): increases are in percentage points
    wl_q, wl_dq = 2e-5, 1e-4
    ok = {"mean_angle_error": wl_q * 1.009, "angle_error_increase_pct": 100 * wl_q * 0.009,
          "mean_velocity_error": wl_dq * 1.09, "velocity_error_increase_pct": 100 * wl_dq * 0.09}
    a, v = c.allowed(ok)
    assert a == pytest.approx(1.0 * wl_q) and v == pytest.approx(10.0 * wl_dq)
    assert constraint_met(ok, c) and worst_share(ok, c) == pytest.approx(0.9)
    bad = {**ok, "mean_angle_error": wl_q * 1.011, "angle_error_increase_pct": 100 * wl_q * 0.011}
    assert not constraint_met(bad, c) and worst_share(bad, c) == pytest.approx(1.1)
    # the absolute strict constraint allows 0.002 percentage points whatever Wireless did
    assert constraint_met(bad, CONSTRAINTS["strict"])
    assert c.scaled(0.5).relative and c.scaled(0.5).angle_pct == 0.5
    # JSON: a relative constraint says so; an absolute one is written as before
    assert constraint_from_json(constraint_to_json(c)) == c
    assert "relative" not in constraint_to_json(CONSTRAINTS["strict"])
    for bad_text in ("rel:1", "rel:a,b", "rel:0,1", "rel:-1,1"):
        with pytest.raises(ConfigError):
            parse_constraint(bad_text)


def test_relative_constraint_in_a_sweep_is_counted_against_each_runs_wireless(tmp_path: Path) -> None:
    cfg = SweepConfig(tasks=("push_pull",), constraints=(CONSTRAINTS["strict-rel"],), dataset=BUNDLED_DATASET,
                      eval_seeds=3, max_slots=400, baselines=("periodic",), jobs=1, train_seeds=1,
                      tune_rounds=1, ppdqn=PPDQNConfig(episodes=1, parallel=1))
    store = run_sweep_store(cfg, tmp_path / "run", log=lambda m: None)
    t = store.tasks["push_pull"]
    wl = {(r.episode, r.seed): r for r in t.variants["wireless"].per_seed}
    al = t.allowances["strict-rel"]
    assert (al["angle_x_wireless"], al["velocity_x_wireless"]) == (0.01, 0.01)
    wired = t.variants["wired"].mean
    wless = t.variants["wireless"].mean
    gap_q = wless["mean_angle_error"] - wired["mean_angle_error"]
    assert al["angle_x_gap"] == pytest.approx(0.01 * wless["mean_angle_error"] / gap_q) if gap_q > 0 else (
        al["angle_x_gap"] is None)
    for v in ("fs_ppdqn_strict_rel", "fs_periodic_strict_rel"):
        s = t.variants[v]
        if s.per_seed is None:  # a baseline none of whose values met it on the tuning runs
            continue
        met = []
        for r in s.per_seed:
            w = wl[(r.episode, r.seed)]
            met.append(r["mean_angle_error"] - w["mean_angle_error"] <= 0.01 * w["mean_angle_error"] + 1e-15
                       and r["mean_velocity_error"] - w["mean_velocity_error"]
                       <= 0.01 * w["mean_velocity_error"] + 1e-15)
        assert s.constraint_met_fraction == pytest.approx(np.mean(met))
    # the channel seed of the k-th test episode carries its offset (one test episode here: offset 0)
    assert sorted(r.seed for r in t.variants["wireless"].per_seed) == [0, 1, 2]
    assert store.protocol is not None and str(EPISODE_SEED_STRIDE) in store.protocol["channel_seeds"]["evaluation"]


# --- split hygiene ---------------------------------------------------------------------------------------------


def _copy_dataset(dst: Path) -> Path:
    dst.mkdir()
    man = json.loads((BUNDLED_DATASET / "manifest.json").read_text())
    eps = [e for e in man["episodes"] if e["task"] == "push_pull"]
    for e in eps:
        src = (BUNDLED_DATASET / e["file"]).resolve()
        e["file"] = src.name
        shutil.copyfile(src, dst / src.name)
    (dst / "manifest.json").write_text(json.dumps({**man, "episodes": eps}))
    return dst


def test_a_changed_test_episode_changes_no_training_tuning_or_selection_key(tmp_path: Path) -> None:
    ds = _copy_dataset(tmp_path / "ds")
    cfg = SweepConfig(tasks=("push_pull",), constraints=(CONSTRAINTS["strict"],), dataset=ds)
    splits = dataset_splits(ds, "push_pull")
    assert [f.name for f in splits.test] == ["push_pull_seed16.mcap"]
    assert [f.name for f in splits.validation] == ["push_pull_seed10.mcap"]
    before = _inputs(splits, final=True)
    keys = [_train_stage("push_pull", c, cfg, tmp_path, before, j) for c in cfg.constraints for j in range(3)]
    tune = _tune_path("push_pull", cfg, tmp_path, before)
    with (splits.test[0]).open("ab") as f:
        f.write(b"\0")  # the test episode changes on disk
    after = _inputs(dataset_splits(ds, "push_pull"), final=True)
    assert after["eval"] != before["eval"]  # a final run's evaluation stage is keyed by the test episodes
    assert _inputs(dataset_splits(ds, "push_pull")) == _inputs(splits)  # without --final they are not even read
    assert [_train_stage("push_pull", c, cfg, tmp_path, after, j) for c in cfg.constraints for j in range(3)] == keys
    assert _tune_path("push_pull", cfg, tmp_path, after) == tune
    # a changed validation episode does change the training (selection) and tuning keys
    with (splits.validation[0]).open("ab") as f:
        f.write(b"\0")
    val = _inputs(dataset_splits(ds, "push_pull"), final=True)
    assert _train_stage("push_pull", cfg.constraints[0], cfg, tmp_path, val, 0) != keys[0]
    assert _tune_path("push_pull", cfg, tmp_path, val) != tune
    # the training seeds are separate stages
    assert len(set(keys)) == 3


def test_a_dataset_without_splits_says_how_to_make_one(tmp_path: Path) -> None:
    ds = _copy_dataset(tmp_path / "ds")
    man = json.loads((ds / "manifest.json").read_text())
    for e in man["episodes"]:
        e.pop("split", None)
    (ds / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(GscError, match=r"names no train/validation/test split.*dataset build --split train="):
        dataset_splits(ds, "push_pull")
    for e in man["episodes"]:
        e["split"] = "train" if e["seed"] < 10 else "test"
    (ds / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(GscError, match="no episode in the validation split"):
        dataset_splits(ds, "push_pull")
