"""Sensor statistics (logs/sensor_stats.py, inspect --sensor-stats): figures of synthetic logs with known statistics,
written to files and read back; the bundled logs' ideal figures; bad inputs; the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner, Result

from gsc_replay import robot
from gsc_replay.cli import main
from gsc_replay.logs import sensor_stats as S
from gsc_replay.logs import writer as W
from gsc_replay.logs.writer import write_episode
from tests.conftest import DEFAULT_DATASET
from tests.fixtures.episodes import make_episode
from tests.fixtures.robot_logs import write_mcap_joint_states, write_rosbag2

SIGMA_Q, SIGMA_V = 5e-6, 1e-3  # rad, rad/s: a real Franka's order
OFFSET_LO, OFFSET_HI = 0.005, 0.021  # |v - bd| in motion ~ U(lo, hi): median 0.013 rad/s
REST, MOTION = 3000, 10000  # samples: rest, motion (joint 1 ramps at 3 rad/s), rest
DROP_EVERY = 400  # every 400th sample is dropped (never two in a row)
SHRINK = np.sqrt(1 - 1 / S.NOISE_WINDOW)  # white noise minus its own 51-slot mean: sigma * sqrt(50/51)


def known_stream(seed: int = 0):
    """Samples ``(t_ns, q (N, 7), v (N, 7))`` with known noise, motion offsets and dropped samples."""
    rng = np.random.default_rng(seed)
    n = 2 * REST + MOTION
    keep = np.arange(n) % DROP_EVERY != DROP_EVERY // 2  # all inside the log
    t_ns = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64)[keep] * 1_000_000
    t_s = (t_ns - t_ns[0]) / 1e9
    q = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.8, 0.7]) + rng.normal(0, SIGMA_Q, (len(t_ns), 7))
    start, end = REST * 1e-3, (REST + MOTION) * 1e-3
    q[:, 0] += 3.0 * (np.clip(t_s, start, end) - start)  # 3 rad/s: one motion slot makes a window not rest
    v = rng.normal(0, SIGMA_V, q.shape)
    moving = (t_s > start) & (t_s <= end)
    bd = np.diff(q, axis=0) / np.diff(t_s)[:, None]
    offset = rng.uniform(OFFSET_LO, OFFSET_HI, q.shape) * rng.choice([-1, 1], q.shape)
    v[1:][moving[1:]] = bd[moving[1:]] + offset[1:][moving[1:]]
    return t_ns, q, v, int((~keep).sum())


def episode_of(t_ns, q, v):
    ep = make_episode(n_slots=len(t_ns))
    ep.t_ns = t_ns
    ep.position = np.hstack([q, np.full((len(t_ns), 2), 0.04)])
    ep.velocity = np.hstack([v, np.zeros((len(t_ns), 2))])
    return ep


@pytest.fixture(scope="module")
def known_log(tmp_path_factory):
    t_ns, q, v, dropped = known_stream()
    path = write_episode(tmp_path_factory.mktemp("ss") / "known.mcap", episode_of(t_ns, q, v))
    return path, (t_ns, q, v, dropped)


def test_known_statistics_are_recovered_from_a_written_log(known_log):
    path, (t_ns, _, _, dropped) = known_log
    s = S.sensor_stats(path)
    f = s.figures
    assert s.samples == len(t_ns) and s.steps == len(t_ns) - 1 and s.classified_slots == len(t_ns) - 101
    # rest: both rest segments less the 50 slots at the log's ends and within 50 of the motion (+ dropped)
    assert 2 * REST - 250 < s.rest_slots <= 2 * REST - 200
    assert MOTION - 300 < s.motion_slots < MOTION + 100
    # Noise: the std of ~5800 residuals per joint has relative sd ~ 1/sqrt(2 * 5800) = 0.9 %; the median of
    # 7 joints is no worse: 4 % is over 4 sd.
    assert f["angle_noise_rest_rad"].value == pytest.approx(SIGMA_Q * SHRINK, rel=0.04)
    assert f["velocity_noise_rest_rad_s"].value == pytest.approx(SIGMA_V * SHRINK, rel=0.04)
    assert all(x == pytest.approx(SIGMA_Q * SHRINK, rel=0.08) for x in f["angle_noise_rest_rad"].per_joint)
    # Motion: the sample median of ~68000 U(0.005, 0.021) values has sd 1 / (2 f sqrt(n)) = 3e-5 (f = 62.5);
    # up to 100 boundary slots x 7 of rest noise (|v - bd| ~ 5e-3) move it by at most 700 / n / f = 1.6e-4.
    assert f["motion_v_bd_median_rad_s"].value == pytest.approx((OFFSET_LO + OFFSET_HI) / 2, abs=3e-4)
    # Missing: exactly the dropped samples.
    assert f["missing_share"].missing == dropped == (2 * REST + MOTION) // DROP_EVERY
    assert f["missing_share"].value == dropped / (len(t_ns) - 1)
    assert f["angle_noise_rest_rad"].ratio == pytest.approx(f["angle_noise_rest_rad"].value / 5.5e-6)
    assert s.missing_line() is None and s.source["timestamps"] == "header.stamp"


def test_chunking_does_not_change_the_figures(known_log, monkeypatch):
    _, (t_ns, q, v, _) = known_log
    whole = S.compute_sensor_stats(t_ns, q, v)
    monkeypatch.setattr(S, "CHUNK_SLOTS", 777)
    chunked = S.compute_sensor_stats(t_ns, q, v)
    assert (chunked.rest_slots, chunked.motion_slots) == (whole.rest_slots, whole.motion_slots)
    for k, fig in whole.figures.items():
        assert chunked.figures[k].value == pytest.approx(fig.value, rel=1e-9)


def test_window_edges_are_neither_rest_nor_motion():
    t = np.arange(102, dtype=np.int64) * 1_000_000
    q = np.zeros((102, 7))
    s = S.compute_sensor_stats(t, q, q.copy())  # 101 slots: exactly one full window, centred on slot 51
    assert (s.classified_slots, s.rest_slots, s.motion_slots) == (1, 1, 0)
    assert s.figures["angle_noise_rest_rad"].value == 0.0
    short = S.compute_sensor_stats(t[:101], q[:101], q[:101])
    assert short.classified_slots == 0 and short.figures["missing_share"].value == 0.0
    assert "too short for the 101-slot window (101 samples; needs at least 102)" in short.missing_line()
    assert short.figures["angle_noise_rest_rad"].value is None


def test_bag_without_velocities_and_mcap_from_elsewhere(tmp_path):
    t_ns, q, v, _ = known_stream(seed=1)
    names = robot.ARM_JOINTS
    n = 4000  # rest, then the ramp
    bag = write_rosbag2(tmp_path / "bag", t_ns[:n], names, q[:n])
    s = S.sensor_stats(bag)
    assert s.figures["velocity_noise_rest_rad_s"].value is None
    assert s.figures["motion_v_bd_median_rad_s"].reason == "the log has no joint velocities"
    assert s.figures["angle_noise_rest_rad"].value == pytest.approx(SIGMA_Q * SHRINK, rel=0.08)
    assert s.figures["missing_share"].missing == n // DROP_EVERY
    other = write_mcap_joint_states(tmp_path / "other.mcap", t_ns[:n], names, q[:n], v[:n])
    o = S.sensor_stats(other)
    assert o.source["format"] == "mcap" and o.rest_slots == s.rest_slots
    assert o.figures["velocity_noise_rest_rad_s"].value == pytest.approx(SIGMA_V * SHRINK, rel=0.08)


def test_no_rest_and_no_motion():
    t = np.arange(1000, dtype=np.int64) * 1_000_000
    still = np.zeros((1000, 7))
    s = S.compute_sensor_stats(t, still, still)
    assert s.motion_slots == 0 and s.figures["motion_v_bd_median_rad_s"].value is None
    assert s.missing_line().startswith("motion |v - bd| median: no motion slots")
    ramp = still + np.arange(1000)[:, None] * 1e-3  # 1 rad/s on every joint
    m = S.compute_sensor_stats(t, ramp, np.ones((1000, 7)))
    assert m.rest_slots == 0 and m.motion_slots == 899
    assert m.figures["angle_noise_rest_rad"].value is None and m.figures["velocity_noise_rest_rad_s"].value is None
    assert m.figures["motion_v_bd_median_rad_s"].value == pytest.approx(0.0, abs=1e-9)
    assert "angle noise at rest, velocity noise at rest: no rest slots" in m.missing_line()


# The figures of the bundled logs (the franka sensor profile), pinned: rest and motion slots, angle and
# velocity noise at rest, motion |v - bd| median, missing share. Each is within 2x of the real Panda's
# (tests/test_realism.py checks every bundled log against those).
BUNDLED = {
    "pick_place_seed0": (1137, 3132, 6.019e-06, 1.011e-03, 1.298e-02, 0.003353),
    "pick_toss_seed0": (1546, 4115, 5.685e-06, 1.002e-03, 1.281e-02, 0.002927),
    "push_pull_seed0": (1114, 4623, 6.584e-06, 1.043e-03, 1.280e-02, 0.003873),
}


@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_bundled_logs_figures(name):
    rest, motion, angle, vel, mot, miss = BUNDLED[name]
    s = S.sensor_stats(DEFAULT_DATASET / f"{name}.mcap")
    assert (s.rest_slots, s.motion_slots) == (rest, motion)
    assert s.figures["angle_noise_rest_rad"].value == pytest.approx(angle, rel=5e-3)
    assert s.figures["velocity_noise_rest_rad_s"].value == pytest.approx(vel, rel=5e-3)
    assert s.figures["motion_v_bd_median_rad_s"].value == pytest.approx(mot, rel=5e-3)
    assert s.figures["missing_share"].value == pytest.approx(miss, rel=5e-3)


# --- CLI ----------------------------------------------------------------------------------------------------


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def test_cli_text_and_json(known_log):
    path, (_, _, _, dropped) = known_log
    r = run("inspect", path, "--sensor-stats")
    assert r.exit_code == 0, r.output
    assert "sensor stats of /joint_states (header.stamp)" in r.output
    line = next(x for x in r.output.splitlines() if "missing samples (%)" in x)
    assert f"{dropped} of" in line and "0.28 (0.13 to 0.4)" in line
    assert "not computed" not in r.output
    r = run("inspect", path, "--sensor-stats", "--json")
    assert r.exit_code == 0
    d = json.loads(r.output)["sensor_stats"]
    f = d["figures"]
    assert f["velocity_noise_rest_rad_s"]["value"] == pytest.approx(SIGMA_V * SHRINK, rel=0.04)
    assert f["missing_share"]["missing_steps"] == dropped and f["missing_share"]["reference"] == 0.0028
    assert d["rest_slots"] == f["angle_noise_rest_rad"]["count"] and d["not_computed"] is None
    assert "sensor_stats" not in json.loads(run("inspect", path, "--json").output)


def _lines(r: Result) -> list[str]:
    return [x for x in r.output.splitlines() if x.strip()]


def test_cli_bad_inputs(tmp_path):
    t_ns, q, v, _ = known_stream()
    short = write_episode(tmp_path / "short.mcap", episode_of(t_ns[:80], q[:80], v[:80]))
    r = run("inspect", short, "--sensor-stats")
    assert r.exit_code == 0
    assert [x for x in _lines(r) if "not computed" in x] == [
        "    not computed: angle noise at rest, velocity noise at rest, motion |v - bd| median: too short for the "
        "101-slot window (80 samples; needs at least 102)"]
    d = json.loads(run("inspect", short, "--sensor-stats", "--json").output)["sensor_stats"]
    assert d["figures"]["angle_noise_rest_rad"] == {**d["figures"]["angle_noise_rest_rad"], "value": None,
                                                    "ratio": None}
    assert d["figures"]["missing_share"]["value"] == 0.0
    one = write_episode(tmp_path / "one.mcap", episode_of(t_ns[:1], q[:1], v[:1]))
    r = run("inspect", one, "--sensor-stats")
    assert r.exit_code == 1 and _lines(r) == [
        "error: sensor stats: nothing could be measured: angle noise at rest, velocity noise at rest, motion "
        "|v - bd| median: too short for the 101-slot window (1 samples; needs at least 102); missing samples: "
        "1 sample(s), no time step"]
    (tmp_path / "a.txt").write_text("hello")
    r = run("inspect", tmp_path / "a.txt", "--sensor-stats")
    assert r.exit_code == 1 and len(_lines(r)) == 1 and "not an MCAP file" in r.output
    bag = write_rosbag2(tmp_path / "bag", t_ns[:3000], robot.ARM_JOINTS, q[:3000])
    r = run("inspect", bag, "--sensor-stats")
    assert r.exit_code == 0, r.output
    assert "velocity noise at rest, motion |v - bd| median: the log has no joint velocities" in r.output
    plain = run("inspect", bag)  # a bag without --sensor-stats: the same summary as an MCAP's
    assert plain.exit_code == 0 and robot.ARM_JOINTS[0] in plain.output, plain.output
    assert run("inspect", short, "--sensor-stats", "--bogus").exit_code == 2


def test_cli_truncated_log_exit_3(tmp_path, monkeypatch):
    monkeypatch.setattr(W, "BLOCK_SLOTS", 100)
    ep = make_episode(n_slots=600)
    path = write_episode(tmp_path / "full.mcap", ep)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    r = run("inspect", cut, "--sensor-stats", "--json")
    assert r.exit_code == 3
    d = json.loads(r.output)["sensor_stats"]
    why = "the log is truncated or damaged; sensor stats need a complete file"
    assert all(f["value"] is None and f["reason"] == why for f in d["figures"].values())
