"""Hostile input (first cases): special files are refused at once, an output never destroys an input, and a
command that cannot write its outputs says so before it spends any time."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from tests.conftest import REPO
from tests.fixtures import mcap_mutants as M

LOG = REPO / "datasets" / "default" / "push_pull_seed0.mcap"


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("command", ["inspect", "replay"])
def test_a_fifo_is_refused_at_once(tmp_path, command):
    fifo = tmp_path / "log.mcap"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    # a fresh interpreter with a timeout: a reader that opened the FIFO would block here forever
    r = subprocess.run([sys.executable, "-c", "from gsc_replay.cli import main; main()", command, str(fifo)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines() == [f"error: {fifo} is a FIFO, not a log; give a regular .mcap, .bag or "
                                             ".db3 file or a bag directory"]
    assert "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 60


def test_an_output_that_is_the_log_is_refused_and_the_log_kept(tmp_path):
    log = tmp_path / "log.mcap"
    log.write_bytes(LOG.read_bytes())
    before = _sha(log)
    for flag in ("--out", "--trace-out"):
        r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", flag, str(log), "--force"])
        assert r.exit_code == 1
        assert r.output.strip() == (f"error: output {log} would overwrite the input {log.resolve()}; "
                                    "give another output path")
        assert _sha(log) == before


def test_two_outputs_to_one_path_are_refused(tmp_path):
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--out", str(out), "--trace-out", str(out)])
    assert r.exit_code == 1
    assert r.output.strip() == f"error: two outputs go to {out}; give each output its own path"
    assert not out.exists()


def test_an_unwritable_output_is_refused_before_the_replay(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    ran = []
    monkeypatch.setattr("gsc_replay.study.replay_io.load_trajectory", lambda *a, **k: ran.append(1))
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--out", str(blocker / "out.json")])
    assert r.exit_code == 1
    assert r.output.strip() == f"error: cannot write {blocker / 'out.json'}: {blocker} is a file, not a directory"
    assert ran == []  # refused before the log was even read


def test_sigterm_is_handled_as_an_interrupt(tmp_path):
    """SIGTERM during a 48-episode build (about 45 s): one error line, exit 1, no temporary file left behind,
    every episode file already there whole (it reads back), and a manifest of the finished ones."""
    pytest.importorskip("pybullet")
    from gsc_replay.logs.mcap_reader import read_joint_states  # noqa: PLC0415 - only this test reads the files

    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-c", "from gsc_replay.cli import main; main()", "dataset", "build",
                             "--out", str(out), "--seeds", "0-15", "--jobs", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "manifest.json").exists() and time.monotonic() < deadline:  # the first episode has landed
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert err.strip().splitlines() == ["error: interrupted; nothing was written under the output name"]
    names = sorted(p.name for p in out.iterdir())
    episodes = [n for n in names if n.endswith(".mcap")]
    # no temporary file; the lock file stays (removing it would race a second build)
    assert episodes and names == sorted([*episodes, ".gsc-replay.lock", "manifest.json"]), names
    for n in episodes:
        assert read_joint_states(out / n).position.shape[1] == 9
    # the manifest, written as each episode landed, lists whole files only: a re-run resumes from it
    listed = [e["file"] for e in json.loads((out / "manifest.json").read_text())["episodes"]]
    assert listed and set(listed) <= set(episodes)


def test_a_policy_without_the_fs_variant_replays(tmp_path):
    """``--variant wired --policy periodic=4``: the policy gates FS's messages; the report has no FS row to
    quote anomalies from, and says the rest (it raised KeyError: 'fs' after the whole replay)."""
    log = REPO / "datasets" / "default" / "push_pull_seed0.mcap"
    r = CliRunner().invoke(main, ["replay", str(log), "--variant", "wired", "--policy", "periodic=4", "--seeds", "0"])
    assert r.exit_code == 0, r.output
    assert "FS: v_th" in r.output and "anomalies" not in r.output
    assert "fs_periodic@4" in r.output and "Wired" in r.output


# --- outputs: checked before the work, I/O errors in one line, nothing partial under a final name ---------------

def test_an_output_under_proc_is_refused_before_the_replay(tmp_path, monkeypatch):
    """Root passes ``os.access`` on /proc (and on a read-only mount); creating a file there is the real test.
    Before, the replay ran to its end and then failed with a FileNotFoundError traceback."""
    ran = []
    monkeypatch.setattr("gsc_replay.study.replay_io.load_trajectory", lambda *a, **k: ran.append(1))
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--out", "/proc/out.json"])
    assert r.exit_code == 1
    assert re.fullmatch(r"error: cannot write /proc/out\.json: [A-Za-z ]+ in /proc\n", r.stderr), r.stderr
    assert ran == []
    r = CliRunner().invoke(main, ["record", "--task", "push_pull", "--out", "/proc/x.mcap"])
    assert r.exit_code == 1 and re.fullmatch(r"error: cannot write /proc/x\.mcap: [A-Za-z ]+ in /proc\n", r.stderr)


def _disk_full(monkeypatch):
    """Every fsync fails as on a full disk (a tmpfs of a few kB does the same; mounting one needs root)."""
    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr("gsc_replay.fsutil.os.fsync", fsync)


def test_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    _disk_full(monkeypatch)
    out = tmp_path / "r.json"
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--variant", "wired", "--out", str(out)])
    assert r.exit_code == 1
    assert r.stderr == (f"error: cannot write {out}: No space left on device; nothing was written under that "
                        "name\n")
    assert list(tmp_path.iterdir()) == []  # no temporary file, nothing under the final name


def test_any_other_os_error_is_one_line(tmp_path, monkeypatch):
    def broken(*a, **k):
        raise OSError(errno.EIO, os.strerror(errno.EIO), str(LOG))
    monkeypatch.setattr("gsc_replay.study.replay_io.load_trajectory", broken)
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0"])
    assert r.exit_code == 1 and r.stderr == f"error: {LOG}: Input/output error\n"


# --- stored files: validated on load, one line naming the file and the field -----------------------------------

def test_checkpoint_sidecars_of_the_wrong_shape_are_refused(tmp_path):
    torch = pytest.importorskip("torch")
    from gsc_replay.errors import GscError  # noqa: PLC0415
    from gsc_replay.policies import ppdqn as P  # noqa: PLC0415

    net = P.make_network(P.PPDQNConfig())
    P.save_checkpoint(tmp_path / "p.pt", net, {"task": "pick_place", "config": P.PPDQNConfig().as_dict()})
    side = tmp_path / "p.pt.json"
    meta = json.loads(side.read_text())
    cases = {
        "[]": "expected an object with a 'config' object, found list",
        json.dumps({**meta, "config": {"hidden": ["a", "b"]}}): "field config.hidden is ['a', 'b']; expected 1 to 8",
        json.dumps({**meta, "config": {"hidden": [100000, 100000]}}): "field config.hidden is [100000, 100000]",
        json.dumps({**meta, "config": {"hidden": [64, 64]}}): "does not fit its sidecar's config.hidden [64, 64] "
                                                               "(layer 1: weights (128, 16), expected (64, 16))",
    }
    for text, message in cases.items():
        side.write_text(text)
        with pytest.raises(GscError, match=re.escape(message)):
            P.load_checkpoint(tmp_path / "p.pt")
    side.write_text(json.dumps(meta))
    back, _ = P.load_checkpoint(tmp_path / "p.pt")
    x = torch.randn(2, 16)
    assert torch.equal(back(x), net(x))


def test_manifest_entries_that_are_not_objects_are_refused(tmp_path):
    good = json.loads((REPO / "datasets" / "default" / "manifest.json").read_text())
    entry = good["episodes"][0]
    cases = {
        "[1, 2]": "episodes[0] is int, not an object with (at least) file and sha256",
        json.dumps([{**entry, "seed": "0"}]): "episodes[0]: field 'seed' is '0'; expected int",
        json.dumps([{k: v for k, v in entry.items() if k != "sha256"}]): "episodes[0] has no field 'sha256'",
        json.dumps([{**entry, "file": "/etc/passwd"}]): "episodes[0]: field 'file' is '/etc/passwd'; expected an "
                                                         ".mcap file name in the dataset directory",
        json.dumps([{**entry, "file": "../../x/y.mcap"}]): "field 'file' is '../../x/y.mcap'",
    }
    for episodes, message in cases.items():
        (tmp_path / "manifest.json").write_text(f'{{"manifest_version": 1, "episodes": {episodes}}}')
        for command in (["dataset", "verify", str(tmp_path)], ["dataset", "complete", str(tmp_path)],
                        ["sweep", "--dataset", str(tmp_path), "--out", str(tmp_path / "run")]):
            r = CliRunner().invoke(main, command)
            assert r.exit_code == 1, (command, r.output)
            assert r.stderr.startswith(f"error: {tmp_path / 'manifest.json'}: episodes[0]"), r.stderr
            assert message in r.stderr and len(r.stderr.splitlines()) == 1


# --- one writer per directory, and the left-overs of a killed one ----------------------------------------------

def _hold_lock(directory, what):
    holder = subprocess.Popen([sys.executable, "-c", "import time\nfrom gsc_replay.fsutil import lock_dir\n"
                               f"with lock_dir({str(directory)!r}, {what!r}):\n    print('locked', flush=True)\n"
                               "    time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
    return holder


def test_a_second_dataset_build_is_refused_naming_the_holder(tmp_path):
    """Two builds into one dataset at once: before, both ran and the last manifest won."""
    out = tmp_path / "ds"
    holder = _hold_lock(out, "dataset build")
    try:
        r = CliRunner().invoke(main, ["dataset", "build", "--out", str(out), "--seeds", "0", "--tasks", "push_pull"])
        assert r.exit_code == 1
        assert r.stderr == (f"error: {out} is being written by pid {holder.pid} (dataset build); wait for it to "
                            "finish (or stop it) and run this dataset build again\n")
        assert sorted(p.name for p in out.iterdir()) == [".gsc-replay.lock"]
    finally:
        holder.kill()
        holder.wait()


def test_stale_temporary_files_are_removed_by_the_next_run(tmp_path):
    from gsc_replay.fsutil import lock_dir, remove_stale_temporaries  # noqa: PLC0415

    d = tmp_path / "run"
    (d / "stages").mkdir(parents=True)
    old = [d / ".results.json.k2j4h5g6.tmp", d / "stages" / ".policy.pt.a1b2c3d4.tmp"]
    fresh = d / ".results.md.zzzzzzzz.tmp"  # a live writer's, seconds old
    keep = d / "notes.tmp"  # not ours
    for p in [*old, fresh, keep]:
        p.write_text("partial")
    for p in [*old, keep]:
        os.utime(p, (time.time() - 3600, time.time() - 3600))
    with lock_dir(d, "sweep"):
        assert sorted(remove_stale_temporaries(d)) == sorted(old)
    assert fresh.exists() and keep.exists() and not any(p.exists() for p in old)


def test_a_valid_mcap_without_chunks_is_read_as_the_chunked_one(tmp_path):
    """Once: inspect printed 0 messages (exit 0) and replay said the topic has no messages; then both refused
    the file in one line; now it is read record by record: the same replay and the same inspect as the chunked
    file of the same messages (tests/test_unchunked.py: the bundled episode, every topic)."""
    import numpy as np  # noqa: PLC0415
    from mcap.reader import make_reader  # noqa: PLC0415
    from mcap.writer import Writer  # noqa: PLC0415

    from tests.fixtures.robot_logs import smooth_motion, write_mcap_joint_states  # noqa: PLC0415

    t = np.arange(0, 0.1, 0.001)
    stamps = 1_600_000_000 * 10**9 + np.round(t * 1e9).astype(np.int64)
    chunked = write_mcap_joint_states(tmp_path / "chunked.mcap", stamps, [f"fr3_joint{i}" for i in range(1, 8)],
                                      smooth_motion(t))
    log = tmp_path / "flat.mcap"
    with open(chunked, "rb") as f, open(log, "wb") as g:
        w = Writer(g, use_chunking=False)
        w.start(profile="ros2")
        ids: dict[int, int] = {}
        for sch, ch, m in make_reader(f).iter_messages():
            if ch.id not in ids:
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                w.register_schema(sch.name, sch.encoding, sch.data))
            w.add_message(ids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    runs = {p.name: CliRunner().invoke(main, ["replay", str(p), "--seeds", "0"]) for p in (chunked, log)}
    assert all(r.exit_code == 0 for r in runs.values()), [r.output for r in runs.values()]
    a, b = (runs[n].stdout.splitlines() for n in ("chunked.mcap", "flat.mcap"))
    assert b[0] == a[0].replace(str(chunked), str(log)) and b[0].startswith(f"{log}: 100 slots") and b[1:] == a[1:]
    assert any(line.startswith("Wired ") for line in b)
    r = CliRunner().invoke(main, ["inspect", str(log)])
    assert r.exit_code == 0 and "WARNING" not in r.output and "100 messages" in r.output
    assert "/joint_states" in r.output and " 100 " in r.output


def test_a_foreign_robots_description_is_warned_about(tmp_path):
    """A 7-joint arm whose joints match by name but whose /robot_description is not a Panda: before, replayed
    without a word."""
    from dataclasses import replace  # noqa: PLC0415

    from gsc_replay.logs.writer import write_episode  # noqa: PLC0415
    from tests.fixtures.episodes import make_episode  # noqa: PLC0415

    ep = make_episode(n_slots=200, task="push_pull")
    log = write_episode(tmp_path / "iiwa.mcap", replace(ep, robot_description='<robot name="lbr_iiwa_14"/>'))
    r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", "--variant", "wired"])
    assert r.exit_code == 0, r.output
    assert ("the log's /robot_description is robot 'lbr_iiwa_14', not a Franka Panda: its joints were matched by "
            "name and replayed through the Panda's dynamics, so the errors are not that robot's") in r.output
    panda = write_episode(tmp_path / "panda.mcap", ep)
    r = CliRunner().invoke(main, ["replay", str(panda), "--seeds", "0", "--variant", "wired"])
    assert r.exit_code == 0 and "robot_description" not in r.output


def test_a_sweep_whose_report_cannot_be_written_is_refused_before_its_first_stage(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["sweep", "--tasks", "push_pull", "--out", str(out),
                                  "--report-dir", str(blocker / "rep")])
    assert r.exit_code == 1
    assert r.stderr == f"error: cannot write {blocker / 'rep' / 'index.html'}: {blocker} is a file, not a directory\n"
    assert not out.exists()


def test_inspect_checks_the_crc_of_chunks_no_other_part_reads(tmp_path):
    """A flipped byte in a chunk of a topic that inspect's summary does not decode is still found."""
    from gsc_replay.logs import mcap_reader as R  # noqa: PLC0415 - only this test reads chunk offsets

    log = tmp_path / "flipped.mcap"
    # without the data section CRC (as another writer's log): the chunk-level checks are what this test is about
    log.write_bytes(M.with_data_crc((REPO / "datasets/default/pick_place_seed0.mcap").read_bytes(), crc=False))
    idx = R.read_index(log)
    ci = next(c for c in idx.chunk_indexes
              if {idx.channels[k].topic for k in c.message_index_offsets} == {"/gripper/contact_force"})
    data = bytearray(log.read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0xFF
    log.write_bytes(bytes(data))
    r = CliRunner().invoke(main, ["inspect", str(log)])
    assert r.exit_code == 1, r.output
    line = r.output.strip()
    assert len(line.splitlines()) == 1 and "/gripper/contact_force" in line and "CRC32" in line, line
    # the intact file passes
    assert CliRunner().invoke(main, ["inspect", str(REPO / "datasets/default/pick_place_seed0.mcap")]).exit_code == 0


def test_a_real_full_tmpfs_is_one_line_and_leaves_nothing(tmp_path):
    """The same as above on a real 64 kB tmpfs (needs root and CAP_SYS_ADMIN; skipped, saying so, elsewhere)."""
    small = tmp_path / "small"
    small.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(small)], capture_output=True,
                       text=True, check=False)
    if m.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({m.stderr.strip() or m.returncode})")
    try:
        out = small / "trace.parquet"
        r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--variant", "wired", "--trace-out",
                                      str(out)])
        assert r.exit_code == 1
        assert r.stderr == f"error: cannot write {out}: No space left on device; nothing was written under that name\n"
        assert list(small.iterdir()) == []
    finally:
        subprocess.run(["umount", str(small)], check=False)


