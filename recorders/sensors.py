"""Sensor models of the physical twin: the arm's joint sensors (:class:`JointSensorProfile`) and the
tactile pad (:class:`ForceSensorModel`).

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

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsc_replay.config import SLOT_NS
from gsc_replay.errors import ConfigError
from gsc_replay.loaders import load_json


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


# -- the arm's joint sensors -------------------------------------------------------------------------------

@dataclass(frozen=True)
class JointSensorProfile:
    """What the arm's joint sensors report of the true joint state, and which samples never arrive.

    The default values (the ``franka`` profile) reproduce the statistics measured on public 1 kHz
    libfranka logs of a real Panda with :mod:`gsc_replay.logs.sensor_stats`'s definitions (rest noise of
    the angles 5.5e-6 rad and of the velocities 1.0e-3 rad/s, median |v - backward difference| in motion
    1.3e-2 rad/s, 0.28 % long steps of 2-5 ms); decision record 0010 (docs/decisions/) has the fit and its command. The
    arm joints only: the finger joints are reported as simulated.

    - angle: ``round((q + N(0, sigma_q)) / angle_resolution_rad) * angle_resolution_rad`` with
      ``sigma_q^2 = angle_noise_rad^2 + (w angle_noise_moving_rad)^2`` and ``w = min(1, max_j |dq_j| /
      moving_speed_rad_s)``: a moving arm's angles are noisier than a resting one's (structural vibration
      that the link-side encoders see and the velocity estimate does not; without it the motion figure
      stays at 0.4 times the real one, whatever the velocity filter);
    - velocity: the sensor's own estimate, a first-order low-pass of the true joint velocity with time
      constant ``velocity_filter_s`` (0: none) plus ``N(0, velocity_noise_rad_s)``; never the difference
      of the reported angles;
    - torque: the joint torque plus ``N(0, effort_noise_nm)``;
    - missing samples: each time step is, with probability ``missing_step_share``, a long one that skips
      1 to ``missing_run_max`` samples (uniformly); the JointState of a skipped sample is not logged.
    """

    name: str = "franka"
    angle_noise_rad: float = 5.5e-6
    angle_resolution_rad: float = 1e-6
    angle_noise_moving_rad: float = 1.2e-5
    moving_speed_rad_s: float = 0.2
    velocity_noise_rad_s: float = 1.0e-3
    velocity_filter_s: float = 0.002
    effort_noise_nm: float = 0.05
    missing_step_share: float = 0.0028
    missing_run_max: int = 4

    def __post_init__(self) -> None:
        check_profile_values(self.name, {k: getattr(self, k) for k in PROFILE_NUMBERS})

    def measure(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reported ``(angles, velocities, torques)`` of true ``(T, 7)`` arrays, and the logged slots.

        The random draws come in a fixed order (angle, velocity, torque, missing), each for the whole
        array, so that the same generator state gives the same readings.
        """
        n = len(q)
        q_noise = rng.standard_normal(q.shape)
        q_moving_noise = rng.standard_normal(q.shape)
        v_noise = rng.standard_normal(dq.shape)
        t_noise = rng.standard_normal(tau.shape)
        long_step = rng.random(n)
        run = rng.integers(1, max(self.missing_run_max, 1) + 1, size=n)
        q_rep = q + self.angle_noise_rad * q_noise
        if self.angle_noise_moving_rad > 0:
            w = np.minimum(1.0, np.abs(dq).max(axis=1) / self.moving_speed_rad_s)
            q_rep = q_rep + (self.angle_noise_moving_rad * w)[:, None] * q_moving_noise
        if self.angle_resolution_rad > 0:
            q_rep = np.round(q_rep / self.angle_resolution_rad) * self.angle_resolution_rad
        v_rep = low_pass(dq, self.velocity_filter_s) + self.velocity_noise_rad_s * v_noise
        tau_rep = tau + self.effort_noise_nm * t_noise
        keep = np.ones(n, dtype=bool)
        # Slot 0 and the last slot are always logged. A slot k that draws a long step skips run[k] samples and
        # the slot after them; the next slot that can draw one is the first at or after that.
        k = 1
        for c in (np.flatnonzero(long_step[1 : n - 1] < self.missing_step_share) + 1).tolist():
            if c >= k:
                stop = min(c + int(run[c]), n - 1)
                keep[c:stop] = False
                k = stop + 1
        return q_rep, v_rep, tau_rep, np.flatnonzero(keep)

    def as_metadata(self) -> dict[str, str]:
        out = {"joint_sensor_profile": self.name}
        out.update({f"joint_sensor_{k}": repr(getattr(self, k)) for k in PROFILE_NUMBERS})
        out["joint_sensor_model"] = ("angle: quantised(q + N(0, angle_noise) + N(0, w angle_noise_moving)), "
                                     "w = min(1, max|dq| / moving_speed); velocity: first-order low-pass "
                                     "of the true velocity + N(0, velocity_noise); effort: tau + "
                                     "N(0, effort_noise); a long step skips 1..missing_run_max samples")
        return out


