"""Sensor statistics of a log's JointState stream, comparable with a real Franka's: noise at rest, velocity
consistency in motion, missing samples.

The figures are measured on the stream as logged (each message's own timestamp, header.stamp when every
message has one, else the log time; duplicate stamps dropped), read by the same readers as
:func:`gsc_replay.logs.trajectory.load_trajectory`, never on its 1 ms resampled grid. Any log those
readers take is measured alike: ours, a robot's ROS 1/ROS 2 bag, an MCAP from elsewhere.

Definitions (samples ``i = 0 .. N-1`` of the 7 arm joints; slot ``k = 1 .. N-1`` is the time step from
sample ``k-1`` to sample ``k``):

- ``dt_k = t_k - t_{k-1}``; ``bd_k = (q_k - q_{k-1}) / dt_k`` (rad/s), the backward difference of the
  reported angles over the actual step; ``v_k`` is the velocity reported with sample ``k``.
- ``s_k = max_j |bd_kj|`` and ``m_k`` its centred rolling mean over 101 slots (``k-50 .. k+50``). The
  window must fit (min_periods = the full window): slots ``k < 51`` or ``k > N-51`` are *unclassified*,
  neither rest nor motion. The arm *rests* at ``m_k < 0.02`` rad/s and *moves* at ``m_k > 0.2`` rad/s.
- A noise figure: the residual ``x_k - mean(x_{k-25} .. x_{k+25})`` (51-slot centred rolling mean of the
  signal, full window; it always fits at a classified slot), its population standard deviation (ddof 0)
  over the rest slots per joint, then the median over the 7 joints. (1) ``x = q`` (rad), (2) ``x = v``
  (rad/s). White noise of deviation sigma gives ``sigma * sqrt(1 - 1/51)``, by this definition.
- (3) The motion figure: the median of ``|v_kj - bd_kj|`` over the 7 joints and all motion slots (rad/s).
- (4) Missing samples: the share of steps with ``dt_k > 1.5 * median(dt)``.

Windows count samples, not milliseconds: across a dropped sample a window spans more time. A figure that
cannot be measured (a log too short for the windows, no rest or no motion slot, no joint velocities) is
None with its reason; the others are still computed. The work runs over bounded chunks of slots, so an
hour-long log needs, beyond the reader's arrays, only the motion slots' ``|v - bd|`` (n x 7 floats).

This module reads logs only through :mod:`gsc_replay.logs.trajectory`'s sources; it never resamples.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.errors import LogFormatError, TopicError
from gsc_replay.logs import trajectory as Tr

CLASSIFY_WINDOW = 101
"""Slots of the centred rolling mean of max_j |bd| that decides rest and motion."""
NOISE_WINDOW = 51
"""Slots of the centred rolling mean a noise figure's residual is taken from."""
REST_BELOW_RAD_S = 0.02
"""The arm rests where the rolling mean of max_j |bd| is below this (rad/s)."""
MOTION_ABOVE_RAD_S = 0.2
"""The arm moves where the rolling mean of max_j |bd| is above this (rad/s)."""
MISSING_FACTOR = 1.5
"""A step longer than 1.5 x the median step means a missing sample."""
CHUNK_SLOTS = 1 << 16
"""Classified slots handled at once (bounded memory on long logs)."""


@dataclass(frozen=True)
class Reference:
    """A real Franka Panda's figure: typical value and the range seen across robots/recordings."""

    value: float
    low: float
    high: float


REAL_FRANKA: dict[str, Reference] = {
    "angle_noise_rest_rad": Reference(5.5e-6, 3.6e-6, 7.7e-6),
    "velocity_noise_rest_rad_s": Reference(1.0e-3, 7.7e-4, 1.2e-3),
    "motion_v_bd_median_rad_s": Reference(1.3e-2, 4.5e-3, 1.5e-2),
    "missing_share": Reference(0.0028, 0.0013, 0.0040),
}
"""Real-robot reference figures (issue "A physical twin as hard as a real Franka"), keyed by figure name."""

LABELS: dict[str, tuple[str, str]] = {
    "angle_noise_rest_rad": ("angle noise at rest", "rad"),
    "velocity_noise_rest_rad_s": ("velocity noise at rest", "rad/s"),
    "motion_v_bd_median_rad_s": ("motion |v - bd| median", "rad/s"),
    "missing_share": ("missing samples", "share of steps"),
}
"""Figure name -> (label, unit), in report order."""