# --- one guarded loader for every input that is not a log (gsc_replay.loaders) ---------------------------------

DEEP_JSON = '{"a": ' * 100_000 + "1" + "}" * 100_000
"""Nesting that makes json raise RecursionError."""
HOSTILE_TEXTS = {
    "deep": (DEEP_JSON.encode(), "nests lists or tables deeper than 64 levels"),
    "not-utf8": (b'{"a": "\xff"}', "is not UTF-8 text (byte 0xff at offset 7)"),
    "long-int": (b'{"a": ' + b"1" * 5000 + b"}", "holds an integer of more than 4300 digits"),
}


def _run_cli(*args, timeout=60):
    """A fresh interpreter with a timeout: a reader that opened a FIFO or /dev/zero would block here."""
    return subprocess.run([sys.executable, "-c", "from gsc_replay.cli import main; main()", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, check=False)


@pytest.mark.parametrize("case", sorted(HOSTILE_TEXTS))
def test_a_hostile_config_file_is_one_line(tmp_path, case):
    content, message = HOSTILE_TEXTS[case]
    for name in ("c.json", "c.toml"):
        f = tmp_path / name
        f.write_bytes(content if name.endswith(".json") or case != "deep"
                      else b"a = " + b"[" * 100_000 + b"]" * 100_000)
        if name.endswith(".toml") and case == "long-int":
            f.write_bytes(b"a = " + b"1" * 5000)
        if name.endswith(".toml") and case == "not-utf8":
            f.write_bytes(b'a = "\xff"')
        r = CliRunner().invoke(main, ["sweep", "--config", str(f), "--out", str(tmp_path / "run")])
        assert r.exit_code == 2, (name, r.output, r.exception)
        assert r.stderr.startswith(f"error: config file {f} ") and len(r.stderr.splitlines()) == 1, r.stderr
        want = "is not UTF-8 text (byte 0xff at offset 5)" if name.endswith(".toml") and case == "not-utf8" \
            else message
        assert want in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("case", sorted(HOSTILE_TEXTS))
def test_a_hostile_results_store_or_manifest_is_one_line(tmp_path, case):
    content, message = HOSTILE_TEXTS[case]
    (tmp_path / "results.json").write_bytes(content)
    r = CliRunner().invoke(main, ["report", str(tmp_path), "--markdown"])
    assert r.exit_code == 1, (r.output, r.exception)
    assert r.stderr == f"error: results store {tmp_path / 'results.json'} {message}\n"
    (tmp_path / "manifest.json").write_bytes(content)
    r = CliRunner().invoke(main, ["dataset", "verify", str(tmp_path)])
    assert r.exit_code == 1, (r.output, r.exception)
    assert r.stderr == f"error: manifest {tmp_path / 'manifest.json'} {message}\n"


@pytest.mark.parametrize("case", sorted(HOSTILE_TEXTS))
def test_a_hostile_stage_file_or_sensor_profile_is_one_line(tmp_path, case):
    from gsc_replay.errors import ConfigError  # noqa: PLC0415
    from gsc_replay.recorders.sensors import load_sensor_profile  # noqa: PLC0415
    from gsc_replay.study import sweep as S  # noqa: PLC0415

    content, message = HOSTILE_TEXTS[case]
    f = tmp_path / "curves.json"
    f.write_bytes(content)
    logged: list[str] = []
    assert S._stage_json(f, S._check_curves, logged.append) is None
    assert logged == [f"{f} is damaged (curves.json {message}); redoing its stage"]
    with pytest.raises(ConfigError) as exc:
        load_sensor_profile(str(f))
    assert str(exc.value) == f"sensor profile {f} {message}"


def test_fifos_and_devices_as_inputs_are_refused_at_once(tmp_path):
    """A FIFO or /dev/zero as a config, a results store, a manifest: before, each blocked or read forever."""
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.json"
    zero.symlink_to("/dev/zero")
    for special, kind in ((fifo, "a FIFO"), (zero, "a device")):
        r = _run_cli("sweep", "--config", special, "--out", tmp_path / "run")
        assert (r.returncode, r.stderr) == (2, f"error: config file {special} is {kind}, not a regular file\n")
        run = tmp_path / f"run-{kind[2:]}"
        run.mkdir()
        (run / "results.json").symlink_to(special)
        r = _run_cli("report", run, "--markdown")
        assert (r.returncode, r.stderr) == (1, f"error: results store {run / 'results.json'} is {kind}, not a "
                                               "regular file\n")
        (run / "manifest.json").symlink_to(special)
        r = _run_cli("dataset", "verify", run)
        assert (r.returncode, r.stderr) == (1, f"error: manifest {run / 'manifest.json'} is {kind}, not a "
                                               "regular file\n")
    assert not (tmp_path / "run").exists()


def test_a_fifo_or_dev_zero_as_a_dataset_episode_fails_that_file(tmp_path):
    """``dataset verify`` hashed /dev/zero forever and blocked on a FIFO; now those files fail, the rest pass."""
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "a.mcap").write_bytes(LOG.read_bytes())
    os.mkfifo(ds / "b.mcap")
    (ds / "c.mcap").symlink_to("/dev/zero")
    entries = [{"file": n, "sha256": _sha(LOG)} for n in ("a.mcap", "b.mcap", "c.mcap")]
    (ds / "manifest.json").write_text(json.dumps({"manifest_version": 1, "episodes": entries}))
    r = _run_cli("dataset", "verify", ds)
    assert r.returncode == 1, r.stderr
    assert r.stdout.splitlines() == [
        "  ok  a.mcap ",
        f"  BAD b.mcap episode {ds / 'b.mcap'} is a FIFO, not a regular file",
        f"  BAD c.mcap episode {ds / 'c.mcap'} is a device, not a regular file"]
    assert r.stderr == "error: 2 of 3 files do not match the manifest\n"


