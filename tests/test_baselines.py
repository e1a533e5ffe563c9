"""Non-learning temporal policies: hand-computed decisions, identities on a real replay, tuning, header bytes."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.env import ReplayConfig, ReplayEnv, RowSpec, SenderView
from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies import baselines as B
from gsc_replay.replay import replay
from gsc_replay.results import CONSTRAINTS, Constraint, constraint_met
from gsc_replay.sim import features as F
from gsc_replay.sim.twin import TwinConfig
from tests.conftest import REPO

LOG = REPO / "datasets" / "default" / "pick_place_seed3.mcap"


def _env(log, n_rows: int) -> tuple[ReplayEnv, SenderView]:
    """A real environment of ``n_rows`` gated FS rows under channel seed 0."""
    env = ReplayEnv(log, [RowSpec(f"r{k}", 0, 0, "fs", gated=True) for k in range(n_rows)], [0], ReplayConfig())
    return env, env.reset()


def _drive(env, patterns, slots: int) -> list:
    """Step ``slots`` slots; row k sends when ``patterns[k](t)``. Returns the step results."""
    return [env.step(np.array([p(t) for p in patterns])) for t in range(slots)]


def _last_q_delivery(hist, k: int) -> int | None:
    """The last slot whose packet carried angles to row k's twin and was ACK'd, by hand from the step results."""
    got = [r.t for r in hist if r.acked[k] and r.features[k] & F.FEAT_Q]
    return got[-1] if got else None


ALWAYS, NEVER = (lambda t: True), (lambda t: False)
T = 300  # the slot decided by hand (the arm is moving: pick_place_seed3)
ROWS = np.arange(3)


def test_periodic_by_hand(short_log):
    env, view = _env(short_log, 2)
    p = B.make_policy("periodic", 3)
    p.reset(view, np.arange(2))
    sends = []
    for _ in range(7):
        sends.append(p.decide(view, np.arange(2)).tolist())
        env.step(np.array(sends[-1]))
    assert sends == [[True, True], [False, False], [False, False], [True, True], [False, False], [False, False],
                     [True, True]]


def test_send_on_delta_by_hand(short_log):
    env, view = _env(short_log, 3)
    hist = _drive(env, [ALWAYS, NEVER, lambda t: t == 0], T)
    # by hand: the angles each twin last got (slot 0's if none), and how far the arm has moved since
    last = [_last_q_delivery(hist, k) for k in ROWS]
    moved = np.array([np.abs(short_log.q[T] - short_log.q[0 if s is None else s]).max() for s in last])
    assert last[0] == T - 1 and moved[0] < moved[1] / 10
    delta = float(np.sqrt(moved[0] * moved[1]))
    assert B.make_policy("delta", delta).decide(view, ROWS).tolist() == (moved > delta).tolist() == [False, True, True]
    # and one row at a time, in any order
    assert B.make_policy("delta", delta).decide(view, np.array([1])).tolist() == [True]


def test_weber_by_hand(short_log):
    env, view = _env(short_log, 3)
    hist = _drive(env, [ALWAYS, NEVER, lambda t: t == 0], T)
    last = [_last_q_delivery(hist, k) for k in ROWS]
    ref = np.array([short_log.dq[0 if s is None else s] for s in last])  # the velocity when those angles went out
    change = np.linalg.norm(short_log.dq[T] - ref, axis=1)
    k = 0.5
    expected = change > k * np.linalg.norm(ref, axis=1) + B.WEBER_FLOOR
    assert B.make_policy("weber", k).decide(view, ROWS).tolist() == expected.tolist()
    assert expected[0] != expected[1]  # the row that sends in every slot stays quiet, the silent one does not


def test_shadow_by_hand(short_log):
    env, view = _env(short_log, 3)
    _drive(env, [ALWAYS, NEVER, lambda t: t % 5 == 0], T)
    pred = view.predicted_errors(ROWS)
    quiet = env.step(np.zeros(3, bool))  # nothing arrives in slot T: the twins do what the sender predicted
    assert np.allclose(pred[0], quiet.e_q, rtol=1e-2) and np.allclose(pred[1], quiet.e_dq, rtol=1e-2)
    units = np.maximum(quiet.e_q / 2e-5, quiet.e_dq / 5e-5)  # strict units (0.002 %, 0.005 %)
    theta = float(np.sqrt(units[0] * units[2]))
    env, view = _env(short_log, 3)  # again, to decide slot T
    _drive(env, [ALWAYS, NEVER, lambda t: t % 5 == 0], T)
    assert B.make_policy("shadow", theta).decide(view, ROWS).tolist() == (units > theta).tolist() == [False, True, True]


def test_petc_by_hand(short_log, monkeypatch):
    # k = 4: due once 4 slots have passed since the last ACK'd delivery (since_delivery counts the slots after
    # it, so 3 or more); then sent only if the twin's predicted error exceeds PETC_IDLE (0.1) strict units
    pats = [ALWAYS, NEVER, lambda t: t < T - 3, lambda t: t < T - 2]
    env, view = _env(short_log, 4)
    hist = _drive(env, pats, T)
    since = np.array([next((T - 1 - r.t for r in reversed(hist) if r.acked[k]), T) for k in range(4)])
    assert since.tolist() == [0, T, 3, 2]
    quiet = env.step(np.zeros(4, bool))
    units = np.maximum(quiet.e_q / 2e-5, quiet.e_dq / 5e-5)
    env, view = _env(short_log, 4)
    _drive(env, pats, T)
    rows = np.arange(4)
    # row 0: not due; rows 1 and 2: due, and off by more than 0.1 units; row 3: not due
    expected = (since >= 3) & (units > B.PETC_IDLE)
    assert B.make_policy("petc", 4).decide(view, rows).tolist() == expected.tolist() == [False, True, True, False]
    # an idle bound between rows 2 and 1: row 2 is due but its twin close enough (idle)
    assert units[2] < units[1] / 10
    monkeypatch.setattr(B, "PETC_IDLE", float(np.sqrt(units[1] * units[2])))
    assert B.make_policy("petc", 4).decide(view, rows).tolist() == [False, True, False, False]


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
    r = replay(short_log, ("wireless", "fs", *pols), [0, 1], policies=pols)
    v = r["variants"]
    # periodic with k = 1 is FS itself, slot for slot
    assert v["per1"]["per_seed"] == v["fs"]["per_seed"]
    loads = [v[f"per{k}"]["cumulative_load_bytes"] for k in (1, 2, 4, 8)]
    errs = [v[f"per{k}"]["velocity_error_increase_pct"] for k in (1, 2, 4, 8)]
    # fewer messages: less load and more error than FS itself (on noisy angles the error need not grow
    # with every k: a Kalman estimate from fewer noisy samples can be smoother)
    assert loads == sorted(loads, reverse=True) and all(e > errs[0] for e in errs[1:])
    assert v["per4"]["packets_sent"] <= np.ceil(1500 / 4)
    # the shadow trigger sends less than FS and keeps the velocity error within a few of its units
    assert v["shadow"]["packets_sent"] <= v["fs"]["packets_sent"]  # on noisy angles it fires on every message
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
    r = replay(short_log, ("wireless", *pols), [10_000, 10_001], policies=pols)

    assert all(constraint_met(x, c) for x in r["variants"]["k"]["per_seed"])
    assert not all(constraint_met(x, c) for x in r["variants"]["k1"]["per_seed"])
    # a margin asks for room below the constraint: never a longer period
    tight = B.tune("periodic", [short_log], [c], [10_000, 10_001], ReplayConfig(), rounds=3, per_round=6, margin=0.5)
    assert tight["t"]["value"] is not None and tight["t"]["value"] <= k


def test_tuning_families_together_gives_each_familys_own_result(short_log, monkeypatch):
    """tune_families replays every family's candidates in the same replays: each family's result must be
    exactly what tuning it alone gives (rows are independent), with fewer replays."""
    log = short_log.head(600)
    cons = [Constraint("t", 0.002, 0.005), CONSTRAINTS["relaxed"]]
    fams = ("periodic", "shadow", "petc")
    calls = []
    real = B.replay_episodes

    def counted(*a, **k):
        calls.append(len(a[1]))
        return real(*a, **k)

    monkeypatch.setattr(B, "replay_episodes", counted)
    together = B.tune_families(fams, [log], cons, [10_000, 10_001], ReplayConfig(), rounds=2, per_round=4,
                               margin=0.8)
    n_together = len(calls)
    alone = {f: B.tune(f, [log], cons, [10_000, 10_001], ReplayConfig(), rounds=2, per_round=4, margin=0.8)
             for f in fams}
    assert together == alone
    assert n_together == 2 and len(calls) - n_together == 6  # one replay per round instead of one per family
    assert any(r["value"] is not None for f in fams for r in together[f].values())


def test_unreachable_constraint_is_reported_not_raised(short_log, monkeypatch):
    # on noisy angles sending less can lower the error below Wireless's, so that no positive constraint is
    # unreachable by data alone: make every run break it
    tiny = Constraint("tiny", 1e-9, 1e-9)
    monkeypatch.setattr(B, "constraint_met", lambda rec, c: False)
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


class _Pairs(B._Baseline):
    """Two sends ``gap`` slots apart in every 8 slots (a probe of the twin's estimate, not a policy on offer)."""

    gap = 1

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        return np.full(len(rows), view.t % 8 in (0, self.gap))


def test_deliveries_one_slot_apart_spoil_the_velocity_estimate():
    # Why policies that resend after a lost ACK break their constraints: at the same rate (2 in 8 slots),
    # two deliveries 1 slot apart give the twin a worse velocity estimate than evenly spaced ones.
    log = load_trajectory(REPO / "datasets" / "default" / "push_pull_seed3.mcap").head(3000)
    pols = {"even": B.make_policy("periodic", 4), "pairs": _Pairs(8)}
    last3 = ReplayConfig(twin=TwinConfig(estimator="last3"))  # the estimate this probes (the default copes)
    r = replay(log, ("wireless", *pols), [0, 1], last3, policies=pols)["variants"]
    assert abs(r["pairs"]["packets_sent"] - r["even"]["packets_sent"]) <= 5  # the same rate
    assert r["pairs"]["velocity_error_increase_pct"] > 1.5 * r["even"]["velocity_error_increase_pct"]
