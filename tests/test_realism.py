"""The realistic physical twin: sensor statistics of the default dataset against a real Panda's, sensor
profiles and their validation, varied episodes, splits, unbundled episodes, joint friction."""

from __future__ import annotations

import json
import math
from itertools import combinations

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.config import TASKS
from gsc_replay.errors import ConfigError
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.mcap_reader import episode_metadata, read_index
from gsc_replay.logs.sensor_stats import sensor_stats
from gsc_replay.logs.trajectory import load_trajectory
from tests.conftest import DEFAULT_DATASET

pytest.importorskip("pybullet")
from gsc_replay.recorders.build import complete_dataset
from gsc_replay.recorders.physics import ArmPhysics
from gsc_replay.recorders.sensors import PROFILE_NUMBERS, PROFILES, load_sensor_profile

MANIFEST = load_manifest(DEFAULT_DATASET)
BUNDLED = [e for e in MANIFEST["episodes"] if e["bundled"]]


@pytest.mark.parametrize("entry", BUNDLED, ids=lambda e: e["file"])
def test_default_dataset_has_a_real_frankas_sensor_statistics(entry):
    stats = sensor_stats(DEFAULT_DATASET / entry["file"])
    for name, fig in stats.figures.items():
        assert fig.value is not None, name
        assert 0.5 <= fig.ratio <= 2.0, f"{name}: {fig.value:.3g} is {fig.ratio:.2f}x the real Panda's"


def test_ideal_profile_is_far_from_a_real_franka(recorded_ideal):
    stats = sensor_stats(recorded_ideal)
    figs = stats.figures
    # the simulator's true state: the velocity is the derivative of the angles to rounding, no sample is
    # missing (its rest figures are the torque-controlled arm's own residual motion, not sensor noise)
    assert figs["motion_v_bd_median_rad_s"].ratio < 1e-6
    assert figs["missing_share"].value == 0


