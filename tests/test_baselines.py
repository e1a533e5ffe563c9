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
    """A real environment of ``n_rows`` gated FS rows under channel seed 0. The sender's own predictions are
    against the readings it sees, so the checks of those predictions measure the twins against the readings."""
    env = ReplayEnv(log, [RowSpec(f"r{k}", 0, 0, "fs", gated=True) for k in range(n_rows)], [0],
                    ReplayConfig(error_reference="readings"))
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


def test_tune_keeps_the_least_load_value_of_the_grid_that_meets_the_constraint(short_log):
    c = Constraint("t", 0.002, 0.005)
    ks = [1.0, 2.0, 3.0, 4.0, 6.0, 8.0]
    out = B.tune("periodic", [short_log], [c, CONSTRAINTS["relaxed"]], [10_000, 10_001], ReplayConfig(),
                 values=ks, frontier=True)
    k = out["t"]["value"]
    assert k is not None and out["t"]["met_fraction"] == 1.0 and out["t"]["evaluated"] == len(ks)
    assert out["relaxed"]["value"] >= k  # a looser constraint never gets less load reduction
    front = out["frontier"]
    assert [p["value"] for p in front] == ks
    assert set(front[0]) == {"value", "load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct",
                             "mean_angle_error", "mean_velocity_error", "met_fraction"}
    assert set(front[0]["met_fraction"]) == {"t", "relaxed"}
    # k meets the constraint on every tuning run, and no grid value with more load reduction does (checked
    # independently)
    pols = {f"k{v:g}": B.make_policy("periodic", v) for v in ks}
    r = replay(short_log, ("wireless", *pols), [10_000, 10_001], policies=pols)
    runs = {v: r["variants"][f"k{v:g}"]["per_seed"] for v in ks}
    assert all(constraint_met(x, c) for x in runs[k])
    lr = {v: np.mean([x["load_reduction_pct"] for x in runs[v]]) for v in ks}
    assert all(not all(constraint_met(x, c) for x in runs[v]) for v in ks if lr[v] > lr[k])
    for p in front:  # the frontier's means are the runs' means
        assert p["load_reduction_pct"] == pytest.approx(lr[p["value"]], rel=1e-12)
        assert p["met_fraction"]["t"] == np.mean([constraint_met(x, c) for x in runs[p["value"]]])
    # a margin asks for room below the constraint: never more load reduction
    tight = B.tune("periodic", [short_log], [c], [10_000, 10_001], ReplayConfig(), values=ks, margin=0.5)
    assert "frontier" not in tight
    assert tight["t"]["value"] is not None and lr[tight["t"]["value"]] <= lr[k]


def _synthetic_replays(curve):
    """A stand-in for replay_episodes whose every run of value v has load reduction 10 v % and the velocity
    increase ``curve(v)`` (angle increase 0)."""
    def fake(trajs, variants, seeds, cfg, policies):
        out = []
        for ss in seeds:
            rec = {}
            for name in variants:
                v = float(name.partition("@")[2] or 0.0)  # Wireless: 0
                inc = curve(v) if v else 0.0
                rec[name] = [{"seed": s, "load_reduction_pct": 10.0 * v, "angle_error_increase_pct": 0.0,
                              "velocity_error_increase_pct": inc + 1e-4 * k, "mean_angle_error": 1e-6,
                              "mean_velocity_error": 1e-3 + inc / 100} for k, s in enumerate(ss)]
            out.append(rec)
        return out
    return fake


class _Episode:
    """An episode stand-in for the synthetic replays (tune_families only cuts it to ``max_slots``)."""

    def head(self, n):
        return self