def test_a_fifo_as_a_checkpoint_or_its_sidecar_is_refused_at_once(tmp_path):
    pytest.importorskip("torch")
    code = ("import sys\nfrom gsc_replay.errors import GscError\nfrom gsc_replay.policies import ppdqn as P\n"
            "try:\n    P.load_checkpoint(sys.argv[1])\nexcept GscError as exc:\n    print(exc)\n")
    net_code = ("import sys\nfrom gsc_replay.policies import ppdqn as P\n"
                "P.save_checkpoint(sys.argv[1], P.make_network(P.PPDQNConfig()), {'config': {}})\n")
    pt = tmp_path / "p.pt"
    subprocess.run([sys.executable, "-c", net_code, str(pt)], check=True, timeout=120)
    for target in (pt, pt.with_suffix(".pt.json")):
        keep = target.with_suffix(target.suffix + ".keep")
        target.rename(keep)
        os.mkfifo(target)
        r = subprocess.run([sys.executable, "-c", code, str(pt)], capture_output=True, text=True, timeout=60,
                           check=False)
        what = "checkpoint sidecar" if target.suffix == ".json" else "checkpoint"
        assert r.stdout == f"{what} {target} is a FIFO, not a regular file\n", r.stderr
        target.unlink()
        keep.rename(target)