@pytest.fixture(scope="module")
def recorded_ideal(tmp_path_factory):
    out = tmp_path_factory.mktemp("ideal") / "push_pull_ideal.mcap"
    r = CliRunner().invoke(main, ["record", "--task", "push_pull", "--seed", "12", "--sensor-profile", "ideal",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_profile_parameters_are_in_the_metadata():
    meta = episode_metadata(read_index(DEFAULT_DATASET / BUNDLED[0]["file"]))
    prof = PROFILES["franka"]
    assert meta["joint_sensor_profile"] == "franka"
    for k in PROFILE_NUMBERS:
        assert float(meta[f"joint_sensor_{k}"]) == getattr(prof, k)
    assert meta["arm_friction_coulomb_nm"].split(",")[3] == f"{ArmPhysics().coulomb_nm[3]:.6g}"
    assert int(meta["joint_states_missing"]) > 0


def _write(tmp_path, obj) -> str:
    path = tmp_path / "profile.json"
    path.write_text(json.dumps(obj))
    return str(path)


def _values(**change):
    d = {k: getattr(PROFILES["franka"], k) for k in PROFILE_NUMBERS}
    d.update(change)
    return d


def test_a_fitted_profile_file_loads(tmp_path):
    prof = load_sensor_profile(_write(tmp_path, {"name": "my_panda", **_values(angle_noise_rad=3e-6)}))
    assert prof.name == "my_panda" and prof.angle_noise_rad == 3e-6 and prof.missing_run_max == 4


@pytest.mark.parametrize(("obj", "message"), [
    ({k: v for k, v in _values().items() if k != "velocity_noise_rad_s"}, "missing parameter 'velocity_noise_rad_s'"),
    (_values(angle_noise_rad=-1e-6), "angle_noise_rad must be finite and >= 0"),
    (_values(effort_noise_nm="0.1"), "effort_noise_nm must be a number"),
    ({**_values(), "colour": 3}, "unknown key 'colour'"),
    (_values(missing_step_share=1.0), "missing_step_share must be below 1"),
    (_values(missing_run_max=2.5), "missing_run_max must be a whole number"),
    ([1, 2], "must be a JSON object"),
])
def test_bad_profiles_are_refused_by_name(tmp_path, obj, message):
    with pytest.raises(ConfigError, match=message):
        load_sensor_profile(_write(tmp_path, obj))


def test_non_finite_parameter_is_refused(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(_values()).replace("5.5e-06", "NaN"))
    with pytest.raises(ConfigError, match="angle_noise_rad must be finite"):
        load_sensor_profile(str(path))


def test_record_with_a_bad_profile_is_a_one_line_error_and_writes_nothing(tmp_path):
    out = tmp_path / "x.mcap"
    r = CliRunner().invoke(main, ["record", "--task", "push_pull", "--sensor-profile",
                                  _write(tmp_path, _values(velocity_filter_s=math.inf)), "--out", str(out)])
    assert r.exit_code == 2
    assert r.output.strip().count("\n") == 0 and "velocity_filter_s must be finite" in r.output
    assert not out.exists()
    r = CliRunner().invoke(main, ["record", "--task", "push_pull", "--sensor-profile", "nosuch", "--out", str(out)])
    assert r.exit_code == 2 and "neither a built-in (franka, ideal)" in r.output and not out.exists()


def test_splits_are_named_and_large_enough():
    for task in TASKS:
        eps = [e for e in MANIFEST["episodes"] if e["task"] == task]
        counts = {s: sum(e["split"] == s for e in eps) for s in ("train", "validation", "test")}
        assert counts["train"] >= 8 and counts["validation"] >= 4 and counts["test"] >= 4, (task, counts)
        assert all(e["success"] for e in eps)
        assert {e["split"] for e in eps if e["bundled"]} == {"train", "validation", "test"}


def _phase_points(traj) -> dict[tuple[int, float], np.ndarray]:
    """The arm's angles at 0, 1/4, 1/2, 3/4 and the end of each phase's first stretch."""
    out = {}
    ph = traj.phase
    for code in np.unique(ph):
        idx = np.flatnonzero(ph == code)
        run = idx[: np.argmax(np.diff(idx) > 1) + 1] if np.any(np.diff(idx) > 1) else idx
        for f in (0.0, 0.25, 0.5, 0.75, 1.0):
            out[int(code), f] = traj.q[run[round(f * (len(run) - 1))]]
    return out


@pytest.mark.parametrize("task", TASKS)
def test_any_two_episodes_of_a_task_differ_by_03_rad_somewhere(task):
    """The 16 train and validation episodes of a task (the unbundled ones recorded by the session fixture), 120
    pairs; the test split is left to final runs."""
    files = [DEFAULT_DATASET / e["file"] for e in MANIFEST["episodes"] if e["task"] == task and e["split"] != "test"]
    assert len(files) == 16
    points = [_phase_points(load_trajectory(f)) for f in files]
    for a, b in combinations(range(len(files)), 2):
        common = points[a].keys() & points[b].keys()
        gap = max(float(np.max(np.abs(points[a][k] - points[b][k]))) for k in common)
        assert gap >= 0.3, f"{files[a].name} and {files[b].name} differ by only {gap:.3f} rad"


def test_unbundled_episodes_are_recorded_to_the_manifests_bytes(tmp_path):
    entry = next(e for e in MANIFEST["episodes"] if not e["bundled"] and e["task"] == "push_pull")
    manifest = dict(MANIFEST, episodes=[entry])
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    done = complete_dataset(tmp_path, jobs=1)
    assert [d["sha256"] for d in done] == [entry["sha256"]]
    assert complete_dataset(tmp_path) == []  # nothing left to do


def test_friction_model_identities():
    ph = ArmPhysics()
    fast = ph.friction_torque(np.full(7, 50.0))
    np.testing.assert_allclose(fast, np.asarray(ph.coulomb_nm) + 50.0 * np.asarray(ph.viscous_nm_s), rtol=1e-9)
    np.testing.assert_allclose(ph.friction_torque(-np.full(7, 50.0)), -fast)  # odd
    eps = 1e-7
    slope = ph.friction_torque(np.full(7, eps)) / eps
    np.testing.assert_allclose(slope, np.asarray(ph.coulomb_nm) / np.asarray(ph.stribeck_rad_s)
                               + np.asarray(ph.viscous_nm_s), rtol=1e-6)
    assert not ArmPhysics(friction=False).friction_torque(np.ones(7)).any()
