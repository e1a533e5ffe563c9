"""The twin's velocity/acceleration estimators: exact on polynomials, robust to angle noise and to uneven spacing."""

from __future__ import annotations

import numpy as np
import pytest

from gsc_replay.env import ReplayConfig
from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies import baselines as B
from gsc_replay.replay import replay
from gsc_replay.sim.channel import ChannelConfig
from gsc_replay.sim.twin import ESTIMATOR_FIELDS, ObjectSpec, TwinBatch, TwinConfig
from tests.conftest import REPO

NONE = ObjectSpec("none", np.zeros(3))
Q0 = np.array([0.1, -0.6, 0.2, -2.1, 0.1, 1.6, 0.8])
DT = 1e-3
SIGMA = 5.5e-6  # rad: a Franka's joint-angle noise at rest


def _velocity(f, t):
    """The backward difference a 1 kHz log holds as the velocity at t."""
    return (f(t) - f(t - DT)) / DT


def _estimates(cfg: TwinConfig, slots, f, rng=None):
    """Feed the angles f(t) (plus noise) at ``slots`` to one twin; its estimate after each delivery."""
    tw = TwinBatch(1, Q0, np.zeros(7), cfg, NONE)
    out = []
    for s in slots:
        q = f(s * DT) + (rng.normal(0, SIGMA, 7) if rng is not None else 0.0)
        tw.receive(s * DT, np.ones(1, bool), q, np.zeros(1, bool), False, np.zeros(1, bool), 0.0)
        with np.errstate(invalid="ignore"):
            _, q2, v, a = tw.estimate()
        out.append((s, q2[0], v[0], a[0]))
    return out


def _smooth(t):
    return Q0 + 0.3 * np.sin(2 * np.pi * 0.8 * t + np.arange(7))


def test_lsq_is_exact_on_a_quadratic_at_irregular_spacings():
    b, a = np.linspace(-0.5, 0.7, 7), np.linspace(2.0, -3.0, 7)

    def f(t):
        return Q0 + b * t + a * t * t / 2

    slots = [0, 1, 5, 6, 13, 14, 15, 22, 30, 31, 40]
    for s, q, v, acc in _estimates(TwinConfig(estimator="lsq"), slots, f)[2:]:
        assert np.abs(q - f(s * DT)).max() < 1e-9
        assert np.abs(v - _velocity(f, s * DT)).max() < 1e-9
        # acceleration to rounding: angles of ~1 rad carry 1e-16 rad, over dt^2 = 1e-6 s^2
        assert np.abs(acc - a).max() < 1e-8
    # last3's chord slope at an 8-slot gap is off by a (8 - 1) dt / 2: the bias lsq removes
    s, q, v, acc = _estimates(TwinConfig(estimator="last3"), slots, f)[-1]
    assert np.abs(v - _velocity(f, s * DT)).max() > 1e-2
    # two deliveries: a line through them, no acceleration (as last3)
    for est in ("last3", "lsq"):
        _, _, v, acc = _estimates(TwinConfig(estimator=est), [0, 3], lambda t: Q0 + b * t)[-1]
        assert np.allclose(v, b, atol=1e-9) and not acc.any()


def _rms_velocity_error(cfg, slots, seed=0):
    est = _estimates(cfg, slots, _smooth, np.random.default_rng(seed))[40:]  # after the window has filled
    return float(np.sqrt(np.mean([(v - _velocity(_smooth, s * DT)) ** 2 for s, _, v, _ in est])))


def test_lsq_is_much_less_sensitive_to_angle_noise():
    slots = range(400)  # every slot delivered (Wired)
    e3, els = (_rms_velocity_error(TwinConfig(estimator="last3"), slots),
               _rms_velocity_error(TwinConfig(estimator="lsq"), slots))
    assert e3 == pytest.approx(np.sqrt(2) * SIGMA / DT, rel=0.15)  # a backward difference of two noisy angles
    assert els < e3 / FACTOR_NOISE


def test_a_second_delivery_one_slot_later_does_not_spoil_lsq():
    single = [s for s in range(600) if s % 8 == 0]
    pairs = [s for s in range(600) if s % 8 in (0, 1)]
    for seed in (0, 1):
        cfg = TwinConfig(estimator="lsq")
        # no worse than without the extra delivery (within 2 %; measured: 0.94x and 1.00x)
        assert _rms_velocity_error(cfg, pairs, seed) < 1.02 * _rms_velocity_error(cfg, single, seed)
    # and it is well below last3's on the same deliveries (measured 1.47e-3 against 1.27e-2 rad/s)
    assert (_rms_velocity_error(TwinConfig(estimator="lsq"), pairs)
            < _rms_velocity_error(TwinConfig(estimator="last3"), pairs) / 4)


