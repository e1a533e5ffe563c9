"""The environment: its step against ``replay``'s sums, and what a policy can (not) reach through the view."""

from __future__ import annotations

import numpy as np
import pytest

from gsc_replay.env import (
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