@dataclass(frozen=True)
class Figure:
    """One measured figure, the count it rests on, and how it compares with a real Franka."""

    name: str
    value: float | None
    """None when it cannot be measured (see ``reason``)."""
    count: int
    """Slots (or steps) behind the figure."""
    count_of: str
    """What ``count`` counts: "rest slots", "motion slots" or "steps"."""
    reason: str | None = None
    per_joint: tuple[float, ...] | None = None
    """Per-joint values of a noise figure (before the median over joints)."""
    missing: int | None = None
    """Missing-samples figure only: the steps longer than 1.5 x the median."""

    @property
    def reference(self) -> Reference:
        return REAL_FRANKA[self.name]

    @property
    def ratio(self) -> float | None:
        """value / the real Franka's typical value."""
        return None if self.value is None else self.value / self.reference.value

    def to_dict(self) -> dict[str, Any]:
        ref = self.reference
        out: dict[str, Any] = {
            "value": self.value, "unit": LABELS[self.name][1], "count": self.count, "count_of": self.count_of,
            "reason": self.reason, "reference": ref.value, "reference_range": [ref.low, ref.high],
            "ratio": self.ratio,
        }
        if self.per_joint is not None:
            out["per_joint"] = list(self.per_joint)
        if self.missing is not None:
            out["missing_steps"] = self.missing
        return out


@dataclass(frozen=True)
class SensorStats:
    """The four figures of one JointState stream and the counts behind them."""

    figures: dict[str, Figure]
    samples: int
    steps: int
    median_step_ms: float | None
    classified_slots: int
    rest_slots: int
    motion_slots: int
    source: dict[str, Any] = field(default_factory=dict)
    """Where the stream came from: path, format, joint topic, timestamps, duplicates dropped."""

    @property
    def computed(self) -> int:
        return sum(f.value is not None for f in self.figures.values())

    def missing_line(self) -> str | None:
        """One line naming each figure that could not be measured and why (None when all were)."""
        why: dict[str, list[str]] = {}
        for f in self.figures.values():
            if f.value is None:
                why.setdefault(f.reason or "?", []).append(LABELS[f.name][0])
        if not why:
            return None
        return "; ".join(f"{', '.join(names)}: {reason}" for reason, names in why.items())

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.source, "samples": self.samples, "steps": self.steps, "median_step_ms": self.median_step_ms,
            "classified_slots": self.classified_slots, "rest_slots": self.rest_slots,
            "motion_slots": self.motion_slots, "not_computed": self.missing_line(),
            "figures": {k: f.to_dict() for k, f in self.figures.items()},
        }


def unavailable(reason: str, source: dict[str, Any] | None = None) -> SensorStats:
    """Stats of a stream that could not be read at all: every figure None with ``reason``."""
    figs = {name: Figure(name, None, 0, of, reason) for name, of in _COUNT_OF.items()}
    return SensorStats(figs, 0, 0, None, 0, 0, 0, source or {})


_COUNT_OF = {"angle_noise_rest_rad": "rest slots", "velocity_noise_rest_rad_s": "rest slots",
             "motion_v_bd_median_rad_s": "motion slots", "missing_share": "steps"}


# --- measuring --------------------------------------------------------------------------------------------


class _Moments:
    """Per-joint count, mean and sum of squared deviations, merged chunk by chunk (Chan et al.)."""

    def __init__(self, n_joints: int) -> None:
        self.n = 0
        self.mean = np.zeros(n_joints)
        self.m2 = np.zeros(n_joints)

    def add(self, r: np.ndarray) -> None:  # r (k, J)
        k = r.shape[0]
        if k == 0:
            return
        mean = r.mean(axis=0)
        m2 = ((r - mean) ** 2).sum(axis=0)
        n = self.n + k
        delta = mean - self.mean
        self.mean = self.mean + delta * (k / n)
        self.m2 = self.m2 + m2 + delta**2 * (self.n * k / n)
        self.n = n

    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / self.n)


