"""Hostile outputs: an output writes into what it names and never over what it must not (a link, a device, a
FIFO, another run's store), a path read from a stored file stays inside its run directory, a killed writer's
temporaries go on the next run, and a report is replaced whole or not at all."""

from __future__ import annotations

import errno
import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.replay import ReplayConfig
from gsc_replay.results import ResultsStore
from tests.conftest import BUNDLED_DATASET, REPO

LOG = REPO / "datasets" / "default" / "push_pull_seed0.mcap"
TINY_SWEEP = ["--tasks", "push_pull", "--constraints", "strict", "--episodes", "1", "--parallel", "1",
              "--train-seeds", "1", "--eval-seeds", "1", "--max-slots", "400", "--baselines", "none", "--jobs", "1",
              "--dataset", str(BUNDLED_DATASET)]


def _device(path):
    """A character device node like /dev/null (1, 3) at ``path``, or a skip where mknod is not allowed."""
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except OSError as exc:
        pytest.skip(f"cannot make a device node here ({exc.strerror})")
    return path


def test_a_device_a_fifo_or_a_symlink_as_an_output_is_refused_even_with_force(tmp_path, monkeypatch):
    """``--out /dev/null --force`` as root replaced /dev/null with a regular file (the output was renamed over
    it); a symlinked output was replaced by a file instead of written through."""
    ran = []
    monkeypatch.setattr("gsc_replay.study.replay_io.load_trajectory", lambda *a, **k: ran.append(1))
    target = tmp_path / "target.json"
    target.write_text("keep")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    dev = _device(tmp_path / "null")
    cases = {link: f"a symlink (to {target})", fifo: "a FIFO", dev: "a device"}
    for out, kind in cases.items():
        for flag in ("--out", "--trace-out", "--mcap-out"):
            r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", flag, str(out), "--force"])
            assert r.exit_code == 1, (flag, out, r.output)
            assert r.stderr == (f"error: cannot write {out}: it is {kind}, and an output replaces what it names; "
                                "give the path of a regular file or a new one\n")
    assert ran == []  # refused before the log was read
    assert link.is_symlink() and target.read_text() == "keep"
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and stat.S_ISCHR(os.lstat(dev).st_mode)
    pytest.importorskip("pybullet")
    t0 = time.monotonic()
    r = CliRunner().invoke(main, ["record", "--task", "push_pull", "--out", str(link), "--force"])
    assert r.exit_code == 1 and r.stderr.startswith(f"error: cannot write {link}: it is a symlink"), r.output
    assert time.monotonic() - t0 < 5 and link.is_symlink()  # refused before the recording