def test_malformed_episode_metadata_is_one_line(tmp_path):
    """``object_start_m: x,y,z``: before, a ValueError traceback from the twin's object model."""
    from dataclasses import replace  # noqa: PLC0415

    from gsc_replay.logs.writer import write_episode  # noqa: PLC0415
    from tests.fixtures.episodes import make_episode  # noqa: PLC0415

    ep = make_episode(n_slots=200, task="push_pull")
    cases = {("object_start_m", "x,y,z"): "a position x,y,z of three numbers in metres",
             ("object_start_m", "0.5,0.1"): "a position x,y,z of three numbers in metres",
             ("object_start_m", "nan,0,0"): "a position x,y,z of three numbers in metres",
             ("object_start_m", "1e300,0,0"): "each within 10 m of the robot's base",
             ("force_rho1_n", "-1"): "expected a positive number",
             ("force_rho2_n_per_slot", "fast"): "expected a positive number"}
    for (key, value), message in cases.items():
        log = write_episode(tmp_path / "m.mcap", replace(ep, metadata={**ep.metadata, key: value}), force=True)
        r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", "--variant", "wired,fs"])
        assert r.exit_code == 1, (key, value, r.output, r.exception)
        assert r.stderr.startswith(f"error: m.mcap: episode metadata field {key} is {value!r}; expected "), r.stderr
        assert message in r.stderr and len(r.stderr.splitlines()) == 1
    ok = write_episode(tmp_path / "ok.mcap", replace(ep, metadata={**ep.metadata, "object_start_m": "0.5,0.1,0.2"}))
    assert CliRunner().invoke(main, ["replay", str(ok), "--seeds", "0", "--variant", "wired"]).exit_code == 0