def _centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Rolling mean over ``window`` consecutive rows of ``x (n, ...)``, full windows only: ``(n - window + 1, ...)``.

    Row ``i`` of the result is the window centred on row ``i + window // 2``. Summed directly (no running
    sum, whose rounding grows with the log), after subtracting the first row, so a constant signal gives
    exactly zero residual.
    """
    ref = x[:1]
    d = x - ref
    kernel = np.full(window, 1.0 / window)
    flat = d.reshape(d.shape[0], -1)
    out = np.empty((flat.shape[0] - window + 1, flat.shape[1]))
    for j in range(flat.shape[1]):
        out[:, j] = np.convolve(flat[:, j], kernel, mode="valid")
    return out.reshape((out.shape[0], *x.shape[1:])) + ref


def compute_sensor_stats(t_ns: np.ndarray, q: np.ndarray, v: np.ndarray | None,
                         source: dict[str, Any] | None = None,
                         no_velocity: str = "the log has no joint velocities") -> SensorStats:
    """The four figures of a JointState stream (see the module docstring for the definitions).

    Args:
        t_ns: ``(N,)`` int64 sample times, strictly increasing (ns).
        q: ``(N, 7)`` reported arm joint angles (rad).
        v: ``(N, 7)`` reported arm joint velocities (rad/s), or None when the log has none.
        source: where the stream came from, copied into the result.
        no_velocity: the reason given for the velocity figures when ``v`` is None.

    Returns:
        The figures; those that cannot be measured are None with a reason.

    Raises:
        LogFormatError: times not strictly increasing, or shapes that do not agree.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = int(t_ns.shape[0])
    if q.shape[0] != n or (v is not None and v.shape != q.shape):
        raise LogFormatError(f"times {t_ns.shape}, angles {q.shape} and velocities "
                             f"{None if v is None else v.shape} do not agree")
    steps_ns = np.diff(t_ns)
    if np.any(steps_ns <= 0):
        raise LogFormatError("sample times must increase strictly (duplicates dropped, none going backwards)")
    steps = n - 1 if n else 0
    figs: dict[str, Figure] = {}

    # (4) missing samples
    figs["missing_share"], med_ms = _missing_figure(steps_ns, n, steps)

    no_v = no_velocity
    classified = max(0, n - CLASSIFY_WINDOW)  # slots k = 51 .. N-51
    if classified == 0:
        figs.update(_short_log_figures(n, v is None, no_v))
        return SensorStats(_ordered(figs), n, steps, med_ms, 0, 0, 0, dict(source or {}))

    scan = _scan_slots(t_ns, q, v)
    figs.update(_slot_figures(scan, classified, v is None, no_v))
    return SensorStats(_ordered(figs), n, steps, med_ms, classified, scan.n_rest, scan.n_motion,
                       dict(source or {}))


def _missing_figure(steps_ns: np.ndarray, n: int, steps: int) -> tuple[Figure, float | None]:
    """The missing-samples figure and the median step in ms (None without a time step)."""
    if steps >= 1:
        med = float(np.median(steps_ns))
        med_ms = med / 1e6
        missing = int(np.count_nonzero(steps_ns > MISSING_FACTOR * med))
        return Figure("missing_share", missing / steps, steps, "steps", missing=missing), med_ms
    return Figure("missing_share", None, 0, "steps", f"{n} sample(s), no time step"), None


def _short_log_figures(n: int, no_velocities: bool, no_v: str) -> dict[str, Figure]:
    """The rest and motion figures of a log too short for the classifying window, each None with its reason."""
    why = (f"too short for the {CLASSIFY_WINDOW}-slot window ({n} samples; needs at least "
           f"{CLASSIFY_WINDOW + 1})")
    return {
        "angle_noise_rest_rad": Figure("angle_noise_rest_rad", None, 0, "rest slots", why),
        "velocity_noise_rest_rad_s": Figure("velocity_noise_rest_rad_s", None, 0, "rest slots",
                                            no_v if no_velocities else why),
        "motion_v_bd_median_rad_s": Figure("motion_v_bd_median_rad_s", None, 0, "motion slots",
                                           no_v if no_velocities else why),
    }


@dataclass
class _SlotScan:
    """What the pass over the classified slots gathers: residual moments at rest, |v - bd| in motion, counts."""

    mq: _Moments
    """Moments of the angle residuals at the rest slots."""
    mv: _Moments
    """Moments of the velocity residuals at the rest slots (empty without velocities)."""
    motion_err: list[np.ndarray]
    """``|v - bd|`` at the motion slots, one array per chunk that has any."""
    n_rest: int = 0
    n_motion: int = 0


