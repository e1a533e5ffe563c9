"""The environment: its step against ``replay``'s sums, and what a policy can (not) reach through the view."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gsc_replay.env import (
    ACTION_FS,
    ACTION_FULL,
    ACTION_NOTHING,
    ACTION_SETS,
    ACTIONS,
    ReplayConfig,
    ReplayEnv,
    RowSpec,
    SenderView,
    StepResult,
    make_rows,
)
from gsc_replay.errors import GscError
from gsc_replay.logs.trajectory import Trajectory, load_trajectory
from gsc_replay.policies import baselines as B
from gsc_replay.replay import replay
from gsc_replay.sim import features as F
from gsc_replay.sim.twin import TwinBatch
from tests.conftest import DEFAULT_DATASET

SEEDS = [3, 4]


@pytest.fixture(scope="module")
def short_log() -> Trajectory:
    return load_trajectory(DEFAULT_DATASET / "pick_toss_seed1.mcap").head(600)


def test_step_results_sum_to_replays_per_seed_records(short_log):
    pols = {"per3": B.make_policy("periodic", 3), "petc": B.make_policy("petc", 4)}
    variants = ("wired", "wireless", "fs", "per3", "petc")
    r = replay(short_log, variants, SEEDS, policies=pols)["variants"]
    # the same rows driven by hand, with fresh policies
    pols = {"per3": B.make_policy("periodic", 3), "petc": B.make_policy("petc", 4)}
    rows = make_rows(variants, SEEDS, pols)
    env = ReplayEnv(short_log, rows, SEEDS, ReplayConfig())
    view = env.reset()
    idx = {v: np.array([k for k, x in enumerate(rows) if x.variant == v]) for v in pols}
    for v, i in idx.items():
        pols[v].reset(view, i)
    sums = {k: np.zeros(len(rows)) for k in ("nbytes", "sent", "delivered", "e_q", "e_dq", "obj_err")}
    for t in range(short_log.n_slots):
        assert view.t == t
        send = np.zeros(len(rows), dtype=bool)  # False on ungated rows: they send what they have anyway
        for v, i in idx.items():
            send[i] = pols[v].decide(view, i)
        res = env.step(send)
        assert isinstance(res, StepResult) and res.t == t
        assert np.array_equal(res.sent, res.features != 0)
        assert np.array_equal(res.nbytes, F.FEATURE_BYTES[res.features])
        assert not (res.delivered & ~res.sent).any() and not (res.acked & ~res.delivered).any()
        for k in sums:
            sums[k] += getattr(res, k)
    assert env.done and view.t == short_log.n_slots
    with pytest.raises(GscError, match="no slot after the last"):
        env.step(None)
    n = short_log.n_slots
    for k, row in enumerate(rows):
        rec = next(x for x in r[row.variant]["per_seed"] if x["seed"] == row.seed)
        assert rec["cumulative_load_bytes"] == sums["nbytes"][k]
        assert rec["packets_sent"] == sums["sent"][k]
        assert rec["packets_delivered"] == sums["delivered"][k]
        assert rec["mean_angle_error"] == sums["e_q"][k] / n  # the same arithmetic in the same order
        assert rec["mean_velocity_error"] == sums["e_dq"][k] / n
        assert rec["mean_object_error_m"] == sums["obj_err"][k] / n
    # ungated rows sent what they had although their mask entries were False (and matched replay's above)
    assert r["wireless"]["packets_sent"] == n and r["fs"]["packets_sent"] > r["per3"]["packets_sent"]


def test_the_message_is_fs_before_gating(short_log):
    rows = [RowSpec("fs", 0, 0, "fs"), RowSpec("gated", 0, 0, "fs", gated=True), RowSpec("wireless", 0, 0, "wireless")]
    env = ReplayEnv(short_log, rows, [0], ReplayConfig())
    with pytest.raises(GscError, match="reset"):
        env.step(None)
    env.reset()
    fs_sent = 0
    for _ in range(100):
        m = env.message
        assert m[0] == m[1] and m[2] == F.FEAT_FULL  # FS's message, the same on both FS rows
        res = env.step(np.array([False, False, False]))
        assert res.features.tolist() == [m[0], 0, m[2]]  # only the gated row obeys the mask
        assert res.fs_phase[2] == 0
        fs_sent += m[0] != 0
    assert fs_sent > 50


def _walk(obj, depth: int = 0):
    """Everything reachable from ``obj``'s public attributes (and their public attributes, two levels)."""
    for name in dir(obj):
        if name.startswith("_"):
            continue
        val = getattr(obj, name)
        yield name, val
        if depth < 1 and not isinstance(val, (np.ndarray, int, float)):
            yield from _walk(val, depth + 1)


