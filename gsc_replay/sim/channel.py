"""The uplink channel of the paper (Sec. II-B): Nakagami-m block fading per 1 ms slot.

In each slot the fading power gain g follows a Gamma distribution with shape
m and scale Omega/m (the Nakagami-m power gain, Eq. for f_G); the channel gain
is h = g * d^-alpha (path loss); SNR = P h / sigma^2; a packet is decoded
(delta^c = 1) iff SNR >= beta. The downlink is ideal: the sender learns each
outcome by ACK before the next slot.

Beyond the paper (each a setting of :class:`ChannelConfig`): bursty
Gilbert-Elliott losses, time-correlated Rayleigh fading with a Jakes Doppler
spectrum, and a lossy downlink that drops ACKs.

Deviation from the paper, on purpose: the paper's Eq. (fading) writes
h = d^-alpha E[|g|^2], which, read literally, has no fading at all; we draw g in
every slot, which is what its loss figures need.

This module is pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from gsc_replay.errors import ConfigError

CHANNEL_MODELS = ("nakagami", "gilbert_elliott", "jakes")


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
    model: str = "nakagami"
    """'nakagami' (the paper: independent Nakagami-m fading per slot), 'gilbert_elliott' (bursty two-state
    losses with mean loss ``ge_loss`` and mean burst ``ge_burst``; distance and power do not enter), or
    'jakes' (time-correlated Rayleigh fading, Clarke/Jakes spectrum with Doppler ``doppler_hz``; the loss
    threshold is the path-loss one above)."""
    ge_loss: float = 0.0347
    """Gilbert-Elliott mean loss rate, in (0, 1) (default: the Nakagami channel's 3.47 %)."""
    ge_burst: float = 4.0
    """Gilbert-Elliott mean burst length in slots, >= 1."""
    speed_mps: float = 1.0
    """Speed of the moving end (m/s) for the Jakes model's Doppler frequency f_d = v f_c / c."""
    carrier_ghz: float = 2.4
    """Carrier frequency f_c (GHz) for the Jakes model."""
    jakes_paths: int = 32
    """Sinusoids in the Jakes sum-of-sinusoids generator."""
    ack_loss: float = 0.0
    """Probability that the downlink loses a slot's ACK/NACK (the paper assumes 0: an ideal downlink).
    A sender without the ACK takes the packet as lost."""

    def __post_init__(self) -> None:
        if self.model not in CHANNEL_MODELS:
            raise ConfigError(f"channel model {self.model!r} is not one of: {', '.join(CHANNEL_MODELS)}")
        if not (isinstance(self.ge_loss, (int, float)) and 0 < self.ge_loss < 1):
            raise ConfigError(f"channel ge_loss = {self.ge_loss!r} is out of range; it must be in (0, 1)")
        if not (isinstance(self.ge_burst, (int, float)) and math.isfinite(self.ge_burst) and self.ge_burst >= 1):
            raise ConfigError(f"channel ge_burst = {self.ge_burst!r} is out of range; it must be >= 1 slot")
        if self.ge_loss / (1 - self.ge_loss) / self.ge_burst > 1:
            raise ConfigError(
                f"channel ge_loss = {self.ge_loss!r} needs ge_burst >= {self.ge_loss / (1 - self.ge_loss):.3g}"
                " (a loss rate that high cannot come in shorter bursts)"
            )
        if not (isinstance(self.ack_loss, (int, float)) and 0 <= self.ack_loss < 1):
            raise ConfigError(f"channel ack_loss = {self.ack_loss!r} is out of range; it must be in [0, 1)")
        for name in ("speed_mps", "carrier_ghz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"channel {name} = {v!r} is out of range; it must be a finite number > 0")
        if not (isinstance(self.jakes_paths, int) and self.jakes_paths >= 8):
            raise ConfigError(f"channel jakes_paths = {self.jakes_paths!r} must be an integer >= 8")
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
        return (self.tx_power_dbm - self.noise_dbm - 10 * self.path_loss_exp * math.log10(self.distance_m)
                + 10 * math.log10(self.omega))

    @property
    def gain_threshold(self) -> float:
        """The fading gain below which a packet is lost: g < beta sigma^2 d^alpha / P."""
        return 10 ** ((self.snr_threshold_db - self.mean_snr_db) / 10) * self.omega

    @property
    def doppler_hz(self) -> float:
        """Maximum Doppler frequency f_d = v f_c / c (Jakes model)."""
        return self.speed_mps * self.carrier_ghz * 1e9 / 299_792_458.0

    def loss_probability(self) -> float:
        """Analytic loss probability of a slot.

        Nakagami: P(g < g_th) = regularised lower incomplete gamma(m, m g_th / Omega). Jakes (Rayleigh):
        1 - exp(-g_th / Omega). Gilbert-Elliott: ``ge_loss``, its stationary bad-state probability.
        """
        if self.model == "gilbert_elliott":
            return float(self.ge_loss)
        m = 1.0 if self.model == "jakes" else self.nakagami_m
        return gammainc(m, m * self.gain_threshold / self.omega)

    def mean_burst_slots(self, dt_s: float = 1e-3) -> float:
        """Analytic mean length of a run of lost slots.

        Nakagami (independent slots): 1 / (1 - p). Gilbert-Elliott: ``ge_burst``. Jakes: the average fade
        duration of Rayleigh fading below rho^2 = g_th / Omega, (exp(rho^2) - 1) / (rho f_d sqrt(2 pi))
        (Jakes 1974; Rappaport Eq. 5.81), in slots (a fade of length D covers D / dt slots on average).
        """
        if self.model == "gilbert_elliott":
            return float(self.ge_burst)
        if self.model == "jakes":
            rho2 = self.gain_threshold / self.omega
            afd = (math.exp(rho2) - 1) / (math.sqrt(rho2) * self.doppler_hz * math.sqrt(2 * math.pi))
            return afd / dt_s
        return 1.0 / (1.0 - self.loss_probability())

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
        if cfg.model == "gilbert_elliott":
            out[i] = ~_gilbert_elliott_losses(rng, n_slots, cfg.ge_loss, cfg.ge_burst)
        elif cfg.model == "jakes":
            out[i] = jakes_gain(rng, n_slots, cfg.doppler_hz, cfg.omega, cfg.jakes_paths) >= cfg.gain_threshold
        else:
            g = rng.gamma(shape=cfg.nakagami_m, scale=cfg.omega / cfg.nakagami_m, size=n_slots)
            out[i] = g >= cfg.gain_threshold
    return out


def simulate_acks(cfg: ChannelConfig, n_slots: int, seeds) -> np.ndarray:
    """``bool (S, T)``: True where the downlink brings the slot's ACK/NACK back (all True for an ideal downlink)."""
    out = np.ones((len(seeds), n_slots), dtype=bool)
    if cfg.ack_loss > 0:
        for i, seed in enumerate(seeds):
            out[i] = np.random.default_rng([int(seed), 0xAC4]).random(n_slots) >= cfg.ack_loss
    return out


def _gilbert_elliott_losses(rng: np.random.Generator, n: int, loss: float, burst: float) -> np.ndarray:
    """Losses of a two-state Gilbert channel (good: no loss, bad: loss) with the given mean loss and burst.

    P(bad -> good) = r = 1 / burst, P(good -> bad) = p = loss r / (1 - loss): stationary loss p / (p + r) =
    ``loss``, mean bad run 1 / r = ``burst``. Runs are drawn as geometric lengths, starting from the
    stationary distribution.
    """
    r = 1.0 / burst
    p = loss * r / (1.0 - loss)
    out = np.empty(n, dtype=bool)
    bad = rng.random() < loss
    pos = 0
    while pos < n:
        run = int(rng.geometric(r if bad else p))
        out[pos:pos + run] = bad
        pos += run
        bad = not bad
    return out


def jakes_gain(rng: np.random.Generator, n: int, doppler_hz: float, omega: float = 1.0, paths: int = 32,
               dt_s: float = 1e-3) -> np.ndarray:
    """Rayleigh fading power gain |h(t)|^2 with Clarke/Jakes time correlation, one value per slot.

    Sum of sinusoids with random arrival angles and phases (a stochastic Clarke model, as in Zheng and
    Xiao, 2003): h(t) = sqrt(Omega / M) sum_n exp(j (2 pi f_d t cos a_n + phi_n)), a_n = (2 pi n - pi +
    theta_n) / M. E|h|^2 = Omega, and corr h(t) h*(t + tau) -> Omega J0(2 pi f_d tau) as M grows.
    """
    k = np.arange(1, paths + 1)
    alpha = (2 * np.pi * k - np.pi + rng.uniform(-np.pi, np.pi, paths)) / paths
    phi = rng.uniform(-np.pi, np.pi, paths)
    t = np.arange(n) * dt_s
    w = 2 * np.pi * doppler_hz * np.cos(alpha)
    h = np.exp(1j * (t[:, None] * w[None, :] + phi[None, :])).sum(axis=1) * math.sqrt(omega / paths)
    return np.abs(h) ** 2