PROFILE_NUMBERS = ("angle_noise_rad", "angle_resolution_rad", "angle_noise_moving_rad", "moving_speed_rad_s",
                   "velocity_noise_rad_s", "velocity_filter_s", "effort_noise_nm", "missing_step_share",
                   "missing_run_max")
"""The numeric parameters of a :class:`JointSensorProfile`, as a profile file names them."""

def check_profile_values(name: str, values: dict) -> None:
    """Raise ConfigError for a parameter that is missing, not a number, negative or not finite."""
    for key in PROFILE_NUMBERS:
        if key not in values:
            raise ConfigError(f"sensor profile {name!r}: missing parameter {key!r}")
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"sensor profile {name!r}: {key} must be a number, not {v!r}")
        if not math.isfinite(v) or v < 0:
            raise ConfigError(f"sensor profile {name!r}: {key} must be finite and >= 0, not {v!r}")
    if values["angle_noise_moving_rad"] > 0 and values["moving_speed_rad_s"] <= 0:
        raise ConfigError(f"sensor profile {name!r}: moving_speed_rad_s must be > 0 when angle_noise_moving_rad is")
    if values["missing_step_share"] >= 1:
        raise ConfigError(f"sensor profile {name!r}: missing_step_share must be below 1")
    if not float(values["missing_run_max"]).is_integer():
        raise ConfigError(f"sensor profile {name!r}: missing_run_max must be a whole number")
    if values["missing_step_share"] > 0 and values["missing_run_max"] < 1:
        raise ConfigError(f"sensor profile {name!r}: missing_run_max must be >= 1 when samples go missing")


def load_sensor_profile(spec: str) -> JointSensorProfile:
    """A built-in profile by name (``franka``, ``ideal``) or a JSON file of the parameters.

    A file is one object with every key of :data:`PROFILE_NUMBERS` and optionally ``name``; any
    other key, a missing one or a bad value is a ConfigError naming it.
    """
    if spec in PROFILES:
        return PROFILES[spec]
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"sensor profile {spec!r} is neither a built-in ({', '.join(PROFILES)}) nor a "
                          "readable JSON file")
    raw = load_json(path, "sensor profile", error=ConfigError)
    if not isinstance(raw, dict):
        raise ConfigError(f"sensor profile {path}: must be a JSON object of parameters")
    unknown = sorted(set(raw) - set(PROFILE_NUMBERS) - {"name"})
    if unknown:
        raise ConfigError(f"sensor profile {path}: unknown key {unknown[0]!r}; valid keys: name, "
                          + ", ".join(PROFILE_NUMBERS))
    name = raw.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"sensor profile {path}: name must be a non-empty string")
    check_profile_values(f"{path}", raw)
    values = {k: raw[k] for k in PROFILE_NUMBERS}
    values["missing_run_max"] = int(values["missing_run_max"])
    return JointSensorProfile(name=name, **values)


def low_pass(x: np.ndarray, tau_s: float) -> np.ndarray:
    """First-order low-pass along axis 0 at the 1 ms slot: ``y_k = y_{k-1} + a (x_k - y_{k-1})``,
    ``a = 1 - exp(-dt / tau_s)``, ``y_0 = x_0``; ``tau_s = 0`` returns ``x``."""
    if tau_s == 0:
        return x
    a = 1.0 - math.exp(-SLOT_NS * 1e-9 / tau_s)
    x = np.asarray(x, dtype=float)
    if len(x) == 0:
        return np.empty_like(x)
    # Column by column on Python floats: the same operations as on the rows, at a fraction of the cost.
    cols = x.reshape(len(x), -1).T.tolist()
    out = []
    for col in cols:
        y = col[0]
        ys = [y]
        append = ys.append
        for v in col[1:]:
            y = y + a * (v - y)
            append(y)
        out.append(ys)
    return np.array(out, dtype=float).T.reshape(x.shape)


PROFILES = {
    "franka": JointSensorProfile(),
    "ideal": JointSensorProfile(name="ideal", angle_noise_rad=0.0, angle_resolution_rad=0.0,
                                angle_noise_moving_rad=0.0, moving_speed_rad_s=0.0,
                                velocity_noise_rad_s=0.0, velocity_filter_s=0.0, effort_noise_nm=0.0,
                                missing_step_share=0.0, missing_run_max=0),
}
"""Built-in profiles: ``franka`` (the default, a real Panda's statistics) and ``ideal`` (the simulator's
true state: no noise, no filter, no missing sample)."""