def test_threads_beyond_the_maximum_are_a_usage_error(tmp_path, monkeypatch):
    """``--threads 100000``: before, 100000 copies of the model were made (minutes and gigabytes) before any
    work."""
    ran = []
    monkeypatch.setattr("gsc_replay.study.replay_io.load_trajectory", lambda *a, **k: ran.append(1))
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--threads", "100000"])
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1, r.output
    assert "--threads" in r.stderr and "100000 is not in the range 1<=x<=256" in r.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text("threads = 100000\n")
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--config", str(cfg)])
    assert r.exit_code == 2 and r.stderr == f"error: {cfg}: threads must be an integer in 1..256, got 100000\n"
    assert ran == []


def test_a_trace_header_declaring_64_gib_is_refused_before_allocating(tmp_path):
    """An .npy header in a trace that declares 8 Gi float64s in 64 bytes: before, np.load allocated 64 GiB
    (MemoryError, or the machine's memory taken)."""
    import io  # noqa: PLC0415
    import zipfile  # noqa: PLC0415

    import numpy as np  # noqa: PLC0415

    from gsc_replay.errors import GscError  # noqa: PLC0415
    from gsc_replay.study.report import load_trace  # noqa: PLC0415

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (8 * 2**30,)})
    buf.write(b"\0" * 64)
    f = tmp_path / "trace.npz"
    with zipfile.ZipFile(f, "w") as z:
        z.writestr("t_s.npy", buf.getvalue())
    with pytest.raises(GscError) as exc:
        load_trace(f)
    assert str(exc.value) == (f"{f}: array 't_s' declares shape (8589934592,) of float64 (64 GiB), more than the "
                              "64 bytes its file holds")


