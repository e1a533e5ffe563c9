"""The command line: one-line errors, exit codes, and the record/inspect/dataset commands on small inputs."""

from __future__ import annotations

import json
import os

import pytest
from click.testing import CliRunner

from gsc_replay.cli import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line_error(result, code=1):
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1 or (code == 2 and lines[-1].startswith("Error:")), result.output
    return lines[-1]


def test_inspect_text_and_json(synthetic_log):
    path, ep = synthetic_log
    r = run("inspect", path)
    assert r.exit_code == 0, r.output
    assert "/joint_states" in r.output and "1000.0" in r.output and "phases:" in r.output
    r = run("inspect", path, "--json")
    s = json.loads(r.output)
    assert s["topics"]["/joint_states"]["count"] == ep.n_slots


def test_inspect_bad_inputs(tmp_path, synthetic_log):
    (tmp_path / "a.txt").write_text("not a log")
    assert "not an MCAP file" in one_line_error(run("inspect", tmp_path / "a.txt"))
    assert "no such file" in one_line_error(run("inspect", tmp_path / "none.mcap"))
    path, _ = synthetic_log
    assert "no topic /js" in one_line_error(run("inspect", path, "--joint-topic", "/js"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    r = run("inspect", cut)
    assert r.exit_code == 2 and "WARNING" in r.output and "readable:" in r.output and "Traceback" not in r.output


def test_record_bad_inputs(tmp_path):
    assert "Invalid value for '--task'" in one_line_error(run("record", "--task", "stack"), code=2)
    assert "bad seed -1" in one_line_error(run("record", "--task", "pick_place", "--seed", -1))
    assert "not a valid integer" in one_line_error(run("record", "--task", "pick_place", "--seed", "x"), code=2)
    existing = tmp_path / "e.mcap"
    existing.write_bytes(b"keep")
    assert "exists; pass --force" in one_line_error(run("record", "--task", "pick_place", "--out", existing))
    assert existing.read_bytes() == b"keep"


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_record_unwritable_directory(tmp_path):  # pragma: no cover - CI runs as root
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    assert "not writable" in one_line_error(run("record", "--task", "pick_place", "--out", ro / "x.mcap"))


def test_record_output_under_a_file_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("x")
    msg = one_line_error(run("record", "--task", "pick_place", "--out", tmp_path / "file" / "x.mcap"))
    assert "cannot create output directory" in msg


def test_record_writes_a_successful_episode(tmp_path):
    pytest.importorskip("pybullet")
    out = tmp_path / "pp.mcap"
    r = run("record", "--task", "pick_place", "--seed", 1, "--out", out)
    assert r.exit_code == 0, r.output
    assert "task succeeded" in r.output and out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["pp.mcap"]  # no temporary left behind
    s = json.loads(run("inspect", out, "--json").output)
    assert s["episode"]["seed"] == "1" and s["topics"]["/joint_states"]["count"] == 5200


def test_dataset_bad_seeds_and_tasks(tmp_path):
    assert "bad seed list" in one_line_error(run("dataset", "build", "--out", tmp_path, "--seeds", "4-1"))
    assert "unknown task 'x'" in one_line_error(run("dataset", "build", "--out", tmp_path, "--tasks", "x"))
    assert "has no manifest.json" in one_line_error(run("dataset", "verify", tmp_path))
