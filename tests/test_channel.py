"""The Nakagami-m channel: analytic loss against simulation, the paper's operating point, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gsc_replay.channel import ChannelConfig, gammainc, simulate_channel
from gsc_replay.errors import ConfigError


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
    with pytest.raises(ConfigError, match=list(kw)[0]):
        ChannelConfig(**kw)
