"""The Gymnasium adapter: the env checker, registration, and its figures against ``replay()``'s, bit for bit."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium", reason="the Gymnasium adapter needs the `gym` extra")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from gsc_replay.env import SenderView  # noqa: E402
from gsc_replay.errors import ConfigError, GscError  # noqa: E402
from gsc_replay.gym import ENV_ID, TemporalSelectionEnv, TemporalSelectionVectorEnv  # noqa: E402
from gsc_replay.logs.trajectory import Trajectory, load_trajectory  # noqa: E402
from gsc_replay.policies.ppdqn import DQNPolicy, PPDQNConfig, make_network  # noqa: E402
from gsc_replay.replay import ReplayConfig, replay  # noqa: E402
from gsc_replay.results import CONSTRAINTS  # noqa: E402
from tests.conftest import DEFAULT_DATASET, REPO  # noqa: E402

COMPARED = ("cumulative_load_bytes", "packets_delivered", "mean_angle_error", "mean_velocity_error")


@pytest.fixture(scope="module")
def log_1000() -> Trajectory:
    return load_trajectory(DEFAULT_DATASET / "pick_place_seed0.mcap").head(1000)


class FixedMask:
    """A temporal policy that sends by a precomputed ``(T, rows)`` mask (row k of the mask: the k-th gated row)."""

    def __init__(self, mask: np.ndarray):
        self.mask = mask

    def reset(self, view: SenderView, rows: np.ndarray) -> None:
        pass

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        return self.mask[view.t]


def _replay_records(traj: Trajectory, seeds: list[int], policy: object) -> dict[str, list[dict]]:
    out = replay(traj, ("wireless", "p"), seeds, ReplayConfig(), policies={"p": policy})  # type: ignore[dict-item]
    return {v: out["variants"][v]["per_seed"] for v in ("wireless", "p")}


def test_check_env_passes_without_warnings(log_1000):
    env = gymnasium.make(ENV_ID, log=log_1000.head(120), constraint="strict").unwrapped
    assert isinstance(env, TemporalSelectionEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []
    env = gymnasium.make(ENV_ID, log=log_1000.head(50), constraint="relaxed", state="staleness").unwrapped
    check_env(env)
    assert env.observation_space.shape == (16,)


def test_make_after_a_plain_import_of_gymnasium():
    """``module:id`` makes gymnasium import the adapter; a fresh interpreter, so nothing registered it before."""
    code = ("import gymnasium, sys\n"
            "assert 'gsc_replay.gym' not in sys.modules\n"
            f"env = gymnasium.make('gsc_replay.gym:{ENV_ID}',"
            f" log={str(DEFAULT_DATASET / 'pick_place_seed0.mcap')!r},"
            " constraint='strict', channel={'distance_m': 100.0}, max_slots=3)\n"
            "obs, _ = env.reset(seed=1)\n"
            "print(obs.shape, env.action_space,"
            " gymnasium.make(" + repr(ENV_ID) + ", log=env.unwrapped.traj).spec.id)\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                         check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["(15,)", "Discrete(2)", ENV_ID]


def test_single_env_episode_equals_replay_and_reports_the_cost(log_1000):
    traj = log_1000.head(400)
    con = CONSTRAINTS["strict"]
    env = gymnasium.make(ENV_ID, log=traj, constraint="strict")
    actions = (np.arange(traj.n_slots) % 3 == 0).astype(np.int64)
    obs, info = env.reset(seed=7)
    assert info["channel_seed"] == 7
    total, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(actions[steps])
        assert obs in env.observation_space
        assert reward == -info["bytes"] / 44.0
        assert info["cost_angle"] == info["e_q"] / con.delta_q
        assert info["cost_velocity"] == info["e_dq"] / con.delta_dq
        assert info["cost"] == info["cost_angle"] + info["cost_velocity"]
        assert info["cost_angle_limit"] == info["wireless_e_q"] / con.delta_q + 1.0
        total += float(reward)
        steps += 1
    assert (steps, terminated, truncated) == (traj.n_slots, True, False)
    ref = _replay_records(traj, [7], FixedMask(actions[:, None].astype(bool)))
    got = info["episode_metrics"]
    for m in COMPARED:
        assert got[m] == ref["p"][0][m], m
    assert got["wireless_mean_angle_error"] == ref["wireless"][0]["mean_angle_error"]
    assert got["angle_error_increase_pct"] == ref["p"][0]["angle_error_increase_pct"]
    assert total == pytest.approx(-ref["p"][0]["cumulative_load_bytes"] / 44.0)
    # the next reset without a seed takes the next channel seed
    assert env.reset()[1]["channel_seed"] == 8


def test_vector_env_1000_slots_x_64_rows_equals_replay_bit_for_bit(log_1000):
    rows, seeds = 64, list(range(100, 164))
    mask = np.random.default_rng(11).random((log_1000.n_slots, rows)) < 0.4
    venv = TemporalSelectionVectorEnv(log_1000, num_envs=rows, constraint="relaxed")
    obs, info = venv.reset(seed=100)
    assert obs.shape == (rows, 15) and obs.dtype == np.float32
    np.testing.assert_array_equal(info["channel_seed"], seeds)
    sums = {k: np.zeros(rows) for k in ("bytes", "delivered", "e_q", "e_dq", "wireless_e_q")}
    for t in range(log_1000.n_slots):
        obs, _, term, trunc, info = venv.step(mask[t].astype(np.int64))
        for key in sums:
            sums[key] += info[key]
    assert term.all() and not trunc.any()
    ref = _replay_records(log_1000, seeds, FixedMask(mask))
    n = log_1000.n_slots
    for k in range(rows):
        p, w = ref["p"][k], ref["wireless"][k]
        assert p["seed"] == seeds[k]
        assert sums["bytes"][k] == p["cumulative_load_bytes"]
        assert sums["delivered"][k] == p["packets_delivered"]
        assert sums["e_q"][k] / n == p["mean_angle_error"]
        assert sums["e_dq"][k] / n == p["mean_velocity_error"]
        assert sums["wireless_e_q"][k] / n == w["mean_angle_error"]
    metrics = info["episode_metrics"]
    for m in COMPARED:
        np.testing.assert_array_equal(metrics[m], [r[m] for r in ref["p"]])
    # the rows are not all alike: the channel seeds differ
    assert len(set(sums["delivered"].tolist())) > 1


def test_ppdqn_policy_runs_on_the_same_environment(log_1000):
    torch = pytest.importorskip("torch", reason="PPDQN's network needs the `learn` extra")
    torch.manual_seed(3)
    net = make_network(PPDQNConfig(hidden=(8,), state="paper"))
    traj, seeds = log_1000.head(500), [40, 41, 42, 43]
    venv = TemporalSelectionVectorEnv(traj, num_envs=len(seeds))
    # An untrained network sends in every state or in none; shift its send output by the 1st percentile of the
    # Q difference over an all-send run's states, so that it both sends and drops (with the median it dropped in
    # every state it then visited: they differ from an all-send run's).
    states = [venv.reset(seed=seeds)[0]] + [venv.step(np.ones(len(seeds), dtype=np.int64))[0]
                                            for _ in range(traj.n_slots - 1)]
    q = DQNPolicy(net).q_values(np.concatenate(states))
    with torch.no_grad():
        net[-1].bias[1] -= float(np.percentile(q[:, 1] - q[:, 0], 1))
    policy = DQNPolicy(net)
    obs, _ = venv.reset(seed=seeds)
    load = np.zeros(len(seeds))
    sent = 0
    e_q = np.zeros(len(seeds))
    done = False
    while not done:
        action = policy.q_values(obs).argmax(axis=1)  # DQNPolicy's greedy rule on S_t
        obs, _, term, _, info = venv.step(action)
        load += info["bytes"]
        e_q += info["e_q"]
        sent += int(action.sum())
        done = bool(term.all())
    assert 0 < sent < len(seeds) * traj.n_slots, "the network should both send and drop"
    ref = _replay_records(traj, seeds, DQNPolicy(net))["p"]
    np.testing.assert_array_equal(load, [r["cumulative_load_bytes"] for r in ref])
    np.testing.assert_array_equal(e_q / traj.n_slots, [r["mean_angle_error"] for r in ref])
    for m in COMPARED:
        np.testing.assert_array_equal(info["episode_metrics"][m], [r[m] for r in ref])


def test_max_slots_truncates_and_the_vector_env_autoresets_next_step(log_1000):
    venv = gymnasium.make_vec(ENV_ID, num_envs=3, log=log_1000, max_slots=4)
    assert isinstance(venv.unwrapped, TemporalSelectionVectorEnv)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    first, _ = venv.reset(seed=5)
    for _ in range(4):
        _, reward, term, trunc, info = venv.step(np.ones(3, dtype=np.int64))
    assert trunc.all() and not term.any() and (reward <= 0).all()  # FS may have nothing to send in a slot
    np.testing.assert_array_equal(info["episode_metrics"]["seed"], [5, 6, 7])
    # next step: the new episode's first observation, zero rewards, the next channel seeds
    obs, reward, term, trunc, info = venv.step(np.zeros(3, dtype=np.int64))
    np.testing.assert_array_equal(obs, first)
    assert (reward == 0).all() and not term.any() and not trunc.any()
    np.testing.assert_array_equal(info["channel_seed"], [8, 9, 10])


def test_sb3_example_runs_with_a_tiny_budget(tmp_path):
    pytest.importorskip("stable_baselines3", reason="the SB3 example needs the `rl` extra (stable-baselines3)")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    run = subprocess.run([sys.executable, str(REPO / "examples" / "sb3_dqn.py"), "--steps", "300", "--slots", "200"],
                         cwd=REPO, capture_output=True, text=True, timeout=600, check=False,
                         env={**os.environ, "TMPDIR": str(tmp)})
    assert run.returncode == 0, run.stderr
    assert "load reduction" in run.stdout
    assert "constraint met" in run.stdout
    assert not [p.name for p in tmp.iterdir() if p.name.startswith("SB3-")]  # no logger directory left behind


def test_the_full_action_set_adds_the_full_message_and_equals_replay(log_1000):
    traj, seeds = log_1000.head(300), [20, 21, 22]
    env = gymnasium.make(ENV_ID, log=traj.head(60), constraint="strict", actions="full").unwrapped
    assert env.action_space == gymnasium.spaces.Discrete(3)
    check_env(env)
    assert TemporalSelectionEnv(traj, actions="paper").action_space == gymnasium.spaces.Discrete(2)
    with pytest.raises(ConfigError, match="action set must be one of paper, full"):
        TemporalSelectionEnv(traj, actions="most")
    codes = np.random.default_rng(9).integers(0, 3, (traj.n_slots, len(seeds)))
    venv = TemporalSelectionVectorEnv(traj, num_envs=len(seeds), actions="full")
    assert venv.single_action_space == gymnasium.spaces.Discrete(3)
    venv.reset(seed=seeds)
    with pytest.raises(GscError, match=r"integers in 0\.\.2"):
        venv.step(np.array([0, 3, 1]))
    load = np.zeros(len(seeds))
    for t in range(traj.n_slots):
        _, reward, term, _, info = venv.step(codes[t])
        assert np.all(info["bytes"][codes[t] == 2] == 44) and np.all(info["bytes"][codes[t] == 0] == 0)
        np.testing.assert_array_equal(reward, -info["bytes"] / 44.0)
        load += info["bytes"]
    assert term.all()
    ref = _replay_records(traj, seeds, FixedMask(codes))["p"]  # the same codes through replay()
    np.testing.assert_array_equal(load, [r["cumulative_load_bytes"] for r in ref])
    for m in COMPARED:
        np.testing.assert_array_equal(info["episode_metrics"][m], [r[m] for r in ref])
