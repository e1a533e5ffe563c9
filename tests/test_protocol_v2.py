"""Protocol v2: the two-way interval, Holm's adjustment and the IQM against hand-computed cases; the test ledger's
chain; a sweep without --final opens no test episode, and a final run is refused without its ledger."""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.study.ledger import (
    LedgerError,
    check_ledger,
    entry_of_store,
    init_ledger,
    reads,
    record_read,
    record_result,
)
from gsc_replay.study.stats import (
    holm,
    iqm,
    iqm_interval,
    performance_profile,
    pigeonhole_distribution,
    two_way,
    verdict,
)
from tests.conftest import BUNDLED_DATASET, REPO

# --- the two-way (pigeonhole) bootstrap --------------------------------------------------------------------------


def test_two_way_exact_on_a_hand_computed_two_by_two():
    """x[i, j] = 2 i + j: a resample's mean is 2 (mean of the drawn rows) + (mean of the drawn columns); each
    draw of two rows gives 0, 0.5, 0.5, 1 (probability 1/4 each), so the means are 2a + b over those 16 pairs."""
    x = np.array([[0.0, 1.0], [2.0, 3.0]])
    means, probs, exact = pigeonhole_distribution(x)
    assert exact and means.size == 16 and np.allclose(probs, 1 / 16)
    by_hand = sorted(2 * a + b for a, b in itertools.product((0, 0.5, 0.5, 1), repeat=2))
    assert sorted(means.tolist()) == pytest.approx(by_hand)
    iv = two_way(x)
    # P(mean <= 0) = 1/16 (both draws the first row and the first column): p = 2/16; the 2.5 % point is 0
    # (cumulative 1/16 > 0.025) and the 97.5 % point 3 (everything below 3 has 15/16 < 0.975)
    assert (iv.mean, iv.lo, iv.hi, iv.p, iv.exact) == (1.5, 0.0, 3.0, 0.125, True)