def test_atomic_write_refuses_a_link_or_a_device_in_place_of_its_target(tmp_path):
    from gsc_replay.errors import OutputWriteError  # noqa: PLC0415
    from gsc_replay.fsutil import atomic_write  # noqa: PLC0415

    target = tmp_path / "t"
    target.write_text("keep")
    (tmp_path / "l").symlink_to(target)
    for out in (tmp_path / "l", _device(tmp_path / "null")):
        with pytest.raises(OutputWriteError, match="an output replaces what it names"):
            atomic_write(out, lambda f: f.write(b"x"))
    assert target.read_text() == "keep" and stat.S_ISCHR(os.lstat(tmp_path / "null").st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l", "null", "t"]  # no temporary left


def _run_dir(path):
    """A results store of a sweep with no task (evaluate reads its replay settings, then refuses or goes on)."""
    path.mkdir(parents=True)
    store = ResultsStore(config={"replay": ReplayConfig().as_dict(), "eval_seeds": [0]}, provenance={}, wall_s={},
                         tasks={})
    (path / "results.json").write_text(store.dumps())
    return path


def test_evaluate_refuses_to_replace_another_store_without_force(tmp_path):
    run = _run_dir(tmp_path / "run")
    out = tmp_path / "ev"
    out.mkdir()
    for name in ("results.json", "results.md", "results.csv"):
        (out / name).write_text(f"another run's {name}")
    r = CliRunner().invoke(main, ["evaluate", str(run), str(LOG), "--out", str(out)])
    assert r.exit_code == 1
    assert r.stderr == (f"error: {out} already holds a results store ({out / 'results.json'}); pass --force to "
                        "replace it, or give another --out\n")
    assert [(out / n).read_text() for n in ("results.json", "results.md", "results.csv")] == [
        f"another run's {n}" for n in ("results.json", "results.md", "results.csv")]
    # with --force the check passes (and the empty run is refused for what it is)
    r = CliRunner().invoke(main, ["evaluate", str(run), str(LOG), "--out", str(out), "--force"])
    assert r.exit_code == 1 and "no policies for task 'push_pull'" in r.stderr, r.stderr


def test_a_stage_named_outside_the_run_directory_is_refused(tmp_path):
    """A training stage ``../../elsewhere`` in results.json: before, evaluate loaded that checkpoint (and blocked
    for good when it was a FIFO)."""
    pytest.importorskip("torch")
    from gsc_replay.errors import GscError  # noqa: PLC0415
    from gsc_replay.policies import ppdqn as P  # noqa: PLC0415
    from gsc_replay.results import CONSTRAINTS, TaskResult, TraceRef, TrainingRecord, VariantSummary  # noqa: PLC0415
    from gsc_replay.study.evaluate import policies_of  # noqa: PLC0415

    run = tmp_path / "a" / "run"
    (run / "stages").mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere"
    P.save_checkpoint(elsewhere / "policy.pt", P.make_network(P.PPDQNConfig()),
                      {"task": "push_pull", "config": P.PPDQNConfig().as_dict()})
    (run / "stages" / "linked").symlink_to(elsewhere)
    for stage in ("../../../elsewhere", str(elsewhere), "linked"):
        rec = TrainingRecord(constraint="strict", stage=stage, curves=[], wall_s=0.0, final_lambdas=[],
                             train_episodes=[], selection=None, variant="fs_ppdqn_sc")
        t = TaskResult(variants={"fs_ppdqn_sc": VariantSummary(constraint=CONSTRAINTS["strict"])},
                       training={"fs_ppdqn_sc": rec}, trace=TraceRef("stages/t.npz", "e.mcap", 0), logs=[],
                       train_episodes=[], eval_episodes=[], disjoint_episodes=True)
        with pytest.raises(GscError) as exc:
            policies_of(run, t, "push_pull")
        assert str(exc.value) == (f"{run / 'results.json'}: training stage {stage!r} lies outside {run / 'stages'}; "
                                  "a stored file names its paths relative to its run directory")


def test_a_symlinked_stages_directory_is_refused(tmp_path):
    """A run directory whose stages/ links elsewhere: before, the sweep wrote its stages there."""
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    run = tmp_path / "run"
    run.mkdir()
    (run / "stages").symlink_to(elsewhere)
    r = CliRunner().invoke(main, ["sweep", *TINY_SWEEP, "--out", str(run), "--report-dir", str(tmp_path / "rep")])
    assert r.exit_code == 1, r.output
    assert r.stderr == (f"error: {run / 'stages'} is a symlink (to {elsewhere}); a run's stages/ must be a directory "
                        f"inside {run}, so that nothing is written outside it: remove the link (or move what it "
                        "points to there)\n")
    assert list(elsewhere.iterdir()) == [] and not (run / "results.json").exists()


def _aged(path, seconds=3600):
    path.write_bytes(b"partial")
    os.utime(path, (time.time() - seconds, time.time() - seconds))
    return path


def test_a_killed_writers_temporaries_go_on_the_next_run_of_that_output(tmp_path):
    """A SIGKILLed ``--mcap-out`` left ``.replay.mcap.XXXXXXXX.tmp``, which no later run removed."""
    out = tmp_path / "replay.mcap"
    stale = _aged(tmp_path / ".replay.mcap.k2j4h5g6.tmp")
    fresh = tmp_path / ".replay.mcap.zzzzzzzz.tmp"  # a live writer's, seconds old
    fresh.write_bytes(b"partial")
    other = _aged(tmp_path / ".other.mcap.a1b2c3d4.tmp")  # another output's: its own next run removes it
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--variant", "wired", "--max-slots", "100",
                                  "--mcap-out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.is_file() and not stale.exists() and fresh.exists() and other.exists()


def _fail_fsync_after(monkeypatch, n):
    """The (n+1)-th fsync and every later one fail as on a full disk."""
    calls = []
    real = os.fsync

    def fsync(fd):
        calls.append(fd)
        if len(calls) > n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)
    monkeypatch.setattr("gsc_replay.fsutil.os.fsync", fsync)


def test_a_report_on_a_full_disk_leaves_the_old_report_or_none(tmp_path, monkeypatch):
    """Before: the tables were renamed into place and then index.html failed, leaving tables without (or with
    another run's) page."""
    run = _run_dir(tmp_path / "run")
    rep = tmp_path / "rep"
    _fail_fsync_after(monkeypatch, 2)  # episodes.html and tables.md are written, tables.csv and index.html are not
    r = CliRunner().invoke(main, ["report", str(run), "--out", str(rep)])
    assert r.exit_code == 1 and "No space left on device; nothing was written under that name" in r.stderr
    assert list(rep.iterdir()) == []
    monkeypatch.undo()
    r = CliRunner().invoke(main, ["report", str(run), "--out", str(rep)])
    assert r.exit_code == 0, r.output
    before = {p.name: p.read_bytes() for p in rep.iterdir()}
    assert sorted(before) == ["episodes.html", "index.html", "tables.csv", "tables.md"]
    store = json.loads((run / "results.json").read_text())
    store["provenance"] = {"git_revision": "another"}
    (run / "results.json").write_text(json.dumps(store))
    _fail_fsync_after(monkeypatch, 2)
    r = CliRunner().invoke(main, ["report", str(run), "--out", str(rep)])
    assert r.exit_code == 1
    assert {p.name: p.read_bytes() for p in rep.iterdir()} == before  # the old report, whole


