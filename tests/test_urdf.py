"""Another robot's description (``--urdf``): the Panda's URDF with every joint and link renamed
(``panda_joint1`` -> ``arm_shoulder_yaw``, ...), and the bundled push-and-pull log rewritten with the renamed
joints in its JointState topics (and the renamed URDF as its /robot_description). Its Pinocchio model is the
Panda's, mass for mass and pose for pose; ``replay --urdf --task`` of the renamed log gives the log's figures
value for value, as ``evaluate --urdf`` gives a sweep's; a URDF that is missing, not a URDF, not a 7-joint arm
with two fingers, or whose joints the log does not have, is refused before any work, in one line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_typestore

from gsc_replay import robot
from gsc_replay.errors import RobotDescriptionError
from gsc_replay.logs import cdr
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import TopicMap, load_trajectory

# the log, its replays (N slots, 2 seeds) and a sweep to evaluate
from tests.test_own_bags import LOG, one_line_error, replay_json, run, tiny_sweep

ARM = ("arm_shoulder_yaw", "arm_shoulder_pitch", "arm_upper_roll", "arm_elbow", "arm_forearm_roll",
       "arm_wrist_pitch", "arm_flange_roll")
JOINTS = {**dict(zip(robot.ARM_JOINTS, ARM, strict=True)),
          "panda_finger_joint1": "left_finger", "panda_finger_joint2": "right_finger",
          "panda_joint8": "flange_mount", "panda_hand_joint": "hand_mount", "panda_hand_tcp_joint": "tool_mount"}
LINKS = {**{f"panda_link{i}": f"arm_segment{i}" for i in range(9)},
         "panda_hand": "gripper_body", "panda_hand_tcp": "tool_point",
         "panda_leftfinger": "finger_left", "panda_rightfinger": "finger_right"}
RENAMED = {**JOINTS, **LINKS, "panda": "seven_axis_arm"}
"""Every name the Panda's URDF gives (joints, links, the robot) -> the other robot's."""
PANDA_JOINTS = [*robot.ARM_JOINTS, *robot.FINGER_JOINTS]


def renamed_urdf_text() -> str:
    """The Panda's URDF with every quoted name of :data:`RENAMED` replaced (mesh paths are untouched)."""
    return re.sub(r'"([^"]*)"', lambda m: f'"{RENAMED.get(m.group(1), m.group(1))}"', robot.urdf_text())


