"""Sensor models of the physical twin.

The contact force f_t is measured by a tactile pad on the left finger, as the
GelSight pad of the paper's testbed (Sec. V-A): the sum of the normal and
friction forces at every PyBullet contact point between that finger and the
object, expressed in the hand frame. The model adds uniform noise of
amplitude ``noise_n`` per axis and quantises each axis to the sensor's
resolution ``rho1_n``. Following the paper's footnote to Sec. III, the
force-derivative threshold rho2 is twice the sensor's maximum noise amplitude;
here a reading's error per axis is at most ``noise_n + rho1_n / 2`` (noise
plus rounding), so the norm's error is at most ``sqrt(3)`` times that, and
``rho2 = 2 * sqrt(3) * (noise_n + rho1_n / 2)`` per slot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsc_replay.config import SLOT_NS


@dataclass(frozen=True)
class ForceSensorModel:
    """A 3-axis tactile force sensor (values in newtons)."""

    rho1_n: float = 0.05
    """Resolution rho1: readings are whole multiples of it (paper Sec. III, footnote)."""
    noise_n: float = 0.02
    """Maximum amplitude of the uniform noise on each axis."""

    def __post_init__(self) -> None:
        if self.rho1_n <= 0 or self.noise_n < 0:
            raise ValueError("force sensor: rho1_n must be > 0 and noise_n >= 0")

    @property
    def max_error_norm_n(self) -> float:
        """Largest error of the reading's norm (noise plus rounding on three axes)."""
        return float(np.sqrt(3.0) * (self.noise_n + self.rho1_n / 2))

    @property
    def rho2_n_per_slot(self) -> float:
        """Force-derivative threshold rho2 = 2 x maximum noise amplitude, per 1 ms slot."""
        return 2.0 * self.max_error_norm_n

    @property
    def rho2_n_per_s(self) -> float:
        return self.rho2_n_per_slot * 1e9 / SLOT_NS

    def measure(self, f_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings for true forces ``f_true (T, 3)`` N."""
        noise = rng.uniform(-self.noise_n, self.noise_n, size=f_true.shape)
        return np.round((f_true + noise) / self.rho1_n) * self.rho1_n

    def as_metadata(self) -> dict[str, str]:
        return {
            "force_sensor": "left finger pad, sum of contact normal+friction forces, hand frame",
            "force_rho1_n": repr(self.rho1_n),
            "force_noise_amplitude_n": repr(self.noise_n),
            "force_rho2_n_per_slot": repr(self.rho2_n_per_slot),
        }
