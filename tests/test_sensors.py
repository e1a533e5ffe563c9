from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")
from gsc_replay.recorders.sensors import ForceSensorModel


def test_readings_are_quantised_and_within_the_noise_bound():
    s = ForceSensorModel(rho1_n=0.05, noise_n=0.02)
    rng = np.random.default_rng(0)
    f = rng.uniform(-30, 30, size=(20000, 3))
    r = s.measure(f, rng)
    assert np.allclose(r / 0.05, np.round(r / 0.05))
    assert np.abs(r - f).max() <= 0.02 + 0.025 + 1e-12
    assert np.linalg.norm(r - f, axis=1).max() <= s.max_error_norm_n + 1e-12


def test_no_contact_reads_zero_and_rho2_bounds_noise_steps():
    s = ForceSensorModel()
    rng = np.random.default_rng(1)
    assert np.all(s.measure(np.zeros((5000, 3)), rng) == 0)
    # A constant force: successive readings' norms never differ by more than rho2.
    f = np.tile([3.21, -1.07, 0.333], (20000, 1))
    dn = np.abs(np.diff(np.linalg.norm(s.measure(f, rng), axis=1)))
    assert dn.max() <= s.rho2_n_per_slot
    assert s.rho2_n_per_slot == pytest.approx(2 * np.sqrt(3) * (0.02 + 0.025))
    assert s.rho2_n_per_s == pytest.approx(1000 * s.rho2_n_per_slot)


def test_invalid_parameters():
    with pytest.raises(ValueError, match="rho1_n must be > 0"):
        ForceSensorModel(rho1_n=0)
