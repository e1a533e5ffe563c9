"""The uplink channel of the paper (Sec. II-B): Nakagami-m block fading per 1 ms slot.

In each slot the fading power gain g follows a Gamma distribution with shape
m and scale Omega/m (the Nakagami-m power gain, Eq. for f_G); the channel gain
is h = g * d^-alpha (path loss); SNR = P h / sigma^2; a packet is decoded
(delta^c = 1) iff SNR >= beta. The downlink is ideal: the sender learns each
outcome by ACK before the next slot.

Deviation from the paper, on purpose: the paper's Eq. (fading) writes
h = d^-alpha E[|g|^2], which, read literally, has no fading at all; we draw g in
every slot, which is what its loss figures need.

This module is pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class ChannelConfig:
    """Channel parameters; defaults from the paper's Table "Channel parameters and hyperparameters"."""

    nakagami_m: float = 1.0
    """Shape m of the Nakagami-m fading (1 = Rayleigh, as the paper simulates)."""
    omega: float = 1.0
    """Scale Omega: the mean fading power gain."""
    path_loss_exp: float = 4.31
    """Path-loss exponent alpha."""
    distance_m: float = 110.0
    """Robot to edge-server distance d (m)."""
    tx_power_dbm: float = 18.0
    """Transmit power P (dBm)."""
    noise_dbm: float = -90.0
    """Noise power sigma^2 (dBm)."""
    snr_threshold_db: float = 5.5
    """Decoding threshold beta (dB)."""

    def __post_init__(self) -> None:
        for name, lo in (("nakagami_m", 0.5), ("omega", 0.0), ("path_loss_exp", 0.0), ("distance_m", 0.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)) or v < lo or (lo == 0.0 and v == 0):
                bound = ">= 0.5" if name == "nakagami_m" else "> 0"
                raise ConfigError(f"channel {name} = {v!r} is out of range; it must be a finite number {bound}")
        for name in ("tx_power_dbm", "noise_dbm", "snr_threshold_db"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ConfigError(f"channel {name} = {v!r} must be a finite number")

    @property
    def mean_snr_db(self) -> float:
        """SNR at the mean fading gain Omega."""
        return self.tx_power_dbm - self.noise_dbm - 10 * self.path_loss_exp * math.log10(self.distance_m) + 10 * math.log10(self.omega)

    @property
    def gain_threshold(self) -> float:
        """The fading gain below which a packet is lost: g < beta sigma^2 d^alpha / P."""
        return 10 ** ((self.snr_threshold_db - self.mean_snr_db) / 10) * self.omega

    def loss_probability(self) -> float:
        """Analytic loss probability P(g < g_th) = regularised lower incomplete gamma(m, m g_th / Omega)."""
        return gammainc(self.nakagami_m, self.nakagami_m * self.gain_threshold / self.omega)

    def as_dict(self) -> dict:
        return asdict(self)


def gammainc(a: float, x: float) -> float:
    """Regularised lower incomplete gamma function P(a, x) (series / continued fraction, to ~1e-14)."""
    if a <= 0:
        raise ValueError("a must be > 0")
    if x <= 0:
        return 0.0
    lg = math.lgamma(a)
    if x < a + 1.0:
        term = 1.0 / a
        total = term
        n = a
        for _ in range(10_000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return total * math.exp(-x + a * math.log(x) - lg)
    # Lentz's continued fraction for the upper function Q(a, x).
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return 1.0 - math.exp(-x + a * math.log(x) - lg) * h


def simulate_channel(cfg: ChannelConfig, n_slots: int, seeds) -> np.ndarray:
    """Decoding outcomes of every slot for each channel seed.

    The outcome of a slot is drawn whether or not the sender uses it, so every
    variant replayed under one seed sees the same channel realisation (as the
    paper's DTs share one channel, Sec. V-A).

    Returns:
        ``bool (S, T)``: True where a packet sent in that slot would be decoded.
    """
    out = np.empty((len(seeds), n_slots), dtype=bool)
    for i, seed in enumerate(seeds):
        rng = np.random.default_rng([int(seed), 0xC4A])
        g = rng.gamma(shape=cfg.nakagami_m, scale=cfg.omega / cfg.nakagami_m, size=n_slots)
        out[i] = g >= cfg.gain_threshold
    return out