# --- a sweep's workers die with it, and a killed sweep's live workers keep its directory locked ----------------

def _workers_of(pid):
    """The pool workers (spawned ``multiprocessing.spawn`` interpreters) among ``pid``'s children (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            ppid = int((d / "stat").read_text().rpartition(")")[2].split()[1])
            if ppid == pid and b"spawn_main" in (d / "cmdline").read_bytes():
                out.append(int(d.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _running(pid):
    state = subprocess.run(["ps", "-p", str(pid), "-o", "stat="], capture_output=True, text=True, check=False)
    return state.stdout.strip() not in ("", "Z")


def test_a_sigkilled_sweeps_workers_die_with_it(tmp_path):
    """Before: the workers of a SIGKILLed sweep went on training (and writing stages) without the lock, beside a
    resumed sweep that took it."""
    out = tmp_path / "run"
    args = ["sweep", "--tasks", "push_pull,pick_place", "--constraints", "strict", "--episodes", "20",
            "--parallel", "1", "--train-seeds", "2", "--eval-seeds", "1", "--max-slots", "3000", "--baselines",
            "none", "--jobs", "2", "--dataset", str(BUNDLED_DATASET), "--out", str(out), "--report-dir",
            str(tmp_path / "rep")]
    proc = subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:  # the workers train
        if "episode 1/20" in line:
            break
    workers = _workers_of(proc.pid)
    assert len(workers) == 2, workers
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.monotonic() + 5
    while any(_running(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert [w for w in workers if _running(w)] == []
    assert not list((out / "stages").glob("train_*/train.json"))  # no stage finished after the kill


def test_a_lock_naming_live_workers_of_a_killed_holder_is_refused(tmp_path):
    """A lock file whose holder is gone but names a worker that still runs (the workers of a SIGKILLed sweep, in
    the moment before they end, or where they cannot be made to): before, a new sweep took the lock."""
    from gsc_replay.errors import LockedError  # noqa: PLC0415
    from gsc_replay.fsutil import LOCK_NAME, lock_dir  # noqa: PLC0415

    def process_id(pid):  # pid:start time, as the lock file names a worker
        return f"{pid}:{Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()[19]}"

    d = tmp_path / "run"
    d.mkdir()
    worker = subprocess.Popen(["sleep", "60"])
    try:
        (d / LOCK_NAME).write_text(f"pid 4194000 (sweep)\nworkers {process_id(worker.pid)}\n")
        with pytest.raises(LockedError) as exc, lock_dir(d, "sweep"):
            pass
        assert str(exc.value) == (f"{d} is still being written by worker processes {worker.pid} of pid 4194000 "
                                  f"(sweep), which was stopped; wait for them to end (or stop them: kill "
                                  f"{worker.pid}) and run this sweep again")
        r = CliRunner().invoke(main, ["sweep", *TINY_SWEEP, "--out", str(d), "--report-dir", str(tmp_path / "rep")])
        assert r.exit_code == 1 and r.stderr == f"error: {exc.value}\n", r.output
        # the same pid with another start time is another process (the pid was reused): not a worker
        (d / LOCK_NAME).write_text(f"pid 4194000 (sweep)\nworkers {worker.pid}:1\n")
        with lock_dir(d, "sweep"):
            pass
        ended = process_id(worker.pid)
    finally:
        worker.kill()
        worker.wait()
    (d / LOCK_NAME).write_text(f"pid 4194000 (sweep)\nworkers {ended}\n")
    with lock_dir(d, "sweep"):  # the worker has ended: the directory is free
        assert (d / LOCK_NAME).read_text() == f"pid {os.getpid()} (sweep)\n"


def test_a_pool_names_its_workers_in_the_lock_it_runs_under(tmp_path):
    from gsc_replay.executors import WorkerPool  # noqa: PLC0415
    from gsc_replay.fsutil import LOCK_NAME, lock_dir, process_id  # noqa: PLC0415

    with lock_dir(tmp_path, "dataset build"), WorkerPool(2) as pool:
        assert pool.submit(os.getpid).result() != os.getpid()
        pids = pool.worker_pids()
        lines = (tmp_path / LOCK_NAME).read_text().splitlines()
        assert lines[0] == f"pid {os.getpid()} (dataset build)"
        assert sorted(lines[1].split()[1:]) == sorted(process_id(p) for p in pids) and pids
