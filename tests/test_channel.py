"""The Nakagami-m channel: analytic loss against simulation, the paper's operating point, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.sim.channel import ChannelConfig, gammainc, jakes_gain, simulate_acks, simulate_channel
from tests.conftest import REPO


def test_paper_operating_point():
    c = ChannelConfig()
    assert c.mean_snr_db == pytest.approx(20.016, abs=1e-3)  # "about 20 dB"
    assert c.loss_probability() == pytest.approx(1 - math.exp(-10 ** ((5.5 - c.mean_snr_db) / 10)), rel=1e-12)
    assert c.loss_probability() == pytest.approx(0.0347, abs=5e-4)  # "about 3.5 %"


@pytest.mark.parametrize("m", [0.5, 1.0, 2.0, 3.7])
@pytest.mark.parametrize("distance", [90.0, 110.0, 140.0])
def test_measured_loss_agrees_with_analytic(m, distance):
    """Binomial z-test at fixed seeds: |p_hat - p| within 4.5 standard errors."""
    c = ChannelConfig(nakagami_m=m, distance_m=distance)
    n = 200_000
    delivered = simulate_channel(c, n, [11, 12])
    p = c.loss_probability()
    p_hat = 1 - delivered.mean()
    se = math.sqrt(max(p * (1 - p), 1e-12) / delivered.size)
    assert abs(p_hat - p) <= 4.5 * se + 1e-6, (p_hat, p)


def test_gammainc_closed_forms():
    for x in (0.01, 0.5, 1.0, 3.0, 10.0, 40.0):
        assert gammainc(1, x) == pytest.approx(1 - math.exp(-x), rel=1e-12, abs=1e-15)
        for m in (2, 3, 5):
            closed = 1 - math.exp(-x) * sum(x**k / math.factorial(k) for k in range(m))
            assert gammainc(m, x) == pytest.approx(closed, rel=1e-10, abs=1e-14)
    assert gammainc(0.5, 2.0) == pytest.approx(math.erf(math.sqrt(2.0)), rel=1e-12)


@settings(max_examples=50, deadline=None)
@given(m=st.floats(0.5, 8), d1=st.floats(10, 300), dd=st.floats(0.1, 100))
def test_loss_grows_with_distance(m, d1, dd):
    near = ChannelConfig(nakagami_m=m, distance_m=d1).loss_probability()
    far = ChannelConfig(nakagami_m=m, distance_m=d1 + dd).loss_probability()
    assert 0.0 <= near <= far <= 1.0


def test_same_seed_same_channel_and_seeds_differ():
    c = ChannelConfig()
    a = simulate_channel(c, 5000, [3, 4])
    b = simulate_channel(c, 5000, [3])
    assert np.array_equal(a[0], b[0]) and not np.array_equal(a[0], a[1])


@pytest.mark.parametrize("kw", [{"nakagami_m": 0.3}, {"distance_m": 0}, {"omega": -1}, {"path_loss_exp": float("nan")},
                                {"tx_power_dbm": float("inf")}])
def test_out_of_range_parameters(kw):
    with pytest.raises(ConfigError, match=next(iter(kw))):
        ChannelConfig(**kw)


# --- beyond the paper: bursty, correlated and lossy-ACK channels ------------------------------------------------

def _runs(lost_row: np.ndarray) -> np.ndarray:
    """Lengths of the complete runs of lost slots (runs touching either end are left out)."""
    d = np.diff(np.r_[0, lost_row.astype(np.int8), 0])
    st_, en = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    keep = (st_ > 0) & (en < len(lost_row))
    return (en - st_)[keep]


@pytest.mark.parametrize(("loss", "burst"), [(0.0347, 4.0), (0.10, 1.5), (0.02, 12.0)])
def test_gilbert_elliott_loss_and_bursts(loss, burst):
    cfg = ChannelConfig(model="gilbert_elliott", ge_loss=loss, ge_burst=burst)
    n, seeds = 200_000, range(8)
    lost = ~simulate_channel(cfg, n, seeds)
    # loss rate: z-test with the variance of a two-state Markov chain's mean (second eigenvalue lam)
    r = 1 / burst
    p = loss * r / (1 - loss)
    lam = 1 - p - r
    sd = math.sqrt(loss * (1 - loss) * (1 + lam) / (1 - lam) / lost.size)
    assert abs(lost.mean() - loss) < 4 * sd
    # burst lengths are geometric with mean `burst`: z-test of the mean and the share of one-slot bursts
    runs = np.concatenate([_runs(row) for row in lost])
    assert abs(runs.mean() - burst) < 4 * math.sqrt((1 - r) / r**2 / len(runs))
    assert abs((runs == 1).mean() - r) < 4 * math.sqrt(r * (1 - r) / len(runs))
    assert cfg.loss_probability() == loss and cfg.mean_burst_slots() == burst


def _j0(x: float) -> float:
    return sum((-1) ** k * (x / 2) ** (2 * k) / math.factorial(k) ** 2 for k in range(40))


def test_jakes_loss_fade_duration_and_correlation():
    cfg = ChannelConfig(model="jakes", speed_mps=1.0, carrier_ghz=2.4)
    assert cfg.doppler_hz == pytest.approx(8.0055, rel=1e-4)
    n, seeds = 20_000, range(40)
    ok = simulate_channel(cfg, n, seeds)
    # per-seed loss rates and mean fade lengths: each seed is one independent fading process
    rates = (~ok).mean(axis=1)
    p = cfg.loss_probability()
    assert p == pytest.approx(1 - math.exp(-cfg.gain_threshold / cfg.omega))
    assert abs(rates.mean() - p) < 4 * rates.std(ddof=1) / math.sqrt(len(rates))
    fades = np.array([_runs(~row).mean() for row in ok])
    afd = cfg.mean_burst_slots()
    assert 8 < afd < 12  # 8 Hz Doppler, threshold at 3.5 % loss: about 10 ms fades
    assert abs(fades.mean() - afd) < 4 * fades.std(ddof=1) / math.sqrt(len(fades)) + 0.05 * afd
    # power-gain autocorrelation of Rayleigh fading: J0(2 pi f_d tau)^2

    g = np.stack([jakes_gain(np.random.default_rng(s), 40_000, cfg.doppler_hz) for s in range(30)])
    for lag in (10, 30):
        a, b = g[:, :-lag] - 1.0, g[:, lag:] - 1.0
        rho = (a * b).mean() / math.sqrt((a * a).mean() * (b * b).mean())
        assert rho == pytest.approx(_j0(2 * math.pi * cfg.doppler_hz * lag * 1e-3) ** 2, abs=0.08)
    # independent Nakagami slots: bursts of 1 / (1 - p)
    nak = ChannelConfig()
    assert nak.mean_burst_slots() == pytest.approx(1 / (1 - nak.loss_probability()))


@pytest.mark.parametrize(("kw", "msg"), [
    ({"model": "erasure"}, "channel model"),
    ({"model": "gilbert_elliott", "ge_loss": 1.0}, "ge_loss"),
    ({"model": "gilbert_elliott", "ge_burst": 0.5}, "ge_burst"),
    ({"model": "gilbert_elliott", "ge_loss": 0.8, "ge_burst": 2.0}, "needs ge_burst >= 4"),
    ({"ack_loss": 1.0}, "ack_loss"),
    ({"speed_mps": 0.0}, "speed_mps"),
])
def test_bad_channel_models(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        ChannelConfig(**kw)


def test_lost_acks_leave_the_data_channel_as_it_is():
    """The ACK losses come from a random stream of their own: with or without them every data packet meets the same
    channel, so a replay with lost ACKs is paired with the one without them, seed by seed."""
    seeds, n = [0, 1, 2], 20_000
    for model in ("nakagami", "gilbert_elliott", "jakes"):
        assert np.array_equal(simulate_channel(ChannelConfig(model=model), n, seeds),
                              simulate_channel(ChannelConfig(model=model, ack_loss=0.1), n, seeds))
    chan = simulate_channel(ChannelConfig(), n, seeds)
    acks = simulate_acks(ChannelConfig(ack_loss=0.1), n, seeds)
    assert simulate_acks(ChannelConfig(), n, seeds).all()
    assert abs((~acks).mean() - 0.1) < 0.005
    # and unrelated to the packets' fate: an ACK is lost as often after a lost packet as after a delivered one
    assert abs((~acks[~chan]).mean() - (~acks[chan]).mean()) < 0.03


def test_lost_acks_change_what_the_sender_knows_not_what_the_twin_gets():
    traj = load_trajectory(REPO / "datasets" / "default" / "pick_place_seed0.mcap").head(2500)
    seeds = [0, 1]
    ideal = replay(traj, ("wireless", "fs"), seeds, ReplayConfig())
    lossy = replay(traj, ("wireless", "fs"), seeds, ReplayConfig(channel=ChannelConfig(ack_loss=0.5)))
    # Wireless sends everything whatever it hears back: same twin, same errors, same bytes
    assert lossy["variants"]["wireless"]["per_seed"] == ideal["variants"]["wireless"]["per_seed"]
    # FS repeats a gripper message until it hears it arrived: never fewer bytes with lost ACKs
    for a, b in zip(lossy["variants"]["fs"]["per_seed"], ideal["variants"]["fs"]["per_seed"], strict=True):
        assert a["cumulative_load_bytes"] >= b["cumulative_load_bytes"]