def rewrite_log(src: Path, dst: Path, urdf: str) -> Path:
    """``src`` record for record, but for the joint names of its JointState topics (renamed by :data:`JOINTS`)
    and its /robot_description (``urdf``); schemas, channels, metadata and every other message as they were."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        header = reader.get_header()
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile=header.profile, library=header.library)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        summary = reader.get_summary()
        assert summary is not None
        for sid, s in summary.schemas.items():
            schema_ids[sid] = w.register_schema(s.name, s.encoding, s.data)
        for cid, c in summary.channels.items():
            channel_ids[cid] = w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                  dict(c.metadata))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            data = message.data
            if schema is not None and schema.name == T.JOINT_STATE:
                msg = ts.deserialize_cdr(data, T.JOINT_STATE)
                msg.name = [JOINTS[n] for n in msg.name]
                data = bytes(ts.serialize_cdr(msg, T.JOINT_STATE))
            elif channel.topic == T.TOPIC_ROBOT_DESCRIPTION:
                data = cdr.encode_string(urdf)
            w.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time, message.sequence)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.finish()
    return dst


@pytest.fixture(scope="module")
def robot_files(tmp_path_factory) -> tuple[Path, Path]:
    """The renamed URDF and the renamed log."""
    d = tmp_path_factory.mktemp("other_robot")
    urdf = d / "seven_axis_arm.urdf"
    urdf.write_text(renamed_urdf_text())
    return urdf, rewrite_log(LOG, d / "other_robot_push_pull.mcap", renamed_urdf_text())


# ---------------------------------------------------------------------------------------------- the model

def test_the_renamed_urdf_is_the_panda_under_other_names(robot_files):
    urdf, _ = robot_files
    d = robot.robot_description(urdf)
    assert d.arm_joints == ARM and d.finger_joints == ("left_finger", "right_finger")
    assert (d.base_frame, d.ee_frame, d.name) == ("arm_segment0", "tool_point", "seven_axis_arm")
    assert d.joint_names == (*ARM, "left_finger", "right_finger")
    for name in PANDA_JOINTS + list(LINKS):
        assert f'"{name}"' not in d.text  # nothing of the Panda's names left
    for k, v in robot.arm_limits().items():
        assert np.array_equal(robot.arm_limits(d)[k], v), k


@pytest.mark.parametrize("with_fingers", [False, True])
def test_the_renamed_model_has_the_pandas_masses_inertias_and_kinematics(robot_files, with_fingers):
    """An identity check: every body's inertia and every frame's pose at a few configurations, bit for bit."""
    urdf, _ = robot_files
    d = robot.robot_description(urdf)
    a, b = robot.load_model(with_fingers), robot.load_model(with_fingers, d)
    assert (a.nq, a.nv, a.njoints, a.nframes) == (b.nq, b.nv, b.njoints, b.nframes)
    assert [RENAMED.get(n, n) for n in a.names] == list(b.names)
    for i in range(1, a.njoints):
        ya, yb = a.inertias[i], b.inertias[i]
        assert ya.mass == yb.mass > 0 or ya.mass == yb.mass == 0
        assert np.array_equal(ya.lever, yb.lever) and np.array_equal(ya.inertia, yb.inertia)
    assert sum(y.mass for y in b.inertias) == sum(y.mass for y in a.inertias) == pytest.approx(17.451901)
    da, db = a.createData(), b.createData()
    rng = np.random.default_rng(0)
    configs = [pin.neutral(a), *(pin.randomConfiguration(a) for _ in range(4))]
    configs += [np.clip(rng.normal(size=a.nq), a.lowerPositionLimit, a.upperPositionLimit)]
    for q in configs:
        pin.framesForwardKinematics(a, da, q)
        pin.framesForwardKinematics(b, db, q)
        for f in range(a.nframes):
            assert RENAMED.get(a.frames[f].name, a.frames[f].name) == b.frames[f].name
            assert np.array_equal(da.oMf[f].homogeneous, db.oMf[f].homogeneous), a.frames[f].name
        ee_a, ee_b = a.getFrameId(robot.EE_FRAME), b.getFrameId(d.ee_frame)
        assert np.array_equal(da.oMf[ee_a].translation, db.oMf[ee_b].translation)
        assert np.array_equal(pin.rnea(a, da, q, q * 0.1, q * 0.2), pin.rnea(b, db, q, q * 0.1, q * 0.2))
    if not with_fingers:
        q = np.stack(configs)
        for x, y in zip(robot.BatchKinematics()(q), robot.BatchKinematics(d.ee_frame, d)(q), strict=True):
            assert np.array_equal(x, y)


# ---------------------------------------------------------------------------------------------- the log

def test_the_renamed_log_is_read_by_the_urdfs_names(robot_files):
    urdf, log = robot_files
    d = robot.robot_description(urdf)
    mine = load_trajectory(log, TopicMap(joint_names=d.joint_names), task="push_pull")
    ref = load_trajectory(LOG)
    assert mine.source["joint_names"] == [*ARM, "left_finger", "right_finger"]
    assert ref.source["joint_names"] == PANDA_JOINTS
    for k in ("t_ns", "q", "dq", "tau", "gripper_width", "force", "object_position", "q_true", "dq_true", "phase"):
        assert np.array_equal(getattr(mine, k), getattr(ref, k)), k
    assert mine.metadata == ref.metadata and mine.source["warnings"] == []


def test_replay_with_the_urdf_gives_the_logs_figures(robot_files, tmp_path):
    urdf, log = robot_files
    ref = replay_json(LOG, tmp_path / "panda.json")
    got = replay_json(log, tmp_path / "other.json", "--urdf", urdf, "--task", "push_pull")
    assert set(got["variants"]) == {"wired", "wireless", "fs"}
    assert got["variants"] == ref["variants"]  # load, FS load reduction, every error, per seed
    assert got["fs"] == ref["fs"] and got["channel"] == ref["channel"]
    fs = got["variants"]["fs"]
    assert 5 < fs["load_reduction_pct"] < 100 and fs["mean_angle_error"] > 0
    assert fs["load_reduction_pct"] == ref["variants"]["fs"]["load_reduction_pct"]
    assert fs["angle_error_increase_pct"] == ref["variants"]["fs"]["angle_error_increase_pct"]
    for k in ("n_slots", "message_bytes", "joints_only", "error_reference"):
        assert got[k] == ref[k], k
    assert got["trajectory"]["joint_names"] == [*ARM, "left_finger", "right_finger"]
    assert got["trajectory"]["warnings"] == []  # its /robot_description is the robot replayed
    # the description is recorded (path and content), the Panda's settings have no such keys
    assert (got["config"]["urdf"], got["config"]["urdf_sha256"]) == (str(urdf), robot.robot_description(urdf).sha256)
    assert "urdf" not in ref["config"] and "urdf_sha256" not in ref["config"]
    assert {k: v for k, v in got["config"].items() if not k.startswith("urdf")} == ref["config"]


def test_the_twin_and_fs_use_the_urdfs_model(robot_files, tmp_path):
    """The same log and names, the tool point 10 cm farther out in the URDF: FS sees other tool velocities and the
    twin another tool, so the figures are not the Panda's."""
    urdf, log = robot_files
    longer = _urdf(tmp_path, "longer_tool.urdf", renamed_urdf_text().replace('xyz="0 0 0.1034"', 'xyz="0 0 0.2034"'))
    assert longer.read_text() != urdf.read_text()
    ref = replay_json(log, tmp_path / "other.json", "--urdf", urdf, "--task", "push_pull")
    got = replay_json(log, tmp_path / "longer.json", "--urdf", longer, "--task", "push_pull")
    assert got["config"]["urdf_sha256"] != ref["config"]["urdf_sha256"]
    assert got["variants"]["wired"]["cumulative_load_bytes"] == ref["variants"]["wired"]["cumulative_load_bytes"]
    assert got["variants"]["fs"] != ref["variants"]["fs"]


