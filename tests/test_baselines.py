"""Non-learning temporal policies: hand-computed decisions, identities on a real replay, tuning, header bytes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay.policies import baselines as B
from gsc_replay.cli import main
from gsc_replay.errors import ConfigError
from gsc_replay.results import CONSTRAINTS, Constraint
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.logs.trajectory import load_trajectory
from tests.conftest import REPO

LOG = REPO / "datasets" / "default" / "pick_place_seed3.mcap"


def engine(t, q, dq, delivered_q, delivered_dq, predicted=None, since=None):
    return SimpleNamespace(t=t, traj=SimpleNamespace(q=q, dq=dq), delivered_q=np.asarray(delivered_q, float),
                           delivered_dq=np.asarray(delivered_dq, float),
                           predicted_errors=lambda t_, rows: None if predicted is None else (
                               predicted[0][rows], predicted[1][rows]), since_delivery=since)


def test_periodic_by_hand():
    p = B.make_policy("periodic", 3)
    sends = []
    for t in range(7):
        p.bind(engine(t, None, None, np.zeros((2, 7)), np.zeros((2, 7))), np.array([0, 1]))
        sends.append(p.decide(np.zeros((2, 16)), np.ones(2, bool)).tolist())
    assert sends == [[True, True], [False, False], [False, False], [True, True], [False, False], [False, False],
                     [True, True]]


def test_send_on_delta_by_hand():
    q = np.zeros((1, 7))
    q[0, 3] = 0.010
    last = np.zeros((3, 7))
    last[1, 3] = 0.0095  # moved 0.0005 since its last delivery
    last[2, 3] = -0.01   # moved 0.02
    p = B.make_policy("delta", 0.005)
    p.bind(engine(0, q, np.zeros((1, 7)), last, np.zeros((3, 7))), np.arange(3))
    assert p.decide(np.zeros((3, 16)), np.ones(3, bool)).tolist() == [True, False, True]


def test_weber_by_hand():
    dq = np.zeros((1, 7))
    dq[0, :2] = [0.30, 0.40]  # |dq| = 0.5
    last = np.zeros((2, 7))
    last[0, :2] = [0.30, 0.38]  # change 0.02 < 0.1 * 0.484 + 1e-3
    last[1, :2] = [0.10, 0.10]  # change 0.36 > 0.1 * 0.141 + 1e-3
    p = B.make_policy("weber", 0.1)
    p.bind(engine(0, np.zeros((1, 7)), dq, np.zeros((2, 7)), last), np.arange(2))
    assert p.decide(np.zeros((2, 16)), np.ones(2, bool)).tolist() == [False, True]


def test_shadow_by_hand():
    # predicted errors in units of the strict allowed increases (2e-5 angle, 5e-5 velocity)
    pred = (np.array([1e-5, 5e-5, 1e-6]), np.array([1e-5, 1e-5, 2e-4]))
    p = B.make_policy("shadow", 1.5)
    p.bind(engine(0, None, None, np.zeros((3, 7)), np.zeros((3, 7)), pred), np.arange(3))
    # row 0: max(0.5, 0.2) < 1.5; row 1: 2.5 > 1.5; row 2: 4 > 1.5
    assert p.decide(np.zeros((3, 16)), np.ones(3, bool)).tolist() == [False, True, True]


def test_petc_by_hand():
    # k = 4: due once 4 slots have passed since the last ACK'd delivery (since_delivery counts the slots
    # after it, so 3 or more); sent only if a predicted error exceeds PETC_IDLE (0.1) strict units
    since = np.array([2.0, 3.0, 3.0, 9.0, 3.0])
    pred = (np.array([1e-5, 1e-5, 1e-6, 1e-6, 1e-6]), np.array([0.0, 0.0, 1e-6, 6e-6, 4e-6]))
    p = B.make_policy("petc", 4)
    p.bind(engine(0, None, None, np.zeros((5, 7)), np.zeros((5, 7)), pred, since), np.arange(5))
    # row 0: not due; row 1: due, angle 0.5 units; row 2: due, 0.05 and 0.02 units (idle); row 3: due,
    # velocity 0.12 units; row 4: due, max(0.05, 0.08) below 0.1 (idle)
    assert p.decide(np.zeros((5, 16)), np.ones(5, bool)).tolist() == [False, True, False, True, False]


def test_bad_parameters():
    with pytest.raises(ConfigError, match="must be a positive number"):
        B.make_policy("delta", -0.1)
    with pytest.raises(ConfigError, match="integer >= 1"):
        B.make_policy("periodic", 2.5)
    with pytest.raises(ConfigError, match="unknown policy family"):
        B.make_policy("random", 1)
    with pytest.raises(ConfigError, match="is not FAMILY=VALUE"):
        B.parse_policy_spec("periodic:4")
    r = CliRunner().invoke(main, ["replay", str(LOG), "--policy", "delta=-1"])
    assert r.exit_code == 2 and "must be a positive number" in r.output and "Traceback" not in r.output


@pytest.fixture(scope="module")
def short_log():
    return load_trajectory(LOG).head(1500)


def test_policies_on_a_real_replay(short_log):
    pols = {f"per{k}": B.make_policy("periodic", k) for k in (1, 2, 4, 8)}
    pols["shadow"] = B.make_policy("shadow", 1.0)
    r = replay(short_log, ("wireless", "fs") + tuple(pols), [0, 1], policies=pols)
    v = r["variants"]
    # periodic with k = 1 is FS itself, slot for slot
    assert v["per1"]["per_seed"] == v["fs"]["per_seed"]
    loads = [v[f"per{k}"]["cumulative_load_bytes"] for k in (1, 2, 4, 8)]
    errs = [v[f"per{k}"]["velocity_error_increase_pct"] for k in (1, 2, 4, 8)]
    assert loads == sorted(loads, reverse=True) and errs == sorted(errs)
    assert v["per4"]["packets_sent"] <= np.ceil(1500 / 4)
    # the shadow trigger sends less than FS and keeps the velocity error within a few of its units
    assert v["shadow"]["packets_sent"] < v["fs"]["packets_sent"]
    assert v["shadow"]["velocity_error_increase_pct"] < 0.05


def test_petc_resends_after_a_loss(short_log):
    pols = {"petc": B.make_policy("petc", 8)}
    r = replay(short_log, ("wireless", "fs", "petc"), [3], trace=True, policies=pols)
    tr = r["trace"]
    row = tr["rows"]["variant"].index("petc")
    sent = np.flatnonzero(tr["bytes"][row] > 0)
    deliv = tr["delivered"][row]
    lost = [s for s in sent if not deliv[s]]
    assert lost, "seed 3 loses at least one of these packets"
    # a lost packet is sent again in the very next slot (the ACK is known by then) ...
    for s in lost:
        assert s + 1 in set(sent)
    # ... and a delivered one is followed by at least 7 quiet slots
    delivered = [s for s in sent if deliv[s]]
    gaps = np.diff(delivered)
    assert gaps.min() >= 8
    # never more often than FS, never more than every 8 slots plus the resends
    assert len(sent) <= np.ceil(1500 / 8) + len(lost)


def test_tune_finds_the_largest_feasible_period(short_log):
    c = Constraint("t", 0.002, 0.005)
    out = B.tune("periodic", [short_log], [c, CONSTRAINTS["relaxed"]], [10_000, 10_001], ReplayConfig(), rounds=3,
                 per_round=6)
    k = out["t"]["value"]
    assert k is not None and out["t"]["met_fraction"] == 1.0
    assert out["relaxed"]["value"] >= k  # a looser constraint never gets a smaller period
    # k meets the constraint on the tuning runs and k + 1 does not (checked independently)
    pols = {"k": B.make_policy("periodic", k), "k1": B.make_policy("periodic", k + 1)}
    r = replay(short_log, ("wireless",) + tuple(pols), [10_000, 10_001], policies=pols)
    from gsc_replay.results import constraint_met

    assert all(constraint_met(x, c) for x in r["variants"]["k"]["per_seed"])
    assert not all(constraint_met(x, c) for x in r["variants"]["k1"]["per_seed"])
    # a margin asks for room below the constraint: never a longer period
    tight = B.tune("periodic", [short_log], [c], [10_000, 10_001], ReplayConfig(), rounds=3, per_round=6, margin=0.5)
    assert tight["t"]["value"] is not None and tight["t"]["value"] <= k


def test_unreachable_constraint_is_reported_not_raised(short_log):
    tiny = Constraint("tiny", 1e-9, 1e-9)
    out = B.tune("shadow", [short_log.head(400)], [tiny], [10_000], ReplayConfig(), rounds=1, per_round=3)
    assert out["tiny"]["value"] is None and out["tiny"]["met_fraction"] == 0.0


def test_header_bytes_make_temporal_selection_matter_more(short_log):
    res = {}
    for h in (0, 64):
        pols = {"per4": B.make_policy("periodic", 4)}
        r = replay(short_log, ("wireless", "fs", "per4"), [0], ReplayConfig(header_bytes=h), policies=pols)
        res[h] = {k: r["variants"][k] for k in ("wireless", "fs", "per4")}
    # the accounting: every sent packet carries the header
    for h in (0, 64):
        w = res[h]["wireless"]
        assert w["cumulative_load_bytes"] == (44 + h) * w["packets_sent"]
    fs0, fs64 = res[0]["fs"]["load_reduction_pct"], res[64]["fs"]["load_reduction_pct"]
    t64 = res[64]["per4"]["load_reduction_pct"] - fs64  # what temporal selection adds on top of FS
    assert fs64 < fs0 - 10  # feature selection saves payload only: the header dilutes it
    assert t64 > 2 * fs64  # dropping whole packets saves the header too
    with pytest.raises(ConfigError, match="header bytes"):
        ReplayConfig(header_bytes=-1)


class _Pairs(B._Bound):
    """Two sends ``gap`` slots apart in every 8 slots (a probe of the twin's estimate, not a policy on offer)."""

    gap = 1

    def decide(self, obs, has_message):
        t = self.eng.t
        return np.full(len(obs), t % 8 in (0, self.gap))


def test_deliveries_one_slot_apart_spoil_the_velocity_estimate():
    # Why policies that resend after a lost ACK break their constraints: at the same rate (2 in 8 slots),
    # two deliveries 1 slot apart give the twin a worse velocity estimate than evenly spaced ones.
    log = load_trajectory(REPO / "datasets" / "default" / "push_pull_seed3.mcap").head(3000)
    pols = {"even": B.make_policy("periodic", 4), "pairs": _Pairs(8)}
    r = replay(log, ("wireless",) + tuple(pols), [0, 1], policies=pols)["variants"]
    assert abs(r["pairs"]["packets_sent"] - r["even"]["packets_sent"]) <= 1  # the same rate
    assert r["pairs"]["velocity_error_increase_pct"] > 1.5 * r["even"]["velocity_error_increase_pct"]
    assert r["pairs"]["angle_error_increase_pct"] < r["even"]["angle_error_increase_pct"]
