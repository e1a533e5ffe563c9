"""Where two logs of one episode differ: drift, damage, another recording; and `dataset verify` saying it."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.logs.compare import compare_logs
from gsc_replay.logs.dataset import sha256_file
from gsc_replay.logs.writer import write_episode
from tests.fixtures.episodes import make_episode


def _pair(tmp_path: Path, change) -> tuple[Path, Path]:
    ep = make_episode(n_slots=80, seed=5)
    other = copy.deepcopy(ep)
    change(other)
    return write_episode(tmp_path / "a.mcap", ep), write_episode(tmp_path / "b.mcap", other)


def test_identical_logs(tmp_path: Path) -> None:
    a, b = _pair(tmp_path, lambda ep: None)
    assert compare_logs(a, b).kind == "identical"


def test_last_bit_differences_that_grow_are_drift(tmp_path: Path) -> None:
    def drift(ep) -> None:  # one ulp at slot 7, growing to 1e-6 by the end, as rounding grows through dynamics
        x = ep.velocity[7:, 2]
        ep.velocity[7:, 2] = x + np.spacing(x) * np.geomspace(1, 1e10, len(x))

    a, b = _pair(tmp_path, drift)
    d = compare_logs(a, b)
    assert (d.kind, d.topic, d.index, d.field) == ("drift", "/joint_states", 7, "velocity[2]")
    assert d.first_abs == np.spacing(make_episode(n_slots=80, seed=5).velocity[7, 2])
    assert d.max_abs > 1e3 * d.first_abs
    assert "floating-point drift" in d.describe()


def test_a_large_jump_is_damage(tmp_path: Path) -> None:
    def damage(ep) -> None:
        ep.position[30, 4] += 0.25

    a, b = _pair(tmp_path, damage)
    d = compare_logs(a, b)
    assert (d.kind, d.topic, d.index, d.field) == ("damage", "/joint_states", 30, "position[4]")
    assert d.first_abs == d.max_abs
    assert abs(d.first_abs - 0.25) < 1e-12


def test_a_non_finite_value_is_damage(tmp_path: Path) -> None:
    def nan(ep) -> None:
        ep.gripper_width[12] = np.nan

    a, b = _pair(tmp_path, nan)
    d = compare_logs(a, b)
    assert (d.kind, d.topic, d.index) == ("damage", "/gripper/width", 12)


def test_another_length_is_a_different_recording(tmp_path: Path) -> None:
    a = write_episode(tmp_path / "a.mcap", make_episode(n_slots=80, seed=5))
    b = write_episode(tmp_path / "b.mcap", make_episode(n_slots=70, seed=5))
    d = compare_logs(a, b)
    assert d.kind == "different"
    assert "/joint_states 80 vs 70" in d.detail


def test_an_unreadable_file_is_damage(tmp_path: Path) -> None:
    a = write_episode(tmp_path / "a.mcap", make_episode(n_slots=80, seed=5))
    b = tmp_path / "b.mcap"
    raw = bytearray(a.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # inside a compressed chunk: its CRC no longer matches
    b.write_bytes(bytes(raw))
    assert compare_logs(a, b).kind == "damage"


def test_dataset_verify_names_where_a_file_drifts(tmp_path: Path) -> None:
    """A file that differs from its manifest entry is compared with the matching copy beside the manifest."""
    ref, mine = tmp_path / "ref", tmp_path / "mine"
    ref.mkdir()
    mine.mkdir()
    ep = make_episode(n_slots=80, seed=5)
    write_episode(ref / "pick_place_seed0.mcap", ep)
    ep.velocity[20:, 1] += np.spacing(ep.velocity[20:, 1])
    write_episode(mine / "pick_place_seed0.mcap", ep)
    entry = {"file": "pick_place_seed0.mcap", "task": "pick_place", "seed": 0,
             "sha256": sha256_file(ref / "pick_place_seed0.mcap")}
    (ref / "manifest.json").write_text(json.dumps({"manifest_version": 1, "episodes": [entry]}))
    r = CliRunner().invoke(main, ["dataset", "verify", str(mine), "--manifest", str(ref / "manifest.json")])
    assert r.exit_code == 1
    line = next(x for x in r.output.splitlines() if "pick_place_seed0.mcap" in x)
    assert "floating-point drift" in line and "/joint_states at message 20" in line and "velocity[1]" in line
    # without a matching copy it says so and how to give one
    shutil.copy(mine / "pick_place_seed0.mcap", ref / "pick_place_seed0.mcap")
    r = CliRunner().invoke(main, ["dataset", "verify", str(mine), "--manifest", str(ref / "manifest.json")])
    assert "no copy matching the manifest" in r.output and "--against DIR" in r.output