def test_without_the_urdf_the_renamed_log_is_refused(robot_files, tmp_path):
    _, log = robot_files
    out = tmp_path / "x.json"
    msg = one_line_error(run("replay", log, "--task", "push_pull", "--out", out))
    assert msg.startswith("error: the log's joints do not match the 7-joint Panda model (no joint1)")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- bad inputs

def _urdf(tmp_path: Path, name: str, text: str | bytes) -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def _bad_urdfs(tmp_path: Path) -> list[tuple[Path, str]]:
    """(a URDF, the one line refusing it)."""
    text = renamed_urdf_text()
    six = text.replace('name="arm_flange_roll" type="revolute"', 'name="arm_flange_roll" type="fixed"')
    one_finger = text.replace('name="right_finger" type="prismatic"', 'name="right_finger" type="fixed"')
    assert text not in (six, one_finger)
    cases = [
        (tmp_path / "missing.urdf", "no such file"),
        (tmp_path, "not a regular file"),
        (_urdf(tmp_path, "text.urdf", "a robot, I promise"), "is not a URDF (not XML: syntax error: line 1, column 0)"),
        (_urdf(tmp_path, "latin1.urdf", b"<robot name='\xe9'/>"), "is not a URDF (not UTF-8 text)"),
        (_urdf(tmp_path, "sdf.urdf", "<sdf version='1.7'><model name='arm'/></sdf>"),
         "is not a URDF (its root element is <sdf>, not <robot>)"),
        (_urdf(tmp_path, "six.urdf", six),
         f"has 6 revolute joints ({', '.join(ARM[:6])}); the twin's arm needs exactly 7"),
        (_urdf(tmp_path, "none.urdf", "<robot name='empty'><link name='base'/></robot>"),
         "has 0 revolute joints; the twin's arm needs exactly 7"),
        (_urdf(tmp_path, "one_finger.urdf", one_finger),
         "has 1 prismatic joints; the twin needs exactly 2 (the gripper's fingers)"),
    ]
    return [(p, f"error: --urdf {p}{'' if why.startswith(('is ', 'has ')) else ':'} {why}") for p, why in cases]


def test_a_bad_urdf_is_refused_in_one_line_before_any_work(robot_files, tmp_path):
    _, log = robot_files
    out = tmp_path / "out.json"
    for urdf, expect in _bad_urdfs(tmp_path):
        assert one_line_error(run("replay", log, "--task", "push_pull", "--urdf", urdf, "--out", out)) == expect
        assert not out.exists()
        with pytest.raises(RobotDescriptionError):
            robot.robot_description(urdf)