def test_pigeonhole_variance_matches_its_closed_form():
    """Row weights w = counts / R of a multinomial draw have mean 1/R and covariance (I - J/R) / R^2 (columns
    alike, independent): the mean w' X u then has variance tr(Sw X Su X') + m_w' X Su X' m_w + m_u' X' Sw X m_u.
    The exact enumeration of a 3 x 3 design must have exactly that variance, and 700 random resamples (fewer
    than its 729, so drawn) a mean within 4 standard errors of the design's."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 3)) + np.arange(3)[:, None]
    means, probs, exact = pigeonhole_distribution(x)
    assert exact and means.size == 27 * 27
    var = float(probs @ (means - probs @ means) ** 2)
    r, c = x.shape
    sw, su = (np.eye(r) - 1 / r) / r ** 2, (np.eye(c) - 1 / c) / c ** 2
    mw, mu = np.full(r, 1 / r), np.full(c, 1 / c)
    closed = np.trace(sw @ x @ su @ x.T) + mw @ x @ su @ x.T @ mw + mu @ x.T @ sw @ x @ mu
    assert var == pytest.approx(closed, rel=1e-12)
    drawn, _, exact = pigeonhole_distribution(x, n_boot=700, seed=1)
    assert not exact
    assert abs(drawn.mean() - x.mean()) < 4 * np.sqrt(closed / 700)
    assert np.var(drawn) == pytest.approx(closed, rel=0.25)


def test_two_way_interval_carries_the_seed_factor():
    """A design whose training seeds differ (a row effect) gets a wider interval than the same episodes with
    every seed alike; with one seed the interval is the bootstrap over episodes alone (as wide as the alike
    seeds': resampling identical rows changes nothing)."""
    rng = np.random.default_rng(0)
    episodes = rng.normal(size=16)
    alike = np.tile(episodes, (10, 1))
    apart = alike + rng.normal(scale=2.0, size=(10, 1))
    a, b = two_way(alike), two_way(apart)
    assert b.hi - b.lo > 2 * (a.hi - a.lo)
    one = two_way(episodes[None, :])
    assert (one.rows, one.cols) == (1, 16)
    # the same distribution (the rows are alike), other draws of it: the same interval up to resampling noise
    assert one.lo == pytest.approx(a.lo, abs=0.05) and one.hi == pytest.approx(a.hi, abs=0.05)


def test_p_value_of_a_clear_difference_and_of_none():
    x = np.full((4, 8), 2.0) + np.random.default_rng(1).normal(scale=0.1, size=(4, 8))
    # every one of the 2 000 drawn resamples is above 0: p is (1 + 0) / 2 001 per side, not 0
    iv = two_way(x)
    assert not iv.exact and iv.p == pytest.approx(2 / 2001)
    assert two_way(np.zeros((3, 4))).p == 1.0


# --- Holm, verdicts, IQM ---------------------------------------------------------------------------------------


def test_holm_against_hand_computed_cases():
    # sorted 0.01, 0.03, 0.04: 3 x 0.01 = 0.03, 2 x 0.03 = 0.06, max(0.06, 1 x 0.04) = 0.06
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    # an untested cell is not part of the family (m = 2); an adjusted value stops at 1
    assert holm([0.02, None, 0.6]) == [pytest.approx(0.04), None, pytest.approx(0.6)]
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    assert holm([]) == []


def test_verdicts_follow_the_adjusted_p_value_and_the_sign():
    assert verdict(+2.0, 0.01) == "better"
    assert verdict(-2.0, 0.01) == "worse"
    assert verdict(+2.0, 0.06) == "level"
    assert verdict(-2.0, None) == "untested"
    assert verdict(+2.0, 0.01, higher_is_better=False) == "worse"


def test_iqm_against_hand_computed_cases():
    assert iqm(np.arange(8.0)) == pytest.approx(np.mean([2, 3, 4, 5]))  # 2 cut from each end
    assert iqm(np.arange(10.0)) == pytest.approx(np.mean(np.arange(2, 8)))  # floor(10 / 4) = 2 cut
    assert iqm(np.array([100.0, 0, 1, 2, 3, -100, 4, 5])) == pytest.approx(2.5)  # outliers gone
    # 8 threes and 4 sevens: 3 cut from each end leaves five threes and one seven; every resample within a task
    # of equal values is the same, so the interval is the point
    point, lo, hi = iqm_interval([np.full(8, 3.0), np.full(4, 7.0)])
    assert point == pytest.approx(22 / 6) and lo == hi == point


def test_performance_profile_weights_each_task_equally():
    prof = performance_profile([np.array([10.0, 20, 30, 40]), np.array([50.0, 60])], [0, 25, 55, 100])
    # task 1: 4/4, 2/4, 0/4, 0; task 2: 2/2, 2/2, 1/2, 0
    assert prof.tolist() == pytest.approx([1.0, 0.75, 0.25, 0.0])


# --- the ledger --------------------------------------------------------------------------------------------------


def test_ledger_chain_records_reads_and_finds_edits(tmp_path):
    path = tmp_path / "ledger.json"
    init_ledger(path)
    with pytest.raises(LedgerError, match="exists already"):
        init_ledger(path)
    read = record_read(path, revision="abc", command="gsc-replay sweep --final", dataset="d", out="runs/x",
                       cells=["push_pull/strict"], episodes=["push_pull_seed16.mcap"])
    store = tmp_path / "results.json"
    store.write_text('{"a": 1}\n')
    done = record_result(path, read, store)
    entries = check_ledger(path)
    assert [e["kind"] for e in entries] == ["read", "result"] and len(reads(entries)) == 1
    assert entry_of_store(entries, store)["n"] == done["n"] == 1
    store.write_text('{"a": 2}\n')  # a store changed after it was recorded is no final run's
    assert entry_of_store(entries, store) is None

    d = json.loads(path.read_text())
    d["entries"][0]["cells"] = ["push_pull/relaxed"]
    path.write_text(json.dumps(d))
    with pytest.raises(LedgerError, match="entry 0 no longer matches its hash"):
        check_ledger(path)
    d["entries"] = d["entries"][1:]
    path.write_text(json.dumps(d))
    with pytest.raises(LedgerError, match="entry 0 is not entry number 0"):
        check_ledger(path)


def test_ledger_cli_on_missing_and_edited_ledgers(tmp_path):
    r = CliRunner().invoke(main, ["ledger", "check", str(tmp_path / "none.json")])
    assert r.exit_code == 1
    assert "does not exist" in r.output and "gsc-replay ledger init" in r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1


# --- what a sweep reads -------------------------------------------------------------------------------------------

WATCH: dict[str, list[str]] = {}
"""While it holds "opened": every path this process opens (an audit hook cannot be removed, so it is switched)."""


def _watch(event: str, args: tuple) -> None:
    if "opened" in WATCH and event == "open" and args and isinstance(args[0], (str, Path)):
        WATCH["opened"].append(str(args[0]))


sys.addaudithook(_watch)
TINY = ["sweep", "--dataset", str(BUNDLED_DATASET), "--tasks", "push_pull", "--constraints", "strict",
        "--episodes", "1", "--parallel", "1", "--train-seeds", "1", "--eval-seeds", "1", "--max-slots", "300",
        "--baselines", "periodic", "--jobs", "1"]


def test_sweep_without_final_opens_no_test_episode(tmp_path):
    """Every file the sweep opens, watched by an audit hook: the validation and training episodes, never the test
    split's (push_pull seed 16 in the bundled dataset); the store says which split it evaluated."""
    manifest = json.loads((BUNDLED_DATASET / "manifest.json").read_text())
    tests = {Path(e["file"]).name for e in manifest["episodes"] if e["split"] == "test" and e["task"] == "push_pull"}
    vals = {Path(e["file"]).name for e in manifest["episodes"] if e["split"] == "validation"
            and e["task"] == "push_pull"}
    assert tests and vals
    WATCH["opened"] = []
    try:
        r = CliRunner().invoke(main, [*TINY, "--out", str(tmp_path / "run"), "--report-dir", str(tmp_path / "rep")])
        opened = {Path(p).name for p in WATCH["opened"]}
    finally:
        WATCH.pop("opened")
    assert r.exit_code == 0, r.output
    assert vals <= opened
    assert not tests & opened
    store = json.loads((tmp_path / "run" / "results.json").read_text())
    assert store["protocol"]["evaluated_split"] == "validation"
    assert set(store["tasks"]["push_pull"]["eval_episodes"]) == vals
    assert not (tmp_path / "ledger.json").exists()


def test_final_sweep_needs_its_ledger_and_records_the_read(tmp_path):
    ledger = tmp_path / "ledger.json"
    args = [*TINY, "--out", str(tmp_path / "run"), "--report-dir", str(tmp_path / "rep"), "--final",
            "--ledger", str(ledger)]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1 and "does not exist" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "run").exists()  # refused before any stage
    init_ledger(ledger)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    entries = check_ledger(ledger)
    assert [e["kind"] for e in entries] == ["read", "result"]
    assert entries[0]["cells"] == ["push_pull/strict"] and entries[0]["test_episodes"] == ["push_pull_seed16.mcap"]
    assert entry_of_store(entries, tmp_path / "run" / "results.json") is not None
    store = json.loads((tmp_path / "run" / "results.json").read_text())
    assert store["protocol"]["evaluated_split"] == "test"
    assert store["tasks"]["push_pull"]["eval_episodes"] == ["push_pull_seed16.mcap"]