def _scan_slots(t_ns: np.ndarray, q: np.ndarray, v: np.ndarray | None) -> _SlotScan:
    """The rest moments, motion errors and slot counts of the classified slots, gathered chunk by chunk."""
    n = int(t_ns.shape[0])
    half_c, half_n = CLASSIFY_WINDOW // 2, NOISE_WINDOW // 2
    scan = _SlotScan(_Moments(q.shape[1]), _Moments(q.shape[1]), [])
    first, stop = half_c + 1, n - half_c  # classified slots k in [first, stop)
    for a in range(first, stop, CHUNK_SLOTS):
        b = min(a + CHUNK_SLOTS, stop)
        lo, hi = a - half_c - 1, b + half_c  # samples a-51 .. b+49
        qs = np.asarray(q[lo:hi], dtype=float)
        dt_s = (np.diff(t_ns[lo:hi]) / 1e9)[:, None]
        bd = np.diff(qs, axis=0) / dt_s  # slots a-50 .. b+49, (b - a + 100, 7) rad/s
        m = _centred_mean(np.abs(bd).max(axis=1), CLASSIFY_WINDOW)  # slots a .. b-1
        rest = m < REST_BELOW_RAD_S
        moving = m > MOTION_ABOVE_RAD_S
        scan.n_rest += int(rest.sum())
        scan.n_motion += int(moving.sum())
        if rest.any():
            scan.mq.add(_residual(qs, a - lo, b - lo, half_n)[rest])
            if v is not None:
                scan.mv.add(_residual(np.asarray(v[lo:hi], dtype=float), a - lo, b - lo, half_n)[rest])
        if v is not None and moving.any():
            k = np.flatnonzero(moving)  # chunk slot index; sample a + k, bd row k + half_c
            scan.motion_err.append(np.abs(np.asarray(v[a + k], dtype=float) - bd[k + half_c]))
    return scan


def _slot_figures(scan: _SlotScan, classified: int, no_velocities: bool, no_v: str) -> dict[str, Figure]:
    """The two noise figures and the motion figure from a scan of the classified slots."""
    n_rest, n_motion = scan.n_rest, scan.n_motion
    no_rest = (f"no rest slots ({CLASSIFY_WINDOW}-slot mean of max |bd| never below {REST_BELOW_RAD_S} rad/s "
               f"in {classified} classified slots)")
    no_motion = (f"no motion slots ({CLASSIFY_WINDOW}-slot mean of max |bd| never above {MOTION_ABOVE_RAD_S} "
                 f"rad/s in {classified} classified slots)")
    figs: dict[str, Figure] = {}
    figs["angle_noise_rest_rad"] = _noise("angle_noise_rest_rad", scan.mq, n_rest, no_rest)
    figs["velocity_noise_rest_rad_s"] = (
        Figure("velocity_noise_rest_rad_s", None, n_rest, "rest slots", no_v) if no_velocities
        else _noise("velocity_noise_rest_rad_s", scan.mv, n_rest, no_rest))
    if no_velocities:
        figs["motion_v_bd_median_rad_s"] = Figure("motion_v_bd_median_rad_s", None, n_motion, "motion slots", no_v)
    elif n_motion == 0:
        figs["motion_v_bd_median_rad_s"] = Figure("motion_v_bd_median_rad_s", None, 0, "motion slots", no_motion)
    else:
        figs["motion_v_bd_median_rad_s"] = Figure("motion_v_bd_median_rad_s",
                                                  float(np.median(np.concatenate(scan.motion_err))), n_motion,
                                                  "motion slots")
    return figs


def _residual(x: np.ndarray, a: int, b: int, half: int) -> np.ndarray:
    """``x[k] - mean(x[k-half .. k+half])`` for rows ``k = a .. b-1`` of ``x``."""
    return x[a:b] - _centred_mean(x[a - half : b + half], 2 * half + 1)


def _noise(name: str, mom: _Moments, n_rest: int, no_rest: str) -> Figure:
    if n_rest == 0:
        return Figure(name, None, 0, "rest slots", no_rest)
    per_joint = mom.std()
    return Figure(name, float(np.median(per_joint)), n_rest, "rest slots",
                  per_joint=tuple(float(x) for x in per_joint))