def test_log_times_after_2038_are_refused_before_a_replay_file(tmp_path):
    """A log whose times run past 2038 (int32 seconds of a ROS 2 stamp): before, ``--mcap-out`` replayed it and
    then failed with a ValueError traceback."""
    import numpy as np  # noqa: PLC0415

    from tests.fixtures.robot_logs import smooth_motion, write_mcap_joint_states  # noqa: PLC0415

    t = np.arange(0, 0.2, 0.001)
    times = 2_200_000_000 * 10**9 + np.round(t * 1e9).astype(np.int64)
    log = write_mcap_joint_states(tmp_path / "late.mcap", np.zeros_like(times),  # no header stamps: log times
                                  [f"fr3_joint{i}" for i in range(1, 8)], smooth_motion(t), log_times_ns=times)
    out = tmp_path / "replay.mcap"
    r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", "--variant", "wired", "--mcap-out", str(out)])
    assert r.exit_code == 1, (r.output, r.exception)
    assert r.stderr == ("error: late.mcap runs to 2039-09-18T23:06:40 UTC (2200000000199000000 ns), after "
                        "2038-01-19 03:14:07 UTC, the last time a ROS 2 header.stamp (int32 seconds) holds; the "
                        "twins' messages of a replay file or a live stream carry the log's times: replay it without "
                        "--mcap-out (it cannot be written as a replay file nor served)\n")
    assert list(tmp_path.iterdir()) == [log]
    r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", "--variant", "wired"])
    assert r.exit_code == 0, r.output
    pytest.importorskip("foxglove")
    r = CliRunner().invoke(main, ["serve", str(log), "--variant", "wired", "--port", "0"])  # refused before serving
    assert r.exit_code == 1 and r.stderr.startswith("error: late.mcap runs to 2039-09-18T23:06:40 UTC"), r.output
    assert "serving" not in r.stderr