def test_grid_tuning_finds_a_feasible_value_beyond_an_infeasible_hump(monkeypatch):
    """A non-monotone curve (as periodic's velocity increase on the default dataset): values 1-3 and 7-8 meet
    the constraint, 4-6 do not. The grid keeps 8, where a bisection stops below the hump."""
    hump = {1: 0.001, 2: 0.002, 3: 0.003, 4: 0.007, 5: 0.009, 6: 0.006, 7: 0.004, 8: 0.0035, 9: 0.02, 10: 0.03}
    monkeypatch.setattr(B, "replay_episodes", _synthetic_replays(lambda v: hump[int(v)]))
    c = Constraint("t", 0.002, 0.005)
    out = B.tune_families(("periodic", "petc"), [_Episode()], [c], [0, 1], ReplayConfig(),
                          values={"periodic": range(1, 11), "petc": range(1, 4)}, frontier=True)
    assert out["periodic"]["t"]["value"] == 8.0
    assert out["periodic"]["t"]["training_load_reduction_pct"] == pytest.approx(80.0)
    assert out["periodic"]["t"]["met_fraction"] == 1.0 and out["periodic"]["t"]["evaluated"] == 10
    assert out["petc"]["t"]["value"] == 3.0  # each family sees its own values only
    front = out["periodic"]["frontier"]
    assert [p["value"] for p in front] == [float(v) for v in range(1, 11)]
    assert [p["met_fraction"]["t"] for p in front] == [1, 1, 1, 0, 0, 0, 1, 1, 0, 0]
    assert front[4]["velocity_error_increase_pct"] == pytest.approx(0.009 + 0.5e-4)
    # with the margin, 8's runs (0.0035, 0.0036) break 0.7 x 0.005 = 0.0035 and 3's (0.003, 0.0031) do not
    tight = B.tune("periodic", [_Episode()], [c], [0, 1], ReplayConfig(), values=range(1, 11), margin=0.7)
    assert tight["t"]["value"] == 3.0


def test_choose_takes_the_most_load_reduction_not_the_largest_value():
    runs = {1.0: [{"load_reduction_pct": 50.0, "angle_error_increase_pct": 0.0, "velocity_error_increase_pct": 0.0}],
            2.0: [{"load_reduction_pct": 40.0, "angle_error_increase_pct": 0.0, "velocity_error_increase_pct": 0.0}]}
    assert B.choose(runs, [Constraint("t", 1.0, 1.0)])["t"]["value"] == 1.0


def test_the_grids_span_each_familys_range():
    for name, fam in B.FAMILIES.items():
        g = B.grid(name)
        assert g[0] == pytest.approx(fam.lo) and g[-1] == pytest.approx(fam.hi) and g == sorted(set(g))
        if fam.integer:
            assert g[:16] == [float(v) for v in range(1, 17)] and all(v == int(v) for v in g)
        else:  # GRID_PER_DECADE steps per decade
            assert np.allclose(np.diff(np.log10(g)), 1 / B.GRID_PER_DECADE)


def test_tuning_families_together_gives_each_familys_own_result(short_log, monkeypatch):
    """tune_families replays every family's grid values in the same replays: each family's result must be
    exactly what tuning it alone gives (rows are independent), with one replay instead of one per family."""
    log = short_log.head(600)
    cons = [Constraint("t", 0.002, 0.005), CONSTRAINTS["relaxed"]]
    fams = ("periodic", "shadow", "petc")
    vals = {"periodic": [1, 2, 4, 8], "shadow": [0.1, 1.0, 10.0], "petc": [2, 4, 8]}
    calls = []
    real = B.replay_episodes

    def counted(*a, **k):
        calls.append(len(a[1]))
        return real(*a, **k)

    monkeypatch.setattr(B, "replay_episodes", counted)
    together = B.tune_families(fams, [log], cons, [10_000, 10_001], ReplayConfig(), margin=0.8, values=vals,
                               frontier=True)
    n_together = len(calls)
    alone = {f: B.tune(f, [log], cons, [10_000, 10_001], ReplayConfig(), margin=0.8, values=vals[f], frontier=True)
             for f in fams}
    assert together == alone
    assert n_together == 1 and len(calls) - n_together == 3  # one replay instead of one per family
    assert calls[0] == 1 + sum(len(v) for v in vals.values())  # Wireless and every family's values
    assert any(together[f][c.name]["value"] is not None for f in fams for c in cons)


def test_unreachable_constraint_is_reported_not_raised(short_log, monkeypatch):
    # on noisy angles sending less can lower the error below Wireless's, so that no positive constraint is
    # unreachable by data alone: make every run break it
    tiny = Constraint("tiny", 1e-9, 1e-9)
    monkeypatch.setattr(B, "constraint_met", lambda rec, c: False)
    out = B.tune("shadow", [short_log.head(400)], [tiny], [10_000], ReplayConfig(), values=[0.1, 1.0, 10.0])
    assert out["tiny"]["value"] is None and out["tiny"]["met_fraction"] == 0.0
    assert out["tiny"]["training_load_reduction_pct"] is None and out["tiny"]["evaluated"] == 3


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