@pytest.mark.parametrize("n", ["0", "491", "100000"])
def test_train_seeds_beyond_the_budget_are_refused(tmp_path, n):
    r = CliRunner().invoke(main, [*TINY, "--train-seeds", n, "--out", str(tmp_path / "run")])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The tiny sweep without --final, once for the tests below."""
    d = tmp_path_factory.mktemp("tiny")
    r = CliRunner().invoke(main, [*TINY, "--out", str(d / "run"), "--report-dir", str(d / "rep")])
    assert r.exit_code == 0, r.output
    return d / "run"


def test_evaluate_refuses_test_episodes_without_final(tmp_path, tiny_run):
    run = tiny_run
    r = CliRunner().invoke(main, ["evaluate", str(run), str(BUNDLED_DATASET), "--task", "push_pull",
                                  "--eval-seeds", "1", "--max-slots", "300", "--out", str(tmp_path / "ev")])
    assert r.exit_code == 1 and "test split" in r.output and "--final" in r.output
    assert not (tmp_path / "ev" / "results.json").exists()


def test_ablation_table_pairs_runs_and_adjusts(tmp_path, tiny_run):
    """An "ablation" whose every run saves 2.5 points more than the base's, same runs otherwise: a difference of
    exactly +2.5 on load and 0 on the errors; every resample is above 0, so p = 0 and the verdict is better. A
    store evaluated on other episodes is refused."""
    from gsc_replay.results import ResultsStore  # noqa: PLC0415
    from gsc_replay.study.ablation import ablation_rows  # noqa: PLC0415

    d = json.loads((tiny_run / "results.json").read_text())
    for v in d["tasks"]["push_pull"]["variants"].values():
        for x in v.get("per_seed", ()):
            x["load_reduction_pct"] += 2.5
    ablated = ResultsStore.from_json(d)
    base = ResultsStore.load(tiny_run / "results.json")
    rows = ablation_rows(base, {"plus": ablated})
    learned = [r for r in rows if r["variant"] == "fs_ppdqn_sc"]
    assert len(learned) == 1
    r = learned[0]
    assert r["load_reduction_pct"]["mean"] == pytest.approx(2.5)
    assert r["angle_error_increase_pct"]["mean"] == 0.0
    assert r["load_reduction_pct"]["p"] == 0.0 and r["verdict"] == "better"
    d["tasks"]["push_pull"]["eval_episodes"] = ["other.mcap"]
    from gsc_replay.errors import GscError  # noqa: PLC0415

    with pytest.raises(GscError, match="other episodes"):
        ablation_rows(base, {"moved": ResultsStore.from_json(d)})


def test_runs_table_round_trips_through_pandas(tiny_run):
    """runs.parquet and runs.csv hold one row per run of every variant with its runs in results.json, with the
    same values; ``met`` is each run's constraint check."""
    import pandas as pd  # noqa: PLC0415

    from gsc_replay.results import ResultsStore, constraint_met  # noqa: PLC0415

    store = ResultsStore.load(tiny_run / "results.json")
    pq = pd.read_parquet(tiny_run / "runs.parquet")
    csv = pd.read_csv(tiny_run / "runs.csv")
    t = store.tasks["push_pull"]
    expected = sum(len(s.per_seed or ()) for s in t.variants.values())
    assert len(pq) == len(csv) == expected > 0
    assert list(pq.columns) == list(csv.columns)
    assert list(pq.columns[:7]) == ["task", "constraint", "variant", "family", "train_seed", "episode",
                                    "channel_seed"] and pq.columns[-1] == "met"
    assert set(pq.family) == {"wired", "wireless", "fs", "ppdqn", "periodic"}
    s = t.variants["fs_ppdqn_sc"]
    mine = pq[pq.variant == "fs_ppdqn_sc"].sort_values(["episode", "channel_seed"])
    recs = sorted(s.per_seed or (), key=lambda x: (x.episode, x.seed))
    assert mine.load_reduction_pct.tolist() == [x["load_reduction_pct"] for x in recs]
    assert mine.met.tolist() == [constraint_met(x, s.constraint) for x in recs]
    assert pq[pq.variant == "wired"].met.isna().all() and pq[pq.variant == "wired"].train_seed.isna().all()
    assert csv.load_reduction_pct.tolist() == pytest.approx(pq.load_reduction_pct.tolist(), rel=1e-15)


