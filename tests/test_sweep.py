"""The sweep: results store layout, tables, reuse of finished stages and resume after an interruption."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.study.sweep import tables
from tests.conftest import BUNDLED_DATASET

ARGS = ["sweep", "--dataset", str(BUNDLED_DATASET), "--tasks", "push_pull", "--constraints", "strict,0.01:0.02",
        "--episodes", "1", "--parallel", "1", "--train-seeds", "1",
        "--eval-seeds", "2", "--max-slots", "1500", "--baselines", "none"]


def run(out):
    return CliRunner().invoke(main, [*ARGS, "--out", str(out)])  # .output holds stdout and stderr


def test_sweep_store_tables_and_resume(tmp_path):
    out = tmp_path / "sweep"
    r = run(out)
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    assert res["format_version"] == 1 and res["provenance"]["packages"]["torch"]
    t = res["tasks"]["push_pull"]
    assert set(t["variants"]) == {"wired", "wireless", "fs", "fs_ppdqn_sc", "fs_ppdqn_custom_0.01_0.02"}
    assert t["disjoint_episodes"] and t["eval_episodes"] == ["push_pull_seed12.mcap"]
    sc = t["variants"]["fs_ppdqn_sc"]
    assert sc["runs"] == 2 and len(sc["per_seed"]) == 2  # 1 test episode x 2 channel seeds
    met = [x["angle_error_increase_pct"] <= 0.002 and x["velocity_error_increase_pct"] <= 0.005 for x in sc["per_seed"]]
    assert sc["constraint_met_fraction"] == sum(met) / 2
    assert len(t["training"]["fs_ppdqn_sc"]["curves"]) == 1
    md = (out / "results.md").read_text()
    assert "| FS&PPDQN(SC) |" in md and md == tables(res)[0]
    assert (out / "results.csv").read_text().splitlines()[0].startswith("task,method,Cumulative load (B)")

    # a re-run reuses everything
    r2 = run(out)
    assert r2.exit_code == 0 and "training 1 episodes" not in _err(r2) and "evaluation reused" in _err(r2)
    # an interrupted run (evaluation missing) redoes only the evaluation
    for p in (out / "stages").glob("eval_*.json"):
        p.unlink()
    r3 = run(out)
    assert r3.exit_code == 0 and "trained policy reused" in _err(r3) and "evaluating on" in _err(r3)
    assert json.loads((out / "results.json").read_text())["tasks"]["push_pull"]["variants"]["fs"] == t["variants"]["fs"]
    # another training seed is another stage, recorded in the config
    r4 = CliRunner().invoke(main, [*ARGS, "--constraints", "strict", "--train-seed", "3", "--out", str(out)])
    assert r4.exit_code == 0 and "training 1 episodes" in _err(r4)
    assert json.loads((out / "results.json").read_text())["config"]["ppdqn"]["seed"] == 3


def _err(r):
    return r.output


def test_sweep_bad_input(tmp_path):
    r = CliRunner().invoke(main, ["sweep", "--tasks", "stack", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "unknown task 'stack'" in r.output
    r = CliRunner().invoke(main, ["sweep", "--constraints", "tight", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "constraint 'tight' is not" in r.output
    r = CliRunner().invoke(main, ["sweep", "--dataset", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "has no manifest.json" in r.output
    r = CliRunner().invoke(main, ["sweep", "--pareto", "--pareto-scales", "0.5,0", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "'--pareto-scales': value '0' is out of range; it must be in (0, 1000]" in r.output
    r = CliRunner().invoke(main, ["sweep", "--test-dataset", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "has no manifest.json" in r.output and "Traceback" not in r.output


def test_a_killed_sweep_resumes_without_corrupt_files(tmp_path):
    """SIGKILL a live sweep once its first stage is written; the re-run reuses that stage and finishes."""
    import torch  # noqa: PLC0415 - heavy (torch); only this test needs it

    out = tmp_path / "killed"
    args = ["sweep", "--tasks", "push_pull", "--constraints", "strict,relaxed", "--episodes", "2", "--parallel", "1",
            "--train-seeds", "1", "--eval-seeds", "2", "--max-slots", "800", "--baselines", "none", "--jobs", "1",
            "--out", str(out), "--report-dir", str(tmp_path / "rep")]
    proc = subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list(out.glob("stages/train_*/train.json")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = list(out.glob("stages/train_*/train.json"))
    assert len(done) == 1 and not (out / "results.json").exists()
    # every file under its final name is whole
    for f in out.rglob("*.json"):
        if not f.name.startswith("."):
            json.loads(f.read_text())
    for f in out.rglob("policy.pt"):
        torch.load(f, weights_only=True)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert r.output.count("trained policy reused") == 1 and r.output.count("training 2 episodes") == 1
    res = json.loads((out / "results.json").read_text())
    assert set(res["tasks"]["push_pull"]["variants"]) >= {"fs_ppdqn_sc", "fs_ppdqn_rc"}