def test_a_policy_cannot_reach_the_engine_through_the_view(short_log):
    rows = make_rows(("wireless", "p"), [0, 1], {"p": None})
    env = ReplayEnv(short_log, rows, [0, 1], ReplayConfig())
    view = env.reset()
    env.step(None)
    assert isinstance(view, SenderView)
    assert not hasattr(view, "__dict__")  # nothing can be hung on it, nothing sits in it but one private slot
    public = {n for n in dir(view) if not n.startswith("_")}
    assert public == {"t", "n_rows", "q", "dq", "observation", "last_delivered", "since_delivery", "delivered_q",
                      "delivered_dq", "ack_gripper", "predicted_errors"}
    for name, val in _walk(view):
        assert not isinstance(val, (ReplayEnv, Trajectory, TwinBatch)), name
    arrays = {n: getattr(view, n) for n in ("q", "dq", "last_delivered", "since_delivery", "delivered_q",
                                            "delivered_dq", "ack_gripper")}
    arrays["observation"] = view.observation(np.arange(4))
    for name, a in arrays.items():
        assert isinstance(a, np.ndarray) and not a.flags.writeable, name
        assert a.base is None, name  # a copy: no way back to the env's (or the log's) own arrays
        with pytest.raises(ValueError, match="read-only"):
            a[...] = 0
    # the robot's own measurement of the current slot, and nothing later
    assert np.array_equal(view.q, short_log.q[1]) and np.array_equal(view.dq, short_log.dq[1])
    assert view.observation(np.arange(4)).shape == (4, 16)


def test_the_action_codes():
    assert (ACTION_NOTHING, ACTION_FS, ACTION_FULL) == (0, 1, 2) and ACTIONS == (0, 1, 2)
    assert ACTION_SETS == {"paper": (0, 1), "full": (0, 1, 2), "no_fs": (0, 2)}


def _results_equal(a: StepResult, b: StepResult) -> None:
    for name in StepResult.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None and y is None) or np.array_equal(x, y), name


def test_action_code_1_is_the_send_mask_exactly(short_log):
    """Codes 0/1 give the bool mask's results on the same seeds, slot by slot, and the same twins."""
    rows = make_rows(("wireless", "a", "b"), SEEDS, {"a": None, "b": None})
    mask = np.random.default_rng(2).random((short_log.n_slots, len(rows))) < 0.5
    envs = [ReplayEnv(short_log, rows, SEEDS, ReplayConfig()) for _ in range(2)]
    for e in envs:
        e.reset()
    for t in range(short_log.n_slots):
        by_mask = envs[0].step(mask[t])
        by_code = envs[1].step(np.where(mask[t], ACTION_FS, ACTION_NOTHING).astype(np.int64))
        _results_equal(by_mask, by_code)
    a, b = envs[0].twin_state(), envs[1].twin_state()
    for name in ("q", "dq", "gripper_closed", "obj_pos"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(envs[0].ack_gripper, envs[1].ack_gripper)


def test_action_code_2_sends_the_full_message_and_the_twin_gets_every_feature(short_log):
    """A gated row that always takes action 2 sends Wireless's 44 B message: its twin is the Wireless twin of
    the same channel seed, number for number; mixed codes send nothing, FS's message or the full one."""
    rows = [RowSpec("full", 5, 0, "fs", gated=True), RowSpec("mixed", 5, 0, "fs", gated=True),
            RowSpec("wireless", 5, 0, "wireless")]
    env = ReplayEnv(short_log, rows, [5], ReplayConfig())
    env.reset()
    codes = np.random.default_rng(4).integers(0, 3, short_log.n_slots)
    seen = set()
    for t in range(short_log.n_slots):
        m = env.message
        res = env.step(np.array([ACTION_FULL, codes[t], ACTION_NOTHING], dtype=np.int8))
        assert res.features[0] == F.FEAT_FULL and res.nbytes[0] == F.BYTES_FULL == 44
        assert res.features[1] == (0, m[1], F.FEAT_FULL)[codes[t]]
        assert res.nbytes[1] == F.FEATURE_BYTES[res.features[1]] and res.sent[1] == (res.features[1] != 0)
        seen.add(int(codes[t]))
        for name in ("features", "nbytes", "sent", "delivered", "acked", "e_q", "e_dq", "obj_err"):
            assert getattr(res, name)[0] == getattr(res, name)[2], name  # the Wireless row (its code ignored)
    assert seen == {0, 1, 2}
    tw = env.twin_state()
    assert np.array_equal(tw.q[0], tw.q[2]) and np.array_equal(tw.obj_pos[0], tw.obj_pos[2])
    assert tw.gripper_closed[0] == tw.gripper_closed[2]


def test_bad_action_codes_are_refused(short_log):
    rows = make_rows(("wireless", "a"), [0], {"a": None})
    env = ReplayEnv(short_log, rows, [0], ReplayConfig())
    env.reset()
    with pytest.raises(GscError, match="action code 3 on a gated row"):
        env.step(np.array([0, 3]))
    with pytest.raises(GscError, match="action code -1"):
        env.step(np.array([0, -1]))
    with pytest.raises(GscError, match="integer action codes of shape \\(2,\\)"):
        env.step(np.array([0.0, 1.0]))
    env.step(np.array([7, 2]))  # an ungated row's entry does not count
    assert env.t == 1


def test_the_full_message_of_a_joints_only_log_is_the_joint_angles(short_log):
    tr = dataclasses.replace(short_log.head(50), force=None, gripper_closed=None, gripper_width=None)
    rows = make_rows(("wireless", "a"), [0], {"a": None})
    env = ReplayEnv(tr, rows, [0], ReplayConfig())
    assert env.joints_only
    env.reset()
    for code in (ACTION_FULL, ACTION_FS, ACTION_NOTHING):
        res = env.step(np.array([0, code]))
        assert res.features[1] == (0, F.FEAT_Q, F.FEAT_Q)[code] and res.nbytes[1] == (0, 28, 28)[code]
