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
        "--eval-seeds", "2", "--max-slots", "1500", "--baselines", "none", "--jobs", "1"]


def run(out):
    return CliRunner().invoke(main, [*ARGS, "--out", str(out)])  # .output holds stdout and stderr


def test_sweep_store_tables_and_resume(tmp_path, monkeypatch):
    from gsc_replay.env import ReplayEnv  # noqa: PLC0415 - only this test watches the envs

    threads: list[int] = []
    init = ReplayEnv.__init__

    def watched(self, traj, rows, seeds, cfg):
        threads.append(cfg.threads)
        init(self, traj, rows, seeds, cfg)

    monkeypatch.setattr(ReplayEnv, "__init__", watched)
    out = tmp_path / "sweep"
    r = run(out)
    assert r.exit_code == 0, r.output
    # --jobs 1 runs the stages in the sweep's own process, with the twins on one thread as in a worker
    assert threads and set(threads) == {1}
    monkeypatch.undo()
    res = json.loads((out / "results.json").read_text())
    assert res["format_version"] == 1 and res["provenance"]["packages"]["torch"]
    t = res["tasks"]["push_pull"]
    assert set(t["variants"]) == {"wired", "wireless", "fs", "fs_ppdqn_sc", "fs_ppdqn_custom_0.01_0.02"}
    # without --final: the validation episode, under the evaluation channel seeds, and the store says so
    assert not t["disjoint_episodes"] and t["eval_episodes"] == ["push_pull_seed10.mcap"]
    assert res["protocol"]["evaluated_split"] == "validation"
    sc = t["variants"]["fs_ppdqn_sc"]
    assert sc["runs"] == 2 and len(sc["per_seed"]) == 2  # 1 validation episode x 2 channel seeds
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


def test_damaged_stage_files_are_redone_with_a_log_line(tmp_path):
    """Garbage in train.json, an eval file whose variants are a list and a checkpoint sidecar that is ``[]``:
    each stage is treated as unfinished, named in one log line, and redone; the results are the same as the
    first run's (before: tracebacks, or a task failed for good)."""
    out = tmp_path / "sweep"
    args = [*ARGS, "--constraints", "strict", "--max-slots", "600", "--jobs", "1", "--out", str(out)]
    r = CliRunner().invoke(main, args)  # in this process, so that every stage's log line is in the output
    assert r.exit_code == 0, r.output
    first = json.loads((out / "results.json").read_text())["tasks"]["push_pull"]["variants"]
    [stage] = (out / "stages").glob("train_*")
    [ev] = (out / "stages").glob("eval_*.json")
    (stage / "train.json").write_text("{not json")
    ev.write_text(json.dumps({"variants": [], "wall_s": 1.0}))
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert [x for x in r.output.splitlines() if "is damaged" in x] == [
        f"{stage / 'train.json'} is damaged (train.json is not valid JSON (line 1 column 2: Expecting property name "
        "enclosed in double quotes)); redoing its stage",
        f"{ev} is damaged (field {ev.name}/variants: expected an object of variant summaries); redoing its stage",
    ], r.output
    assert "training 1 episodes" in r.output and "evaluating on" in r.output
    assert json.loads((out / "results.json").read_text())["tasks"]["push_pull"]["variants"] == first
    (stage / "policy.pt.json").write_text("[]")
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert (f"{stage / 'policy.pt'} is damaged (checkpoint sidecar {stage / 'policy.pt.json'}: expected an "
            "object with a 'config' object, found list); redoing its stage") in r.output.splitlines()
    assert "training 1 episodes" in r.output