def test_each_ablation_command_changes_one_setting_of_the_base_sweep(monkeypatch):
    """Every registered ablation's sweep command parses, and its config differs from the same command without
    the ablation's flags in exactly the setting it names; a store of the other split is refused."""
    from dataclasses import asdict  # noqa: PLC0415

    from gsc_replay import cli, cliopts  # noqa: PLC0415
    from gsc_replay.study.ablation import ABLATIONS, COMMON_FLAGS, sweep_command  # noqa: PLC0415
    from gsc_replay.study.sweep import SweepConfig  # noqa: PLC0415

    monkeypatch.chdir(REPO)

    def config(args):
        ctx = cli.main.commands["sweep"].make_context("sweep", list(args))
        return asdict(cliopts.build_config(SweepConfig, ctx, cli.SWEEP_PATHS, ctx.params["config_file"],
                                           check=cli.check_sweep_config))

    base = config(COMMON_FLAGS)
    assert base["train_seeds"] == 10 and [c["name"] for c in base["constraints"]] == ["relaxed"]
    expected = {"no-fs": ("actions", "no_fs"), "integral": ("lagrangian", "integral"),
                "paper-state": ("state", "paper"), "weight-average-off": ("weight_average", 0.0),
                "select-last": ("select", "last")}
    assert set(ABLATIONS) == set(expected)
    for name, (key, value) in expected.items():
        cmd = sweep_command(name)
        assert cmd[:2] == ["gsc-replay", "sweep"] and cmd[-2:] == ["--out", f"runs/ablation-{name}"]
        cfg = config(cmd[2:-2])
        diff = {k for k in base["ppdqn"] if base["ppdqn"][k] != cfg["ppdqn"][k]}
        assert diff == {key} and cfg["ppdqn"][key] == value, name
        assert {k: v for k, v in cfg.items() if k != "ppdqn"} == {k: v for k, v in base.items() if k != "ppdqn"}
        assert "--final" in sweep_command(name, final=True)