# --- timestamps and values checked before work ------------------------------------------------------------------

def _restamp(src, dst, stamp_of):
    """A copy of the MCAP ``src`` whose /joint_states header stamps are ``stamp_of(log_time_ns)`` (the log times
    and every other topic kept), as a robot whose driver stamps on another clock than the recorder's."""
    import struct  # noqa: PLC0415

    from mcap.reader import make_reader  # noqa: PLC0415
    from mcap.writer import Writer  # noqa: PLC0415

    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g)
        w.start(profile="ros2")
        ids: dict[int, int] = {}
        for sch, ch, m in make_reader(f).iter_messages(log_time_order=True):
            if ch.id not in ids:
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                w.register_schema(sch.name, sch.encoding, sch.data), ch.metadata)
            data = m.data
            # CDR: 4-byte encapsulation header, then stamp sec (int32), nanosec; the truth topic is stamped by the
            # same clock as the readings
            if ch.topic in ("/joint_states", "/ground_truth/joint_states"):
                data = data[:4] + struct.pack("<iI", *divmod(int(stamp_of(m.log_time)), 10**9)) + data[12:]
            w.add_message(ids[ch.id], m.log_time, data, m.publish_time, m.sequence)
        f.seek(0)
        for md in make_reader(f).iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()
    return dst


