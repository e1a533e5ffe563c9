"""The physical twin: tasks succeed, phases come in the paper's order, limits hold, files are reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from gsc_replay import robot
from gsc_replay.config import TASKS
from gsc_replay.errors import ConfigError
from gsc_replay.logs import mcap_reader as R
from gsc_replay.logs import writer as W
from gsc_replay.logs.writer import write_episode
from tests.fixtures.episodes import make_episode
from tests.test_logs import check_against_episode

pytest.importorskip("pybullet")
from gsc_replay.recorders import scene as S
from gsc_replay.recorders.record import check_task_seed, record_episode
from gsc_replay.recorders.tasks import TOSS_TARGET_MIN_BEYOND_M


def _per_message(w, channel_id, log_time, data, seq):
    """The mcap library's own path, one ``add_message`` per message (the reference of the bulk writer)."""
    for t, d, s in zip(log_time.tolist(), data, seq.tolist(), strict=True):
        w.add_message(channel_id, t, d, t, s)


@pytest.mark.parametrize("chunk_size", [W.CHUNK_SIZE, 20_000])
def test_bulk_writer_writes_the_mcap_librarys_bytes(tmp_path, monkeypatch, chunk_size):
    """The bulk message records and indexes equal the per-message path byte for byte, also where a
    block is larger than a chunk (the bulk path then falls back)."""
    monkeypatch.setattr(W, "CHUNK_SIZE", chunk_size)
    ep = make_episode(n_slots=2345)
    bulk = write_episode(tmp_path / "bulk.mcap", ep).read_bytes()
    monkeypatch.setattr(W, "_add_messages", _per_message)
    assert write_episode(tmp_path / "ref.mcap", ep).read_bytes() == bulk


@pytest.fixture(scope="module")
def episodes():
    """Three seeds of every task (seeds 2, 5, 11 are not in the default dataset's 0-4)."""
    return {(task, seed): record_episode(task, seed) for task in TASKS for seed in (2, 5, 11)}


@pytest.mark.parametrize("task", list(TASKS))
def test_task_succeeds_for_several_seeds(episodes, task):
    for seed in (2, 5, 11):
        _ep, outcome = episodes[(task, seed)]
        assert outcome.success, (task, seed, outcome.detail)
        if task == "pick_place":
            assert outcome.detail["distance_to_b_m"] <= 0.02
        elif task == "pick_toss":
            assert outcome.detail["beyond_release_m"] >= TOSS_TARGET_MIN_BEYOND_M
        else:
            assert outcome.detail["max_opening_m"] >= 0.15 and outcome.detail["final_opening_m"] <= 0.02


def test_seed_moves_the_object_within_the_documented_range(episodes):
    starts = [episodes[("pick_place", s)][0].object_position[0, :2] for s in (2, 5, 11)]
    offsets = np.array(starts) - S.CUBE_A_M[:2]
    assert np.all(np.abs(offsets) <= S.OBJECT_RANGE_M + 1e-3)
    assert len({tuple(np.round(o, 4)) for o in offsets}) == 3


@pytest.mark.parametrize("task", list(TASKS))
def test_phases_follow_the_paper_order(episodes, task):
    ep, _ = episodes[(task, 2)]
    change = np.flatnonzero(np.diff(ep.phase)) + 1
    order = [ep.phase_names[ep.phase[0]]] + [ep.phase_names[ep.phase[i]] for i in change]
    assert tuple(order) == TASKS[task].phases


@pytest.mark.parametrize("task", list(TASKS))
def test_within_velocity_and_torque_limits(episodes, task):
    ep, _ = episodes[(task, 5)]
    lim = robot.arm_limits()
    assert np.all(np.abs(ep.velocity[:, :7]) <= lim["v_max"] * 1.02)
    assert np.all(np.abs(ep.effort[:, :7]) <= lim["tau_max"] + 1e-6)
    assert np.all(ep.position[:, :7] >= lim["q_min"] - 1e-3) and np.all(ep.position[:, :7] <= lim["q_max"] + 1e-3)


def test_sensors_see_the_grasp(episodes):
    ep, _ = episodes[("pick_place", 2)]
    names = ep.phase_names
    f = np.linalg.norm(ep.contact_force, axis=1)
    rho1 = float(ep.metadata["force_rho1_n"])
    reach, transport = ep.phase == names.index("reach"), ep.phase == names.index("transport")
    assert np.all(f[reach] <= rho1)  # no contact while reaching
    assert np.median(f[transport]) > 10 * rho1  # squeezing the cube while carrying it
    # While the cube hangs in the fingers, the net force on them is its weight.
    lift = transport & (ep.object_position[:, 2] > 0.08)
    weight = np.median(np.linalg.norm(ep.object_wrench[lift, :3], axis=1))
    assert weight == pytest.approx(S.CUBE_MASS_KG * 9.81, rel=0.05)
    width = ep.gripper_width
    assert width[0] == pytest.approx(2 * robot.FINGER_MAX_M, abs=1e-4)
    assert np.median(width[transport]) == pytest.approx(S.CUBE_SIZE_M, abs=2e-3)
    assert ep.gripper_closed[transport].all() and not ep.gripper_closed[reach].any()


def test_same_seed_gives_byte_identical_file(tmp_path):
    paths = []
    for k in range(2):
        ep, _ = record_episode("pick_toss", 3)
        paths.append(write_episode(tmp_path / f"run{k}.mcap", ep))
    assert paths[0].read_bytes() == paths[1].read_bytes()
    ep_other, _ = record_episode("pick_toss", 4)
    other = write_episode(tmp_path / "other.mcap", ep_other)
    assert other.read_bytes() != paths[0].read_bytes()


def test_recorded_file_reads_back_through_rosbags(recorded_push_pull):
    path, ep, _outcome = recorded_push_pull
    check_against_episode(path, ep)
    meta = R.episode_metadata(R.read_index(path))
    assert meta["task"] == "push_pull" and meta["seed"] == "1" and meta["success"] == "true"
    assert float(meta["force_rho2_n_per_slot"]) > float(meta["force_rho1_n"])
    assert path.stat().st_size <= 9_000_000


@pytest.mark.parametrize(("task", "seed", "match"),
                         [("stack", 0, "unknown task 'stack'"), ("pick_place", -1, "bad seed"),
                          ("pick_place", 2**32, "bad seed"), ("pick_place", True, "bad seed")])
def test_bad_task_or_seed(task, seed, match):
    with pytest.raises(ConfigError, match=match):
        check_task_seed(task, seed)