def test_a_urdf_whose_joints_the_log_lacks_names_the_first_and_the_logs_joints(robot_files, tmp_path):
    urdf, log = robot_files
    out = tmp_path / "out.json"
    msg = one_line_error(run("replay", LOG, "--urdf", urdf, "--out", out))
    assert msg == f"error: joint arm_shoulder_yaw of the --urdf robot is not among the log's joints: " \
                  f"{', '.join(PANDA_JOINTS)}"
    assert not out.exists()
    # a log with all but one of them (the elbow still the Panda's): that one is named
    half = tmp_path / "half.urdf"
    half.write_text(renamed_urdf_text().replace('"arm_elbow"', '"elbow"'))
    msg = one_line_error(run("replay", log, "--task", "push_pull", "--urdf", half, "--out", out))
    assert msg == f"error: joint elbow of the --urdf robot is not among the log's joints: " \
                  f"{', '.join([*ARM, 'left_finger', 'right_finger'])}"
    assert not out.exists()
    # --mcap-out draws the Panda: not with another robot
    mcap_out = tmp_path / "replay.mcap"
    msg = one_line_error(run("replay", log, "--task", "push_pull", "--urdf", urdf, "--mcap-out", mcap_out))
    assert msg.startswith("error: --mcap-out draws the Panda's twins") and not mcap_out.exists()


# ---------------------------------------------------------------------------------------------- evaluate

def test_evaluate_with_the_urdf_gives_the_logs_figures(robot_files, tmp_path):
    """``evaluate --urdf`` of a sweep's policies on the renamed log: the FS and FS&PPDQN figures of the log."""
    urdf, log = robot_files
    run_dir = tiny_sweep(tmp_path)
    stores = {}
    for name, path, extra in (("log", LOG, []), ("other", log, ["--urdf", urdf])):
        r = run("evaluate", run_dir, path, "--eval-seeds", 2, "--max-slots", 600, "--out", tmp_path / name,
                "--report-dir", tmp_path / f"rep_{name}", *extra)
        assert r.exit_code == 0, r.output
        stores[name] = json.loads((tmp_path / name / "results.json").read_text())
    got = {k: s["tasks"]["push_pull"]["variants"] for k, s in stores.items()}
    assert set(got["log"]) == set(got["other"]) >= {"wired", "wireless", "fs", "fs_ppdqn_sc"}

    def figures(summary: dict) -> dict:  # but the episode's file name
        return {**summary, "per_seed": [{k: x for k, x in r.items() if k != "episode"} for r in summary["per_seed"]]}

    for v in ("fs", "fs_ppdqn_sc"):
        assert figures(got["other"][v]) == figures(got["log"][v]), v
        assert [rec["episode"] for rec in got["other"][v]["per_seed"]] == [log.name, log.name]
    assert got["other"]["fs_ppdqn_sc"]["load_reduction_pct"] > 0
    assert stores["other"]["config"]["replay"]["urdf"] == str(urdf)
    assert "urdf" not in stores["log"]["config"]["replay"]
    # a bad URDF: one line, before any work (no output directory)
    out = tmp_path / "bad"
    msg = one_line_error(run("evaluate", run_dir, log, "--urdf", tmp_path / "missing.urdf", "--out", out))
    assert msg == f"error: --urdf {tmp_path / 'missing.urdf'}: no such file" and not out.exists()
    msg = one_line_error(run("evaluate", run_dir, LOG, "--urdf", urdf, "--out", out))
    assert msg.startswith("error: joint arm_shoulder_yaw of the --urdf robot is not among the log's joints: ")


@pytest.mark.parametrize(("verb", "toml"), [(["sweep", "--out", "RUN"], '[replay]\nurdf = "arm.urdf"\n'),
                                            (["train", "--task", "push_pull", "--out", "RUN"],
                                             '[replay]\nurdf = "arm.urdf"\n'),
                                            (["serve", str(LOG)], 'urdf = "arm.urdf"\n')])
def test_a_urdf_in_the_config_of_a_verb_without_urdf_is_a_usage_error(tmp_path, verb, toml):
    """sweep, train and serve read logs as the Panda's: a robot description given to them through --config is
    refused in one line (exit 2) naming the verbs that take it, before anything is written."""
    from tests.test_cli import one_line_error as usage_line  # noqa: PLC0415

    cfg = tmp_path / "cfg.toml"
    cfg.write_text(toml)
    args = [str(tmp_path / "run") if a == "RUN" else a for a in verb]
    line = usage_line(run(*args, "--config", cfg), code=2)
    assert line.endswith(f"{verb[0]} replays the Panda's logs only: urdf (arm.urdf) is taken by replay --urdf and "
                         "evaluate --urdf; remove it from the config")
    assert not (tmp_path / "run").exists()