def test_header_stamps_on_another_clock_than_the_log_times_are_refused(tmp_path):
    """Stamps of a simulation's clock (100 s behind) or of a clock 1 % fast: before, the replay ran with the
    joint states and the other topics out of step (exit 0, another load reduction)."""
    from gsc_replay.logs.mcap_reader import read_joint_states  # noqa: PLC0415

    t0 = int(read_joint_states(LOG).log_time_ns[0])
    cases = {"behind": (lambda t: t - 100 * 10**9, "goes from -100.000 s to -100.000 s"),
             "fast": (lambda t: t0 + (t - t0) * 101 // 100, "goes from +0.000 s to +0.070 s")}
    for name, (stamp_of, span) in cases.items():
        log = _restamp(LOG, tmp_path / f"{name}.mcap", stamp_of)
        r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", "--variant", "fs", "--max-slots", "300"])
        assert r.exit_code == 1, (name, r.output)
        assert r.stderr == (f"error: /joint_states: header.stamp and log time run on different clocks (stamp - log "
                            f"time {span}; they may differ by 1 s and vary by 50 ms at most), so the joint states, "
                            "placed by header.stamp, and the other topics, placed by log time, would be out of step; a "
                            "repair would stamp every message with its log time, the clock every topic has\n")
    same = _restamp(LOG, tmp_path / "same.mcap", lambda t: t + 3_000_000)  # 3 ms of latency: one clock
    r = CliRunner().invoke(main, ["replay", str(same), "--seeds", "0", "--variant", "fs", "--max-slots", "300"])
    assert r.exit_code == 0, r.output


def _damaged_bag(path, n=400):
    """A ROS 2 .db3 bag of ``n`` joint states whose middle message is garbage (2 bytes)."""
    import sqlite3  # noqa: PLC0415

    import numpy as np  # noqa: PLC0415

    from tests.fixtures.robot_logs import smooth_motion, write_rosbag2  # noqa: PLC0415

    t = np.arange(n) * 1e-3
    write_rosbag2(path, 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10**6,
                  [f"panda_joint{i}" for i in range(1, 8)], smooth_motion(t))
    con = sqlite3.connect(next(path.glob("*.db3")))
    ids = [r[0] for r in con.execute("SELECT id FROM messages ORDER BY timestamp")]
    con.execute("UPDATE messages SET data = ? WHERE id = ?", (b"\x00\x01", ids[n // 2]))
    con.commit()
    con.close()
    return path


def test_a_bag_with_a_damaged_message_is_refused_not_cut_short(tmp_path):
    """Before: the replay ran on the 200 messages before the damaged one, with exit 0."""
    bag = _damaged_bag(tmp_path / "bag")
    r = CliRunner().invoke(main, ["replay", str(bag), "--seeds", "0", "--variant", "wired"])
    assert r.exit_code == 1, r.output
    assert r.stderr.startswith(f"error: {bag}: message 200 of /joint_states (after log time 1700000000199000000 ns) "
                               "cannot be read ("), r.stderr
    assert r.stderr.endswith("); the bag is damaged there, and a replay of the 200 messages before it would be "
                             "silently shorter: repair or re-record the bag\n") and len(r.stderr.splitlines()) == 1


def test_values_beyond_physics_are_refused_naming_topic_field_and_message(tmp_path):
    """1e308 joint values, a NaN object pose: before, NaN results with exit 0 (and bare NaN in the JSON)."""
    import numpy as np  # noqa: PLC0415

    from gsc_replay.logs.writer import write_episode  # noqa: PLC0415
    from tests.fixtures.episodes import make_episode  # noqa: PLC0415

    def damaged(field, index, value):
        ep = make_episode(n_slots=200, task="push_pull")
        getattr(ep, field)[index] = value
        return write_episode(tmp_path / f"{field}.mcap", ep, force=True)

    cases = {
        ("position", (50, 2), 1e308): "joint angle of panda_joint3 is 1e+308 in message 50 of /joint_states "
                                      "(t = 0.0500 s); values must be finite and within ±100 rad",
        ("velocity", (60, 1), 1e308): "/joint_states: field velocity (panda_joint2) is 1e+308 in message 60 "
                                      "(t = 0.0600 s); values must be finite and within ±1000 rad/s",
        ("effort", (70, 0), -np.inf): "/joint_states: field effort (panda_joint1) is -inf in message 70 "
                                      "(t = 0.0700 s); values must be finite and within ±100000 N m",
        ("object_position", (30, 1), np.nan): "/object/pose: field position[1] is nan in message 30 (t = 0.0300 s); "
                                              "values must be finite and within ±100 m",
        ("contact_force", (40, 0), 1e9): "/gripper/contact_force: field force[0] is 1000000000.0 in message 40 "
                                         "(t = 0.0400 s); values must be finite and within ±1e+06 N",
    }
    for (field, index, value), message in cases.items():
        log = damaged(field, index, value)
        out = tmp_path / f"{field}.json"
        r = CliRunner().invoke(main, ["replay", str(log), "--seeds", "0", "--out", str(out)])
        assert (r.exit_code, r.stderr) == (1, f"error: {message}\n"), (field, r.output)
        assert not out.exists()


def test_json_outputs_are_standard_json(tmp_path, monkeypatch):
    """A NaN that means "no value" (here a metric the replay could not measure) is written as null: before, as a
    bare NaN, which a strict JSON reader refuses."""
    import math  # noqa: PLC0415

    from gsc_replay.study import replay_io  # noqa: PLC0415

    real = replay_io.replay

    def with_a_nan(*a, **k):
        res = real(*a, **k)
        res["variants"]["wired"]["mean_object_error_m"] = math.nan
        return res
    monkeypatch.setattr(replay_io, "replay", with_a_nan)
    out = tmp_path / "r.json"
    r = CliRunner().invoke(main, ["replay", str(LOG), "--seeds", "0", "--variant", "wired", "--max-slots", "100",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output

    def refuse(token):
        raise ValueError(f"not standard JSON: {token}")
    summary = json.loads(out.read_text(), parse_constant=refuse)
    assert summary["variants"]["wired"]["mean_object_error_m"] is None
    from gsc_replay.loaders import json_text  # noqa: PLC0415

    assert json_text({"a": [math.inf, -math.inf, 1.5], "b": (float("nan"),)}, indent=None) == \
        '{"a": [null, null, 1.5], "b": [null]}'
