"""The truth topic and the error reference: what a twin's errors are measured against."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay import robot
from gsc_replay.cli import main
from gsc_replay.config import SLOT_NS
from gsc_replay.errors import ConfigError, LogFormatError
from gsc_replay.logs import cdr
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import Trajectory, load_trajectory
from gsc_replay.logs.writer import Stream, write_streams
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.sim.metrics import error_scales
from gsc_replay.sim.reference import (
    SMOOTH_ORDER,
    SMOOTH_WINDOW_SLOTS,
    log_reference,
    resolve,
    savgol_kernels,
    smooth_readings,
)

T0 = 1_700_000_000_000_000_000


def test_truth_topic_is_the_simulators_state(recorded_push_pull, tmp_path: Path) -> None:
    """The franka log's truth topic is what the ideal sensor (which reports the simulator's state unchanged) logs for
    the same seed: the sensor model acts after the simulation, so both recordings share one physical run."""
    pytest.importorskip("pybullet")
    from gsc_replay.logs.writer import write_episode  # noqa: PLC0415
    from gsc_replay.recorders.record import record_episode  # noqa: PLC0415
    from gsc_replay.recorders.sensors import PROFILES  # noqa: PLC0415

    path, ep, _ = recorded_push_pull
    ideal, _ = record_episode("push_pull", 1, joint_sensor=PROFILES["ideal"])
    assert ep.has_truth and ideal.has_truth
    assert np.array_equal(ep.truth_position, ideal.position)
    assert np.array_equal(ep.truth_velocity, ideal.velocity)
    assert np.array_equal(ep.truth_effort, ideal.effort)
    assert np.array_equal(ideal.truth_position, ideal.position)  # the ideal sensor reports the truth
    # the franka readings are not the truth: noise of the sensor profile's size
    d = ep.position[:, :7] - ep.truth_position[:, :7]
    assert 3e-6 < np.std(d) < 3e-5
    # the file's truth topic, on the slot grid, is the same state
    traj = load_trajectory(path)
    assert traj.truth_problem is None and traj.source["truth_topic"] == T.TOPIC_TRUTH_JOINT_STATES
    assert np.array_equal(traj.q_true, ep.truth_position[:, :7])
    assert np.array_equal(traj.dq_true, ep.truth_velocity[:, :7])
    assert resolve(traj).name == "truth" and log_reference(path) == "truth"
    ideal_path = write_episode(tmp_path / "ideal.mcap", ideal)
    r = CliRunner().invoke(main, ["inspect", str(ideal_path)])
    assert r.exit_code == 0, r.output
    assert f"ground truth: {T.TOPIC_TRUTH_JOINT_STATES} ({ideal.n_slots} messages)" in r.output
    assert f"joints ({T.TOPIC_JOINT_STATES})" in r.output


class _Silent:
    """Sends nothing, ever."""

    def reset(self, view, rows) -> None:
        pass

    def decide(self, view, rows) -> np.ndarray:
        return np.zeros(len(rows), dtype=bool)


def _at_rest(n: int = 3000, sigma_q: float = 1e-5, sigma_v: float = 1e-3, seed: int = 7) -> Trajectory:
    """An arm at rest: constant true state, readings = truth + noise, except slot 0, which reads the truth."""
    rng = np.random.default_rng(seed)
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    q_true = np.tile(q0, (n, 1))
    q = q_true + sigma_q * rng.standard_normal((n, 7))
    dq = sigma_v * rng.standard_normal((n, 7))
    q[0], dq[0] = q0, 0.0
    return Trajectory(t_ns=T0 + np.arange(n, dtype=np.int64) * SLOT_NS, q=q, dq=dq, q_true=q_true,
                      dq_true=np.zeros((n, 7)), source={"path": "at-rest"})


def test_a_silent_sender_at_rest_is_not_charged_for_the_sensor_noise() -> None:
    traj = _at_rest()
    runs = {ref: replay(traj, ("wired", "silent"), seeds=[0], cfg=ReplayConfig(error_reference=ref),
                        policies={"silent": _Silent()}) for ref in ("truth", "readings")}
    silent_truth = runs["truth"]["variants"]["silent"]
    assert runs["truth"]["error_reference"] == "truth"
    assert silent_truth["cumulative_load_bytes"] == 0
    # the twin holds the state it was started with, which is the truth: no error against the truth
    assert silent_truth["mean_angle_error"] < 1e-12
    assert silent_truth["mean_velocity_error"] < 1e-12
    # against the readings the same twin is charged every slot's noise: E|N(0, s)| = s sqrt(2 / pi), over the ranges
    q_rng, v_rng = error_scales()
    silent_readings = runs["readings"]["variants"]["silent"]
    want_q = 1e-5 * np.sqrt(2 / np.pi) * np.mean(1 / q_rng) * (len(traj.q) - 1) / len(traj.q)
    want_v = 1e-3 * np.sqrt(2 / np.pi) * np.mean(1 / v_rng) * (len(traj.q) - 1) / len(traj.q)
    assert silent_readings["mean_angle_error"] == pytest.approx(want_q, rel=0.03)
    assert silent_readings["mean_velocity_error"] == pytest.approx(want_v, rel=0.03)
    # Wired follows the noisy readings: against the truth it carries the noise once, not the silent twin's zero
    assert runs["truth"]["variants"]["wired"]["mean_angle_error"] > 0.3 * want_q


def test_smoother_is_exact_on_polynomials_of_its_order_and_reduces_white_noise() -> None:
    t = np.arange(4000) * 1e-3
    cubic = np.stack([0.3 + 0.5 * t - 0.2 * t**2 + 0.05 * t**3, -0.1 * t**3], axis=1)
    d_cubic = np.stack([0.5 - 0.4 * t + 0.15 * t**2, -0.3 * t**2], axis=1)
    q, dq = smooth_readings(cubic)
    assert np.allclose(q[40:-40], cubic[40:-40], atol=1e-12, rtol=0)
    assert np.allclose(dq[40:-40], d_cubic[40:-40], atol=1e-9, rtol=0)
    # a kernel of the value sums to 1 and of the derivative to 0; both are symmetric / antisymmetric (non-causal)
    k0, k1 = savgol_kernels(SMOOTH_WINDOW_SLOTS, SMOOTH_ORDER)
    assert k0.sum() == pytest.approx(1.0) and k1.sum() == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(k0, k0[::-1]) and np.allclose(k1, -k1[::-1])
    noise = 1e-5 * np.random.default_rng(3).standard_normal((4000, 1))
    qs, _ = smooth_readings(noise)
    assert np.std(qs[40:-40]) == pytest.approx(1e-5 * np.sqrt(np.sum(k0**2)), rel=0.1)
    with pytest.raises(ConfigError, match="odd"):
        savgol_kernels(40, 3)


def _joint_state_stream(topic: str, t_ns: np.ndarray, q: np.ndarray, names=robot.ALL_JOINTS) -> Stream:
    n = len(t_ns)
    pos = np.zeros((n, len(names)))
    pos[:, :7] = q
    payloads = [cdr.encode_joint_state(int(t), "", names, pos[k], np.zeros(len(names)), np.zeros(len(names))).template
                for k, t in enumerate(t_ns)]
    return Stream(topic, T.JOINT_STATE, t_ns, payloads)


def _log(tmp_path: Path, name: str, truth_slots: np.ndarray | None = None, truth_names=robot.ALL_JOINTS,
         n: int = 200) -> Path:
    """A log with readings at every slot and a truth topic at ``truth_slots`` (None: no truth topic)."""
    t_ns = T0 + np.arange(n, dtype=np.int64) * SLOT_NS
    q = np.tile([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], (n, 1)) + 1e-4 * np.arange(n)[:, None] / n
    streams = [_joint_state_stream(T.TOPIC_JOINT_STATES, t_ns, q + 1e-5)]
    if truth_slots is not None:
        streams.append(_joint_state_stream(T.TOPIC_TRUTH_JOINT_STATES, t_ns[truth_slots], q[truth_slots],
                                           truth_names))
    path = tmp_path / name
    with open(path, "wb") as f:
        write_streams(f, streams, {})
    return path


def test_a_truth_topic_that_does_not_match_the_readings_is_refused_in_one_line(tmp_path: Path) -> None:
    n = 200
    short = _log(tmp_path, "short.mcap", np.arange(n - 20))
    renamed = _log(tmp_path, "renamed.mcap", np.arange(n),
                   truth_names=tuple(f"other_joint{k}" for k in range(9)))
    good = _log(tmp_path, "good.mcap", np.arange(n))
    none = _log(tmp_path, "none.mcap", None)
    assert load_trajectory(good).truth_problem is None
    why = {"short": "lacks the true state of 20 of the 200 readings (the first at t = 0.180 s)",
           "renamed": "names the joints other_joint1"}
    for path, text in ((short, why["short"]), (renamed, why["renamed"])):
        traj = load_trajectory(path)
        assert traj.q_true is None and text in traj.truth_problem
        with pytest.raises(LogFormatError, match="pass --error-reference readings"):
            resolve(traj, "auto")
        r = CliRunner().invoke(main, ["replay", str(path), "--variant", "wired,wireless", "--seeds", "0"])
        assert r.exit_code != 0
        assert text in r.output and "Traceback" not in r.output
        assert len(r.output.strip().splitlines()) == 1
        # asked for, the readings reference measures the same log
        r = CliRunner().invoke(main, ["replay", str(path), "--variant", "wired,wireless", "--seeds", "0",
                                      "--error-reference", "readings"])
        assert r.exit_code == 0, r.output
    # a log without a truth topic (a real robot's) is measured against the smoothed readings; truth is refused
    traj = load_trajectory(none)
    assert resolve(traj).name == "smoothed" and log_reference(none) == "smoothed"
    with pytest.raises(LogFormatError, match="no truth topic"):
        resolve(traj, "truth")
    with pytest.raises(ConfigError, match="error reference 'exact'"):
        ReplayConfig(error_reference="exact")
