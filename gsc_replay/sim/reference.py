"""What a twin's errors are measured against: the arm's true state, or the best estimate of it a log allows.

The paper's physical twin is noise-free, so its errors (Sec. IV-B, Eq. error) are errors against the arm's true
state. A simulated log carries that state on its truth topic (:data:`gsc_replay.logs.topics.TOPIC_TRUTH_JOINT_STATES`);
a real robot's log has only its sensors' readings. The references:

- ``truth``: the log's truth topic. The reference of every simulated log.
- ``smoothed``: a non-causal local-polynomial (Savitzky-Golay) smoother of the full-rate readings: angles
  smoothed, velocities the smoothed derivative of the angles (the sensor's own velocity estimate lags the
  motion by its filter and is left out). A sender sees the readings one at a time; the smoother sees the whole
  log, before and after each slot. Its distance from the truth on simulated logs is measured by
  ``python -m benchmarks.reference`` (decision record 0034).
- ``readings``: the readings themselves. Every slot's sensor noise is then part of every error; kept to compare
  with stores made before the truth topic.
- ``auto`` (the default setting): ``truth`` where the log has a usable truth topic, else ``smoothed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsc_replay.errors import ConfigError, LogFormatError
from gsc_replay.logs.topics import TOPIC_TRUTH_JOINT_STATES
from gsc_replay.logs.trajectory import log_topics

REFERENCES = ("auto", "truth", "smoothed", "readings")
"""The settings of ``error_reference``."""
SMOOTH_WINDOW_SLOTS = 61
"""Width of the smoother's window in slots (odd): decision record 0034."""
SMOOTH_ORDER = 3
"""Degree of the smoother's local polynomial: decision record 0034."""


@dataclass(frozen=True)
class Reference:
    """The reference of one log: ``name`` (truth, smoothed or readings), ``q``, ``dq`` ``(T, 7)``."""

    name: str
    q: np.ndarray
    dq: np.ndarray


def check_setting(setting: str) -> str:
    if setting not in REFERENCES:
        raise ConfigError(f"error reference {setting!r} is not one of {', '.join(REFERENCES)}")
    return setting


def resolve(traj, setting: str = "auto", window: int = SMOOTH_WINDOW_SLOTS, order: int = SMOOTH_ORDER) -> Reference:
    """The reference ``setting`` names for ``traj`` (a :class:`gsc_replay.logs.trajectory.Trajectory`).

    Raises:
        ConfigError: an unknown setting.
        LogFormatError: ``truth`` asked of a log without a truth topic; ``truth`` or ``auto`` on a log whose truth
            topic does not match its readings (the message names the mismatch; ``readings`` or ``smoothed``
            measure such a log all the same).
    """
    check_setting(setting)
    if setting in ("auto", "truth"):
        if traj.truth_problem is not None:
            raise LogFormatError(f"{traj.truth_problem}; pass --error-reference readings (or smoothed) to measure "
                                 "the errors against the readings instead")
        if traj.q_true is not None:
            return Reference("truth", traj.q_true, traj.dq_true)
        if setting == "truth":
            raise LogFormatError("the log has no truth topic (a real robot's log has none); use --error-reference "
                                 "smoothed or readings")
        setting = "smoothed"
    if setting == "smoothed":
        q, dq = smooth_readings(traj.q, window, order)
        return Reference("smoothed", q, dq)
    return Reference("readings", traj.q, traj.dq)


def savgol_kernels(window: int, order: int, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Savitzky-Golay convolution kernels of the value and of its first derivative at a window's centre (the
    least-squares polynomial of degree ``order`` through ``window`` equally spaced samples ``dt`` apart)."""
    if window < 3 or window % 2 == 0 or not (1 <= order < window):
        raise ConfigError(f"smoother window must be odd and at least 3, order in 1..window-1; got {window}, {order}")
    h = window // 2
    x = np.arange(-h, h + 1, dtype=float)
    pinv = np.linalg.pinv(np.vander(x, order + 1, increasing=True))
    return pinv[0], pinv[1] / dt


def smooth_readings(q: np.ndarray, window: int = SMOOTH_WINDOW_SLOTS, order: int = SMOOTH_ORDER,
                    dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed angles and their derivative, ``(T, J)`` each, from readings ``q (T, J)`` on the slot grid.

    The ends are extended by odd reflection (value and slope continue), so the first and last half-window keep
    the smoother's order without a shorter window.
    """
    q = np.asarray(q, dtype=float)
    n = len(q)
    k0, k1 = savgol_kernels(window, order, dt)
    h = window // 2
    if n < 2:
        return q.copy(), np.zeros_like(q)
    h_eff = min(h, n - 1)
    head = 2 * q[:1] - q[h_eff:0:-1]
    tail = 2 * q[-1:] - q[-2:-h_eff - 2:-1]
    pad = np.concatenate([np.repeat(head[:1], h - h_eff, axis=0), head, q, tail,
                          np.repeat(tail[-1:], h - h_eff, axis=0)])
    # correlate each column with the kernels (the kernels are applied as written: x = -h..h)
    win = np.lib.stride_tricks.sliding_window_view(pad, window, axis=0)  # (T, J, window)
    return win @ k0, win @ k1


def log_reference(path, setting: str = "auto") -> str:
    """The reference ``setting`` gives for the log at ``path``, from its topics alone (no message is read): what a
    results store records. A truth topic that does not match the readings is found when the log is replayed."""
    check_setting(setting)
    if setting == "auto":
        return "truth" if TOPIC_TRUTH_JOINT_STATES in log_topics(path) else "smoothed"
    return setting


def references_text(names) -> str:
    """One name, or the sorted names comma-separated."""
    return ",".join(sorted(set(names)))
