"""Sweeps and dataset builds on a real Ray cluster (``--executor ray``, :mod:`gsc_replay.executors`).

A head node is started here with ``ray start --head --num-cpus 2`` in a temporary directory of its own, and only
its processes (those whose command line names that directory, and their children) are stopped afterwards:
``ray stop`` would stop every Ray process on the machine. The sweeps are the tiny sweep below; each runs as a
``gsc-replay`` process of its own (a Ray driver), the local executor's run as in the other sweep tests. What is
checked: the cluster's ``results.json`` equals the local executor's on every number, with the same progress
lines; a worker killed (SIGKILL) in the middle of a training stage, found through Ray's state API, is survived
with the same results; a Ray started by the sweep itself (no ``--address``) gives them too; a recording on the
cluster writes the bytes of the local recorder; and bad input (Ray missing, an address that does not answer,
workers without the package, a run directory the workers cannot see) is one line before any stage.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import ray  # the cluster extra, which the README's test command installs
from click.testing import CliRunner
from ray.util.state import list_tasks

from gsc_replay.cli import main
from gsc_replay.errors import GscError
from gsc_replay.executors import ExecutorConfig, error_text, open_pool
from gsc_replay.seedset import parse_seed_set
from gsc_replay.study.compare import differences
from tests.conftest import REPO

SWEEP_ARGS = ["sweep", "--dataset", "datasets/bundled", "--tasks", "push_pull", "--constraints", "strict",
              "--episodes", "1", "--parallel", "2", "--train-seeds", "2", "--eval-seeds", "2", "--max-slots", "400",
              "--baselines", "periodic", "--study-seeds", "1", "--jobs", "2"]
"""Two training stages, a tuning stage and an evaluation: a few seconds each (``--out`` and ``--report-dir`` are
added per run)."""
RAY_BIN = Path(sys.executable).parent / "ray"
PROGRESS = re.compile(r"stages: (\d+/\d+) done, \d+ running, \d+ pending")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Cluster:
    address: str
    temp_dir: Path


def _start_cluster(dashboard: bool, mounts: tuple[Path, ...] = ()) -> Cluster:
    """A head node of 2 CPUs in a temporary directory of its own (short: Ray's socket paths must fit in 107
    characters); with ``mounts``, in a mount namespace of its own where each of them is an empty tmpfs (what a
    node that does not share those directories sees)."""
    temp = Path(tempfile.mkdtemp(prefix="gscray"))
    port = _free_port()
    cmd = [str(RAY_BIN), "start", "--head", "--num-cpus", "2", "--temp-dir", str(temp), "--port", str(port),
           "--ray-client-server-port", str(_free_port()),
           "--dashboard-agent-listen-port", str(_free_port()), "--disable-usage-stats",
           "--include-dashboard", "true" if dashboard else "false"]
    if dashboard:
        cmd += ["--dashboard-port", str(_free_port())]
    if mounts:
        script = " && ".join([*(f"mount -t tmpfs tmpfs {m}" for m in mounts), 'exec "$@"'])
        cmd = ["unshare", "--mount", "--propagation", "private", "--", "sh", "-c", script, "sh", *cmd]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    cluster = Cluster(f"127.0.0.1:{port}", temp)
    if r.returncode != 0:
        _stop_cluster(cluster)
        raise AssertionError(f"ray start failed: {r.stdout}\n{r.stderr}")
    return cluster


def _stop_cluster(cluster: Cluster) -> None:
    """SIGKILL the processes whose command line names the cluster's temporary directory or its GCS address (the
    Ray client server), and their children (the workers, whose command line Ray rewrites to ``ray::...``); no
    other Ray process on the machine."""
    gcs = re.compile(re.escape(":" + cluster.address.rpartition(":")[2]) + r"(?!\d)") if cluster.address else None
    parent: dict[int, int] = {}
    ours: set[int] = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmdline = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            parent[int(d.name)] = int((d / "stat").read_text().rpartition(")")[2].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if str(cluster.temp_dir) in cmdline or (gcs is not None and "ray" in cmdline and gcs.search(cmdline)):
            ours.add(int(d.name))
    grew = True
    while grew:
        kids = {p for p, pp in parent.items() if pp in ours} - ours
        grew = bool(kids)
        ours |= kids
    for pid in ours:
        with contextlib.suppress(ProcessLookupError):  # gone already
            os.kill(pid, signal.SIGKILL)
    shutil.rmtree(cluster.temp_dir, ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def auth_token() -> Iterator[None]:
    """The environment of this module's clusters, their drivers and the state API (the processes started here
    inherit it): one token for Ray's token authentication (on by default since Ray 2.61), and every node on the
    loopback address (one machine; Ray would otherwise put the head on this machine's network address)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
        mp.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # Ray's switch for single-node, loopback clusters
        # ... which this process read when it imported Ray: the state API resolves addresses with it
        mp.setattr(ray._private.ray_constants, "ENABLE_RAY_CLUSTER", False)
        yield


@pytest.fixture(scope="module")
def cluster(auth_token: None) -> Iterator[Cluster]:
    c = _start_cluster(dashboard=True)  # the dashboard serves the state API that finds a stage's worker
    try:
        yield c
    finally:
        _stop_cluster(c)


def _sweep(out: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """``gsc-replay sweep`` of :data:`SWEEP_ARGS` into ``out`` as a process of its own, from the repository
    (``env``: more environment variables)."""
    return subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", *SWEEP_ARGS,
                             "--out", str(out), "--report-dir", str(out.parent / f"{out.name}-report"), *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


def _finish(proc: subprocess.Popen[str], timeout_s: float = 300) -> str:
    """The process's stderr once it has exited 0."""
    stdout, stderr = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, stdout + stderr
    return stderr


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    """The tiny sweep with the local executor (2 processes): its results.json and its log."""
    out = tmp_path_factory.mktemp("local") / "run"
    stderr = _finish(_sweep(out))
    return json.loads((out / "results.json").read_text()), stderr


def test_a_sweep_on_the_cluster_gives_the_local_results_and_progress(cluster: Cluster, local_run: tuple[dict, str],
                                                                     tmp_path: Path) -> None:
    out = tmp_path / "run"
    stderr = _finish(_sweep(out, "--executor", "ray", "--address", cluster.address))
    local, local_log = local_run
    assert differences(local, json.loads((out / "results.json").read_text())) == []
    assert "in a Ray cluster of 2 CPUs" in stderr and "in 2 processes" in local_log
    # the same progress lines, stage for stage
    assert PROGRESS.findall(stderr) == PROGRESS.findall(local_log) == ["1/4", "2/4", "3/4", "4/4"]
    assert "redoing it here" not in stderr


def _running_stage(pid: int) -> str:
    """The task a Ray worker process is running now, from its title (``ray::<task name>``; ``ray::IDLE``)."""
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")[0].decode().removeprefix("ray::")
    except OSError:
        return ""


def test_a_worker_killed_mid_stage_is_survived(cluster: Cluster, local_run: tuple[dict, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _sweep(out, "--executor", "ray", "--address", cluster.address)
    killed = None
    deadline = time.monotonic() + 120
    try:
        while killed is None and time.monotonic() < deadline and proc.poll() is None:
            for t in list_tasks(address=cluster.address, filters=[("state", "=", "RUNNING")], timeout=10):
                # a training stage, and its worker still in it (the state API lags the workers by about 1 s)
                if t.name.startswith("train ") and t.worker_pid and _running_stage(t.worker_pid) == t.name:
                    os.kill(t.worker_pid, signal.SIGKILL)
                    killed = t.name
                    break
            else:
                time.sleep(0.05)
        assert killed is not None, "no training stage was seen running"
        stderr = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert differences(local_run[0], json.loads((out / "results.json").read_text())) == []
    # Ray ran the stage again (a second attempt of that task in this sweep's job); the sweep did not redo it itself
    job = next(t.job_id for t in list_tasks(address=cluster.address, filters=[("name", "=", killed)], timeout=10,
                                           limit=1000) if t.state == "FAILED")
    attempts = list_tasks(address=cluster.address, filters=[("name", "=", killed), ("job_id", "=", job)],
                          timeout=10, limit=1000)
    assert sorted((t.attempt_number, t.state) for t in attempts) == [(0, "FAILED"), (1, "FINISHED")]
    assert "redoing it here" not in stderr


def test_a_stage_that_raises_fails_once_with_its_own_error(cluster: Cluster, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Bad input (a GscError) is not retried: one attempt, and the caller gets the stage's own error."""
    monkeypatch.chdir(tmp_path)
    pool = open_pool(ExecutorConfig("ray", cluster.address), 1, out=tmp_path)
    try:
        fut = pool.submit(parse_seed_set, "3-1", name="bad seed set")
        with pytest.raises(GscError) as err:
            fut.result(timeout=120)
        assert error_text(err.value).startswith("ConfigError: bad seed set '3-1'")
    finally:
        pool.close()
    assert not ray.is_initialized()
    deadline = time.monotonic() + 30
    while True:  # the state API lags the workers by about a second
        attempts = [(t.attempt_number, t.state) for t in list_tasks(
            address=cluster.address, filters=[("name", "=", "bad seed set")], timeout=10)]
        if attempts == [(0, "FAILED")] or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert attempts == [(0, "FAILED")]


def test_a_local_ray_started_by_the_sweep_gives_the_same_results(local_run: tuple[dict, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    # the instance's session in a short directory of its own (Ray's RAY_TMPDIR), not the machine's /tmp/ray
    temp = Path(tempfile.mkdtemp(prefix="gscray"))
    try:
        stderr = _finish(_sweep(out, "--executor", "ray", env={"RAY_TMPDIR": str(temp)}))
        assert list((temp / "ray").glob("session_*"))  # Ray put its session there
    finally:
        _stop_cluster(Cluster("", temp))  # anything left that names the directory, and the directory
    assert "in a Ray cluster of 2 CPUs" in stderr  # --jobs 2
    assert differences(local_run[0], json.loads((out / "results.json").read_text())) == []


def test_a_recording_on_the_cluster_is_the_local_recorders_bytes(cluster: Cluster, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-c", "from gsc_replay.cli import main; main()", "dataset", "build",
                        "--out", str(out), "--tasks", "push_pull", "--seeds", "0", "--executor", "ray",
                        "--address", cluster.address], cwd=REPO, capture_output=True, text=True, timeout=300,
                       check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    want = {e["file"]: e["sha256"] for e in json.loads((REPO / "datasets/default/manifest.json").read_text())[
        "episodes"]}
    [entry] = json.loads((out / "manifest.json").read_text())["episodes"]
    assert entry["sha256"] == want["push_pull_seed0.mcap"]


def _one_line_error(output: str) -> str:
    """The one ``error: ...`` line of a command's output."""
    lines = [line for line in output.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, output
    return lines[0]


def test_without_ray_installed_the_ray_executor_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch,
                                                                      tmp_path: Path) -> None:
    monkeypatch.chdir(REPO)
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as it does without the package
    r = CliRunner().invoke(main, [*SWEEP_ARGS, "--out", str(tmp_path / "run"), "--executor", "ray"])
    assert r.exit_code == 1
    assert _one_line_error(r.output) == ("error: --executor ray needs Ray, which is not installed: "
                                           "pip install 'gsc-replay[cluster]'")
    assert not list((tmp_path / "run").glob("stages/*"))


def test_an_address_that_does_not_answer_is_one_line_and_quick(monkeypatch: pytest.MonkeyPatch,
                                                               tmp_path: Path) -> None:
    monkeypatch.chdir(REPO)
    t0 = time.monotonic()
    r = CliRunner().invoke(main, [*SWEEP_ARGS, "--out", str(tmp_path / "run"), "--executor", "ray",
                                  "--address", f"127.0.0.1:{_free_port()}"])
    assert r.exit_code == 1 and time.monotonic() - t0 < 15
    assert "cannot reach the Ray cluster at 127.0.0.1:" in _one_line_error(r.output)
    assert not list((tmp_path / "run").glob("stages/*"))
    r = CliRunner().invoke(main, [*SWEEP_ARGS, "--out", str(tmp_path / "run"), "--address", "auto"])
    assert r.exit_code == 2 and "--address is the Ray cluster's address: give it with --executor ray" in r.output
    assert not ray.is_initialized()


@pytest.fixture(scope="module")
def blind_clusters(auth_token: None) -> Iterator[tuple[Cluster, Cluster, Path]]:
    """Two clusters whose workers do not see what this process sees: one without the package (an empty tmpfs
    over its source), one without a directory (an empty tmpfs over it); and that directory."""
    hidden = Path(tempfile.mkdtemp(prefix="gschidden"))
    made: list[Cluster] = []
    try:
        made.append(_start_cluster(dashboard=False, mounts=(REPO / "gsc_replay",)))
        made.append(_start_cluster(dashboard=False, mounts=(hidden,)))
        yield made[0], made[1], hidden
    finally:
        for c in made:
            _stop_cluster(c)
        shutil.rmtree(hidden, ignore_errors=True)


def test_workers_without_the_package_are_one_line_before_any_stage(blind_clusters: tuple[Cluster, Cluster, Path],
                                                                  tmp_path: Path) -> None:
    no_package, _, _ = blind_clusters
    proc = _sweep(tmp_path / "run", "--executor", "ray", "--address", no_package.address)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1
    line = _one_line_error(stderr)
    assert "cannot import the package" in line and "install it on every node" in line
    assert not list((tmp_path / "run").glob("stages/*"))


def test_a_run_directory_the_workers_cannot_see_is_one_line_before_any_stage(
        blind_clusters: tuple[Cluster, Cluster, Path]) -> None:
    _, blind, hidden = blind_clusters
    out = hidden / "run"
    proc = _sweep(out, "--executor", "ray", "--address", blind.address)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1
    line = _one_line_error(stderr)
    assert f"do not see {out / 'stages'} as this machine does" in line
    assert "filesystem every node mounts at the same path" in line
    assert not list(out.glob("stages/*")) and not (out / "stages" / ".gsc-replay-probe").exists()