def test_stage_file_shapes_are_checked(tmp_path):
    from gsc_replay.results import CONSTRAINTS  # noqa: PLC0415 - only this test builds a config by hand
    from gsc_replay.study import sweep as S  # noqa: PLC0415

    logged: list[str] = []
    f = tmp_path / "curves.json"
    for text, why in (("{}", "field curves.json: expected a list of objects (one per training episode)"),
                      ("[1, 2]", "field curves.json: expected a list of objects (one per training episode)"),
                      (b"\xff\xfe", "curves.json is not UTF-8 text (byte 0xff at offset 0)")):
        f.write_bytes(text if isinstance(text, bytes) else text.encode())
        assert S._stage_json(f, S._check_curves, logged.append) is None
        assert logged.pop() == f"{f} is damaged ({why}); redoing its stage"
    t = tmp_path / "train.json"
    t.write_text(json.dumps({"wall_s": "fast", "final_lambdas": [], "train_episodes": [], "selection": None}))
    assert S._stage_json(t, S._check_train_info, logged.append) is None
    assert logged.pop() == (f"{t} is damaged (field train.json/wall_s: expected int or float, found str); "
                            "redoing its stage")
    cfg = S.SweepConfig(tasks=("push_pull",), constraints=(CONSTRAINTS["strict"],), dataset=BUNDLED_DATASET,
                        baselines=("periodic",))
    u = tmp_path / "tune.json"
    u.write_text(json.dumps({"wall_s": 1.0, "periodic": {"strict": {"value": "4"}}}))
    assert S._stage_json(u, S._tune_checker(cfg), logged.append) is None
    assert logged.pop().startswith(f"{u} is damaged (field tune.json/periodic/strict/value: ")


def test_a_second_sweep_into_a_locked_run_directory_is_refused(tmp_path):
    """Two sweeps into one directory: before, both ran and the last one won; now the second is refused at once
    with the holder's pid, and writes nothing."""
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom gsc_replay.fsutil import lock_dir\n"
                               f"with lock_dir({str(out)!r}, 'sweep'):\n    print('locked', flush=True)\n"
                               "    time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
        t0 = time.monotonic()
        r = run(out)
        assert r.exit_code == 1 and time.monotonic() - t0 < 30
        assert r.stderr == (f"error: {out} is being written by pid {holder.pid} (sweep); wait for it to finish (or "
                            "stop it) and run this sweep again\n")
        assert sorted(p.name for p in out.iterdir()) == [".gsc-replay.lock"]
    finally:
        holder.kill()
        holder.wait()


def test_sigterm_stops_a_parallel_sweep_and_its_workers_at_once(tmp_path):
    """Ctrl-C or SIGTERM ends a sweep whose stages run in worker processes now, not when the queue runs out."""
    out = tmp_path / "term"
    args = ["sweep", "--tasks", "push_pull,pick_place", "--constraints", "strict", "--episodes", "20",
            "--parallel", "1", "--train-seeds", "2", "--eval-seeds", "2", "--max-slots", "3000", "--baselines",
            "none", "--jobs", "2", "--dataset", str(BUNDLED_DATASET), "--out", str(out), "--report-dir",
            str(tmp_path / "rep")]
    proc = subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:  # wait until the workers train
        if "episode 1/20" in line:
            break
    kids = [int(x) for x in subprocess.run(["ps", "-o", "pid=", "--ppid", str(proc.pid)], check=False,
                                           capture_output=True, text=True).stdout.split()]
    assert len(kids) >= 2  # the two workers (and the pool's resource tracker)
    proc.send_signal(signal.SIGTERM)
    t = time.monotonic()
    rest = proc.communicate(timeout=60)[0]
    assert proc.returncode != 0 and time.monotonic() - t < 30
    assert "Traceback" not in rest and "interrupted" in rest
    # no worker of this sweep is left running, and no stage was finished by a worker after the signal
    def alive() -> list[str]:
        out = [subprocess.run(["ps", "-p", str(k), "-o", "stat=,args="], check=False, capture_output=True,
                              text=True).stdout.strip() for k in kids]
        return [o for o in out if o and not o.startswith("Z")]

    deadline = time.monotonic() + 20  # a busy machine may take a moment to reap them; a worker that trains on
    while alive() and time.monotonic() < deadline:  # would outlive this by minutes
        time.sleep(0.2)
    assert alive() == []
    assert not list((out / "stages").glob("train_*/train.json"))