FACTOR_NOISE = 4.0
"""Measured (seed 0, every slot delivered): last3 7.66e-3 rad/s RMS, lsq 1.46e-3 (5.2x)."""


def _ack_cost(twin: TwinConfig) -> dict:
    """PETC (k = 4) on push_pull_seed3's first 3000 slots, channel seeds 0-4, with ideal and with 10 % lost ACKs:
    (velocity-error increase %, mean packets sent) for each."""
    log = load_trajectory(REPO / "datasets" / "default" / "push_pull_seed3.mcap").head(3000)
    inc = {}
    for ack_loss in (0.0, 0.1):
        # one thread: the lossy run steps a second twin batch (the sender's copy), and two batches on two threads
        # each run far slower on a busy machine (the results are the same)
        cfg = ReplayConfig(channel=ChannelConfig(ack_loss=ack_loss), twin=twin, threads=1)
        r = replay(log, ("wireless", "petc"), range(5), cfg, policies={"petc": B.make_policy("petc", 4)})["variants"]
        inc[ack_loss] = (r["petc"]["velocity_error_increase_pct"], r["petc"]["packets_sent"])
    return inc


def test_lost_acks_cost_an_ack_timed_sender_nothing():
    """Issue 11's criterion: with 10 % of ACKs lost PETC (k = 4) sends again in the slot after each lost one (824
    against 765 packets, mean of 5 channel seeds), so the twin gets a second delivery one slot after the first, and
    its velocity-error increase must be no worse than with ideal ACKs. The data packets' channel is the same in
    both runs (the ACKs have their own random stream), so the comparison is paired.

    Default twin (kalman, jerk 100 rad^2/s^5), errors against the truth: here 0.02229 % -> 0.02146 % (-3.7 %).
    With jerk 1e4 the resend costs: here 0.05585 % -> 0.05617 % (+0.6 %); with 5e3 (the default until the errors
    were measured against the truth) 0.04940 % -> 0.04858 % (-1.7 %). The cause: each delivery moves the twin's
    reference by the filter's correction, and at a resend one slot after a delivery that correction is mostly the
    resend's fresh angle noise (1.3e-5 rad), taken in with a gain that grows with the jerk density; the tracking
    loop turns the extra jump into velocity error (decision records 0003, 0040 (docs/decisions/)).
    Commands: ``python -m benchmarks.ack_cost datasets/default 20`` and ``... 20 --twin kalman_jerk=1e4``."""
    inc = {"default": _ack_cost(TwinConfig()), "jerk1e4": _ack_cost(TwinConfig(kalman_jerk=1e4))}
    for name, pinned in (("default", PINNED_ACK), ("jerk1e4", PINNED_ACK_JERK_1E4)):
        assert inc[name][0.1][1] > inc[name][0.0][1]  # the resends
        for k, (pct, sent) in pinned.items():
            assert inc[name][k][0] == pytest.approx(pct, rel=1e-6) and inc[name][k][1] == sent
    assert inc["default"][0.1][0] <= inc["default"][0.0][0]  # the criterion, met by the default
    assert inc["jerk1e4"][0.1][0] > inc["jerk1e4"][0.0][0]  # and missed with the earlier jerk 1e4


PINNED_ACK = {0.0: (0.022292682036233784, 765.4), 0.1: (0.02145762629598428, 823.8)}
"""Measured: petc k = 4, push_pull_seed3 head 3000, channel seeds 0-4, default twin (kalman, jerk 100), errors
against the truth."""
PINNED_ACK_JERK_1E4 = {0.0: (0.055847505088429394, 765.4), 0.1: (0.05616923022191338, 823.8)}
"""The same with kalman_jerk = 1e4."""


def test_default_estimator_keeps_the_stored_config():
    d = TwinConfig(estimator="last3").as_dict()  # stores of last3 runs keep their old shape
    assert not set(ESTIMATOR_FIELDS) & set(d)
    assert set(ESTIMATOR_FIELDS) <= set(TwinConfig(estimator="lsq").as_dict())
    assert TwinConfig().as_dict()["estimator"] == "kalman"
    with pytest.raises(ConfigError, match="estimator"):
        TwinConfig(estimator="magic")
    with pytest.raises(ConfigError, match="lsq_window_s"):
        TwinConfig(lsq_window_s=0.0)
