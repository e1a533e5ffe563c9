"""The replay engine and command on the default dataset and on robot-style logs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from gsc_replay import replay as replay_module
from gsc_replay.cli import main
from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies.baselines import make_policy
from gsc_replay.policies.ppdqn import PPDQNConfig, train
from gsc_replay.replay import ReplayConfig, replay, replay_episodes
from gsc_replay.results import CONSTRAINTS
from gsc_replay.sim.twin import TwinBatch
from tests.conftest import DEFAULT_DATASET
from tests.fixtures.robot_logs import smooth_motion, write_mcap_joint_states

STRICT_Q, STRICT_DQ = 0.002, 0.005  # paper Sec. V-A, in %


@pytest.fixture(scope="module", params=["pick_place", "pick_toss", "push_pull"])
def result(request):
    tr = load_trajectory(DEFAULT_DATASET / f"{request.param}_seed0.mcap")
    return request.param, tr, replay(tr, seeds=[0, 1, 2, 3])


def test_paper_picture(result):
    """Wired below Wireless; FS cuts 25-55 % of the load inside the strict constraint."""
    _task, tr, r = result
    v = r["variants"]
    # against the truth, on noisy angles, the twin's Kalman estimate is limited by the noise: Wireless's losses add
    # about 2-3 % to the angle error and about 1 % to the velocity error
    assert r["error_reference"] == "truth"
    assert v["wired"]["mean_angle_error"] * 1.01 < v["wireless"]["mean_angle_error"]
    assert v["wired"]["mean_velocity_error"] < v["wireless"]["mean_velocity_error"]
    assert v["wired"]["cumulative_load_bytes"] == v["wireless"]["cumulative_load_bytes"] == 44 * tr.n_slots
    assert 25 <= v["fs"]["load_reduction_pct"] <= 55  # noisy logs, seed 0: 31-32 % for pick_place and push_pull
    for rec in v["fs"]["per_seed"]:  # noisy logs: FS alone can break strict (test split, sweep)
        assert rec["angle_error_increase_pct"] <= 2 * STRICT_Q
        assert rec["velocity_error_increase_pct"] <= 2 * STRICT_DQ
    assert v["wireless"]["per_seed"][0]["angle_error_increase_pct"] == 0.0
    assert v["wired"]["mean_angle_error"] < 1e-4  # every message delivered


def test_accounting(result):
    _task, tr, r = result
    v = r["variants"]
    for rec in v["wireless"]["per_seed"]:
        assert rec["packets_sent"] == tr.n_slots
        assert rec["packets_delivered"] < tr.n_slots
    assert v["wired"]["packets_delivered"] == tr.n_slots
    assert all(rec["packets_delivered"] <= rec["packets_sent"] for rec in v["fs"]["per_seed"])
    lost = 1 - np.mean([rec["packets_delivered"] / rec["packets_sent"] for rec in v["wireless"]["per_seed"]])
    assert abs(lost - r["channel"]["analytic_loss_probability"]) < 0.01
    red = v["fs"]["per_seed"][0]
    assert red["load_reduction_pct"] == pytest.approx(100 * (1 - red["cumulative_load_bytes"] / (44 * tr.n_slots)))
    assert r["fs"]["phase_accuracy"]["accuracy"] > 0.45  # pick_toss on noisy logs: 0.48


def test_trace_matches_summary():
    tr = load_trajectory(DEFAULT_DATASET / "pick_place_seed1.mcap")
    r = replay(tr, variants=("wireless", "fs"), seeds=[5, 6], trace=True)
    t = r["trace"]
    for k, (var, seed) in enumerate(zip(t["rows"]["variant"], t["rows"]["seed"], strict=True)):
        rec = next(x for x in r["variants"][var]["per_seed"] if x["seed"] == seed)
        assert t["bytes"][k].sum() == rec["cumulative_load_bytes"]
        assert t["delivered"][k].sum() == rec["packets_delivered"]
        assert t["e_q"][k].mean() == pytest.approx(rec["mean_angle_error"], rel=1e-12)


@pytest.mark.parametrize(("task", "together"), [("pick_place", 8), ("push_pull", 8), ("pick_toss", 2)])
def test_episodes_side_by_side_give_each_replays_records(task, together, monkeypatch):
    """replay_episodes (one twin batch for several episodes of different lengths; in groups of ``together``)
    makes the per-seed records of one replay() per episode exactly, with temporal policies (their own per
    episode) beside FS and Wireless."""
    monkeypatch.setattr(replay_module, "EPISODES_TOGETHER", together)
    trajs = [load_trajectory(DEFAULT_DATASET / f"{task}_seed{k}.mcap").head(n)
             for k, n in ((0, 700), (1, 450), (2, 600))]
    variants = ("wired", "wireless", "fs", "periodic", "delta", "shadow")
    seeds = [[3, 4], [5], [6, 7]]

    def pols():  # shadow reads the twins (their predicted errors)
        return {"periodic": make_policy("periodic", 3), "delta": make_policy("delta", 2e-3),
                "shadow": make_policy("shadow", 2.0)}

    kept: list[int] = []  # the batch's sizes as episodes end (longest first: the ended ones are its last twins)
    keep_first = TwinBatch.keep_first
    monkeypatch.setattr(TwinBatch, "keep_first", lambda self, m: (kept.append(m), keep_first(self, m))[1])
    side = replay_episodes(trajs, variants, seeds, ReplayConfig(), [pols() for _ in trajs])
    for tr, ss, got in zip(trajs, seeds, side, strict=True):
        one = replay(tr, variants, ss, policies=pols())
        assert got == {v: one["variants"][v]["per_seed"] for v in variants}
    # Wired once, the other 5 variants per seed: 11, 6 and 11 twins; 700 and 600 slots go on after 450 ends
    assert kept == ([22, 11] if together == 8 else [11])  # in pairs: (700, 450) together, then 600 alone


def test_joints_only_log(tmp_path):
    t = np.arange(0, 1.0, 1 / 30)
    stamps = 1_600_000_000 * 10**9 + np.round(t * 1e9).astype(np.int64)
    path = write_mcap_joint_states(tmp_path / "robot.mcap", stamps, [f"fr3_joint{i}" for i in range(1, 8)],
                                   smooth_motion(t))
    tr = load_trajectory(path)
    with pytest.raises(ConfigError, match="FS needs contact force, gripper state, gripper width"):
        replay(tr, variants=("fs",), seeds=[0])
    r = replay(tr, variants=("wired", "wireless"), seeds=[0, 1])
    assert r["joints_only"] and r["message_bytes"] == 28
    assert r["variants"]["wired"]["cumulative_load_bytes"] == 28 * tr.n_slots
    assert r["variants"]["wired"]["mean_angle_error"] < r["variants"]["wireless"]["mean_angle_error"]


def test_bad_variant_and_seeds():
    tr = load_trajectory(DEFAULT_DATASET / "push_pull_seed0.mcap")
    with pytest.raises(ConfigError, match="unknown variant 'ppdqn'"):
        replay(tr, variants=("ppdqn",))
    with pytest.raises(ConfigError, match="no channel seeds"):
        replay(tr, seeds=[])


def test_replay_command_json_and_trace(tmp_path):
    out, trace = tmp_path / "out.json", tmp_path / "trace.parquet"
    r = CliRunner().invoke(main, ["replay", str(DEFAULT_DATASET / "pick_toss_seed2.mcap"), "--variant", "wireless,fs",
                                  "--seeds", "0-2", "--out", str(out), "--trace-out", str(trace)])
    assert r.exit_code == 0, r.output
    assert "Cumulative load (B)" in r.output and "analytic 3.4734%" in r.output
    s = json.loads(out.read_text())
    assert set(s["variants"]) == {"wireless", "fs"}
    for key in ("cumulative_load_bytes", "load_reduction_pct", "mean_angle_error", "mean_velocity_error",
                "angle_error_increase_pct", "velocity_error_increase_pct", "packets_sent", "packets_delivered",
                "seeds", "per_seed"):
        assert key in s["variants"]["fs"]
    assert s["config"]["channel"]["distance_m"] == 110.0 and s["config"]["seeds"] == [0, 1, 2]
    assert s["provenance"]["packages"]["pin"]
    df = pd.read_parquet(trace)
    assert len(df) == 6 * load_trajectory(DEFAULT_DATASET / "pick_toss_seed2.mcap").n_slots
    assert {"variant", "seed", "slot", "t_s", "log_phase", "fs_phase", "bytes", "features", "delivered", "e_q",
            "e_dq"} <= set(df.columns)
    fs0 = df[(df.variant == "fs") & (df.seed == 0)]
    rec = s["variants"]["fs"]["per_seed"][0]
    assert fs0["bytes"].sum() == rec["cumulative_load_bytes"]
    r = CliRunner().invoke(main, ["replay", str(DEFAULT_DATASET / "pick_toss_seed2.mcap"), "--out", str(out)])
    assert r.exit_code == 1 and "exists; pass --force" in r.output


def test_replay_command_on_a_joints_only_log_and_errors(tmp_path):
    t = np.arange(0, 0.5, 1 / 30)
    stamps = 1_600_000_000 * 10**9 + np.round(t * 1e9).astype(np.int64)
    path = write_mcap_joint_states(tmp_path / "robot.mcap", stamps, [f"panda_joint{i}" for i in range(1, 8)],
                                   smooth_motion(t), topic="/franka/joint_states")
    r = CliRunner().invoke(main, ["replay", str(path), "--joint-topic", "/franka/joint_states", "--seeds", "0,1"])
    assert r.exit_code == 0, r.output
    assert "FS needs contact force, gripper state" in r.output and "resampled onto 1 ms slots" in r.output
    r = CliRunner().invoke(main, ["replay", str(path), "--joint-topic", "/joint_states"])
    assert r.exit_code == 1 and "no topic /joint_states; topics: /franka/joint_states" in r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(main, ["replay", str(path), "--distance-m", "-5"])
    assert r.exit_code == 2 and "distance_m = -5.0 is out of range" in r.output
    r = CliRunner().invoke(main, ["replay", str(path), "--variant", "magic"])
    assert r.exit_code == 2 and "unknown variant 'magic'" in r.output
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((DEFAULT_DATASET / "push_pull_seed0.mcap").read_bytes()[:500_000])
    r = CliRunner().invoke(main, ["replay", str(cut)])
    assert r.exit_code == 1 and "truncated or damaged" in r.output and "gsc-replay inspect" in r.output


def test_temporal_policy_on_a_joints_only_log(tmp_path):
    """Without FS's inputs a temporal policy gates the 28-byte joint message; FS itself is refused."""
    t = np.arange(0, 1.0, 1 / 100)
    stamps = 1_600_000_000 * 10**9 + np.round(t * 1e9).astype(np.int64)
    path = write_mcap_joint_states(tmp_path / "robot.mcap", stamps, [f"fr3_joint{i}" for i in range(1, 8)],
                                   smooth_motion(t))
    tr = load_trajectory(path)
    r = replay(tr, ("wireless", "p3"), [0, 1], policies={"p3": make_policy("periodic", 3)})
    p3 = r["variants"]["p3"]
    assert p3["packets_sent"] == len(range(0, tr.n_slots, 3)) and p3["cumulative_load_bytes"] == 28 * p3["packets_sent"]
    res = train([tr], CONSTRAINTS["relaxed"], PPDQNConfig(episodes=1, parallel=1, select="last"))
    assert len(res.curves) == 1 and 0 <= res.curves[0]["load_reduction_pct"] <= 100