def test_an_ablation_of_the_other_split_is_refused(tiny_run):
    from gsc_replay.errors import GscError  # noqa: PLC0415
    from gsc_replay.results import ResultsStore  # noqa: PLC0415
    from gsc_replay.study.ablation import ablation_rows  # noqa: PLC0415

    d = json.loads((tiny_run / "results.json").read_text())
    split = d["protocol"]["evaluated_split"]
    d["protocol"]["evaluated_split"] = "test" if split == "validation" else "validation"
    with pytest.raises(GscError, match=f"evaluated on the {d['protocol']['evaluated_split']} split, the base store "
                                       f"on the {split} split"):
        ablation_rows(ResultsStore.load(tiny_run / "results.json"), {"other": ResultsStore.from_json(d)})


def test_the_ablation_table_reaches_the_report_and_a_stale_one_is_refused(tmp_path, tiny_run):
    """The ablation tool writes the table beside the base store; the report shows its rows (+2.5 points), and
    refuses the table once the store's results.json is another."""
    import shutil  # noqa: PLC0415

    from gsc_replay.study.ablation import main as ablation_main  # noqa: PLC0415
    from gsc_replay.study.report import write_report  # noqa: PLC0415

    base = tmp_path / "base"
    shutil.copytree(tiny_run, base)
    d = json.loads((base / "results.json").read_text())
    for v in d["tasks"]["push_pull"]["variants"].values():
        for x in v.get("per_seed", ()):
            x["load_reduction_pct"] += 2.5
    (tmp_path / "plus").mkdir()
    (tmp_path / "plus" / "results.json").write_text(json.dumps(d))
    assert ablation_main([str(base), f"integral={tmp_path / 'plus'}", "--json", str(base / "ablations.json"),
                          "--markdown", str(base / "ablations.md")]) == 0
    md = (base / "ablations.md").read_text()
    assert "| FS&PPDQN(SC) | integral multiplier update instead of PID | push_pull |" in md
    assert "+2.5 [+2.5, +2.5]" in md
    page = write_report(base, tmp_path / "rep").read_text()
    assert 'id="ablation-table"' in page and "+2.5 [+2.5, +2.5]" in page and 'href="../base/ablations.json"' in page
    r = CliRunner().invoke(main, ["report", str(tiny_run), "--report-dir", str(tmp_path / "plain")])
    assert r.exit_code == 0 and 'id="ablation-table"' not in (tmp_path / "plain" / "index.html").read_text()
    (base / "results.json").write_text((base / "results.json").read_text() + " ")
    r = CliRunner().invoke(main, ["report", str(base), "--report-dir", str(tmp_path / "rep2")])
    assert r.exit_code == 1 and "was made from another results.json" in r.output
    assert not (tmp_path / "rep2" / "index.html").exists()
