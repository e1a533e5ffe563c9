"""``gsc-replay evaluate``: a sweep's policies on other logs, a joints-only robot bag among them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.results import ResultsStore
from tests.conftest import BUNDLED_DATASET, REPO
from tests.fixtures.robot_logs import smooth_motion, write_rosbag2

PANDA = [f"panda_joint{i}" for i in range(1, 8)]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny sweep with two training seeds and one tuned baseline (about 20 s)."""
    out = tmp_path_factory.mktemp("evaluate") / "run"
    r = CliRunner().invoke(main, ["sweep", "--dataset", str(BUNDLED_DATASET), "--tasks", "push_pull",
                                  "--constraints", "strict", "--episodes", "1", "--parallel", "1",
                                  "--train-seeds", "2", "--eval-seeds", "2", "--max-slots", "400",
                                  "--baselines", "periodic", "--jobs", "1", "--out", str(out),
                                  "--report-dir", str(out.parent / "rep")])
    assert r.exit_code == 0, r.output
    return out


def _robot_bag(path: Path, n: int = 600, names: list[str] = PANDA) -> Path:
    t = np.arange(n) * 1e-3
    q = smooth_motion(t, len(names), seed=4)
    return write_rosbag2(path, (1_700_000_000_000_000_000 + np.arange(n) * 1_000_000).astype(np.int64), names, q,
                         velocity=np.gradient(q, t, axis=0))


def test_evaluate_on_the_sweeps_own_evaluated_episode_reproduces_its_figures(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "ev"
    r = CliRunner().invoke(main, ["evaluate", str(run_dir), str(REPO / "datasets/default/push_pull_seed10.mcap"),
                                  "--max-slots", "400", "--out", str(out), "--report-dir", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    sweep = ResultsStore.load(run_dir / "results.json").tasks["push_pull"]
    ev = ResultsStore.load(out / "results.json").tasks["push_pull"]
    # the same episode, seeds, settings and policies: the same numbers as the sweep's own evaluation
    for v in ("wired", "wireless", "fs", "fs_ppdqn_sc", "fs_periodic_sc"):
        assert ev.variants[v].mean == sweep.variants[v].mean, v
    assert [s.train_seed for s in ev.variants["fs_ppdqn_sc"].train_seeds] == [0, 1]
    assert ev.variants["fs_ppdqn_sc"].paired == sweep.variants["fs_ppdqn_sc"].paired
    assert (tmp_path / "rep" / "index.html").exists()


def test_evaluate_on_a_joints_only_robot_bag(run_dir: Path, tmp_path: Path) -> None:
    bag = _robot_bag(tmp_path / "robot_bag")
    out = tmp_path / "ev"
    r = CliRunner().invoke(main, ["evaluate", str(run_dir), str(bag), "--eval-seeds", "3", "--out", str(out),
                                  "--report-dir", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    t = res["tasks"]["push_pull"]
    # no FS row: the bag has no gripper or force topics; every policy gates the joint-state message alone
    assert "fs" not in t["variants"] and {"wired", "wireless", "fs_ppdqn_sc", "fs_periodic_sc"} <= set(t["variants"])
    assert "joint states alone" in (out / "results.md").read_text()
    sc = t["variants"]["fs_ppdqn_sc"]
    assert sc["runs"] == 2 * 3 and {x["train_seed"] for x in sc["per_seed"]} == {0, 1}
    assert t["eval_episodes"] == ["robot_bag"] and res["config"]["evaluated_run"] == str(run_dir)
    # a joint-state message is what Wireless sends every slot: its load is the full message's
    wl = t["variants"]["wireless"]
    assert wl["packets_sent"] == 600 and wl["load_reduction_pct"] == 0
    assert t["variants"]["wired"]["mean_angle_error"] <= wl["mean_angle_error"]


@pytest.mark.parametrize("case", ["no_run", "no_policies", "other_robot", "too_few_joints", "out_is_run"])
def test_evaluate_bad_input_is_one_line_and_writes_nothing(run_dir: Path, tmp_path: Path, case: str) -> None:
    out = tmp_path / "ev"
    run, log = run_dir, REPO / "datasets/default/push_pull_seed12.mcap"
    if case == "no_run":
        run = tmp_path / "nothing"
        run.mkdir()
    elif case == "no_policies":
        run = tmp_path / "failed"
        run.mkdir()
        store = json.loads((run_dir / "results.json").read_text())
        store["tasks"] = {"push_pull": {"error": "it failed"}}
        (run / "results.json").write_text(json.dumps(store))
    elif case == "other_robot":
        log = _robot_bag(tmp_path / "ur5", names=[f"ur5_joint{i}" for i in range(1, 7)])
    elif case == "too_few_joints":
        log = _robot_bag(tmp_path / "five", names=PANDA[:5])
    else:
        out = run_dir
    before = sorted(p.name for p in run_dir.iterdir())
    r = CliRunner().invoke(main, ["evaluate", str(run), str(log), "--eval-seeds", "1", "--out", str(out)])
    assert r.exit_code != 0
    msg = r.output.strip()
    assert "Traceback" not in msg and len(msg.splitlines()) == 1, msg
    assert {"no_run": "not a sweep's run directory", "no_policies": "no policies for task",
            "other_robot": "ur5_joint", "too_few_joints": "no joint6",
            "out_is_run": "is the run directory itself"}[case] in msg, msg
    assert not (out / "results.json").exists() or case == "out_is_run"
    assert sorted(p.name for p in run_dir.iterdir()) == before
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.mark.parametrize("which", ["--out", "--report-dir"])
def test_evaluate_refuses_an_unwritable_output_before_any_replay(run_dir: Path, tmp_path: Path, which: str) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    args = ["--out", str(tmp_path / "ev"), "--report-dir", str(tmp_path / "rep")]
    args[args.index(which) + 1] = str(blocker / "below")  # a directory under a regular file
    r = CliRunner().invoke(main, ["evaluate", str(run_dir), str(REPO / "datasets/default/push_pull_seed10.mcap"),
                                  "--eval-seeds", "1", *args])
    assert r.exit_code != 0 and len(r.output.strip().splitlines()) == 1, r.output
    assert "below" in r.output and "evaluating" not in r.output  # refused before the replay started
    assert not (tmp_path / "ev" / "results.json").exists()


def test_train_refuses_an_unwritable_output_before_training(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    r = CliRunner().invoke(main, ["train", "--task", "push_pull", "--dataset", str(BUNDLED_DATASET),
                                  "--episodes", "1", "--out", str(blocker / "below")])
    assert r.exit_code != 0 and len(r.output.strip().splitlines()) == 1, r.output
    assert "below" in r.output and "episode" not in r.output