def _ordered(figs: dict[str, Figure]) -> dict[str, Figure]:
    return {k: figs[k] for k in LABELS}


# --- reading ----------------------------------------------------------------------------------------------


def sensor_stats(path: str | os.PathLike, joint_topic: str | None = None) -> SensorStats:
    """Read a log's JointState stream (MCAP, ROS 2 bag, ROS 1 bag) and measure its four figures.

    Args:
        path: the log.
        joint_topic: the JointState topic; by default the one :func:`load_trajectory` would pick.

    Raises:
        LogFormatError: unreadable or truncated log, timestamps going backwards, non-finite angles.
        TopicError: no (or several) JointState topics; joints that do not match the Panda.
    """
    path = Path(path)
    kind = Tr._kind(path)
    src: Tr._McapSource | Tr._BagSource = Tr._McapSource(path) if kind == "mcap" else Tr._BagSource(path)
    topic = Tr._pick_joint_topic(src.topics, joint_topic, path)
    js = src.joint_states(topic)
    if len(js.log_time_ns) == 0:
        raise TopicError(f"topic {topic} has no messages")
    arm, _ = Tr.match_joints(js.names)
    header = bool(np.all(js.stamp_ns > 0))
    t_ns, keep, dropped = Tr._clean_times(js.stamp_ns if header else js.log_time_ns, topic)
    q = Tr._cols(Tr._rows(js.position, keep), arm)
    bad = ~np.isfinite(q)
    if bad.any():
        i = int(np.argmax(bad.any(axis=1)))
        raise LogFormatError(f"joint angle {js.names[arm[int(np.argmax(bad[i]))]]} is not finite in message {i} "
                             f"of {topic}; values must be finite")
    v = Tr._cols(Tr._rows(js.velocity, keep), arm)
    source = {"path": str(path), "format": kind, "joint_topic": topic,
              "timestamps": "header.stamp" if header else "log time", "duplicates_dropped": dropped}
    finite = np.isfinite(v).all(axis=1)
    if finite.all():
        return compute_sensor_stats(t_ns, q, v, source)
    why = ("the log has no joint velocities" if not finite.any()
           else f"joint velocities missing or not finite in {int((~finite).sum())} of {len(finite)} messages")
    return compute_sensor_stats(t_ns, q, None, source, no_velocity=why)


# --- text -------------------------------------------------------------------------------------------------


def render_sensor_stats(s: SensorStats | dict[str, Any], indent: str = "  ") -> str:
    """The text block ``gsc-replay inspect --sensor-stats`` prints, from the stats or their :meth:`to_dict`."""
    d = s.to_dict() if isinstance(s, SensorStats) else s
    head = f"{indent}sensor stats"
    if d.get("joint_topic"):
        head += f" of {d['joint_topic']}" + (f" ({d['timestamps']})" if d.get("timestamps") else "")
    step = f", median step {d['median_step_ms']:.3f} ms" if d["median_step_ms"] is not None else ""
    lines = [f"{head}: {d['samples']} samples, {d['steps']} steps{step}; {d['classified_slots']} classified "
             f"slots: {d['rest_slots']} rest, {d['motion_slots']} motion"]
    lines.append(f"{indent}  {'figure':32s} {'value':>10s}  {'real Franka (range)':30s} {'ratio':>8s}  from")
    for name, f in d["figures"].items():
        label, unit = LABELS[name]
        pct = name == "missing_share"
        scale, fmt = (100.0, ".3f") if pct else (1.0, ".3g")
        low, high = f["reference_range"]
        value = "-" if f["value"] is None else format(f["value"] * scale, fmt)
        ref_text = f"{f['reference'] * scale:.3g} ({low * scale:.3g} to {high * scale:.3g})"
        ratio = "-" if f["ratio"] is None else f"{f['ratio']:.3g}"
        basis = (f"{f['missing_steps']} of {f['count']} steps" if "missing_steps" in f
                 else f"{f['count']} {f['count_of']}")
        lines.append(f"{indent}  {label + ' (' + ('%' if pct else unit) + ')':32s} {value:>10s}  {ref_text:30s} "
                     f"{ratio:>8s}  {basis}")
    if d.get("not_computed"):
        lines.append(f"{indent}  not computed: {d['not_computed']}")
    return "\n".join(lines)
