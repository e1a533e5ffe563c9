"""A robot's own bag, end to end: the bundled push-and-pull log rewritten as a ROS 2 and a ROS 1 bag under
another robot's topic names (the gripper width of the ROS 1 bag a JointState of the two fingers, as a Franka
gripper publishes it), inspected, and replayed through FS with ``--task`` and ``--remap``: the same figures,
value for value, as the log itself; bad remaps and tasks refused before any work, in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Rosbag1Writer
from rosbags.rosbag2 import Writer as Rosbag2Writer
from rosbags.typesys import Stores, get_typestore

from gsc_replay.cli import main
from gsc_replay.logs import topics as T
from gsc_replay.logs.inspect import phase_segments
from gsc_replay.logs.trajectory import TopicMap, load_trajectory

LOG = Path(__file__).resolve().parents[1] / "datasets/default/push_pull_seed0.mcap"
BAG_SLOTS = 1600
"""Slots of the log the bags hold; the replays use the first N."""
N = 1500
SEEDS = "0-1"
RENAMED = {
    T.TOPIC_JOINT_STATES: "/franka_state_controller/joint_states",
    T.TOPIC_GRIPPER_WIDTH: "/gripper_node/width",
    T.TOPIC_GRIPPER_CLOSED: "/gripper_node/closed",
    T.TOPIC_CONTACT_FORCE: "/ft_sensor/wrench",
    T.TOPIC_OBJECT_POSE: "/mocap/handle",
    T.TOPIC_PHASE: "/annotation/phase",
    T.TOPIC_TRUTH_JOINT_STATES: "/sim/true_joint_states",
}
"""The bags' names of the log's topics."""
JOINTS = RENAMED[T.TOPIC_JOINT_STATES]
FINGERS_TOPIC = "/franka_gripper/joint_states"
"""The ROS 1 bag's gripper width: a JointState of panda_finger_joint1/2, each half the width."""
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]
KEPT = (*RENAMED, T.TOPIC_ROBOT_DESCRIPTION)
"""The log's topics the bags carry (the renamed ones and the URDF under its own name)."""


def _log_messages(n_slots: int | None = BAG_SLOTS) -> tuple[dict[str, str], list[tuple[str, int, bytes]]]:
    """The log's kept topics (topic -> type) and their messages (CDR) of the first ``n_slots`` slots (None:
    every one)."""
    t_stop = None if n_slots is None else int(load_trajectory(LOG).t_ns[n_slots - 1]) + 1
    with AnyReader([LOG]) as r:
        types = {c.topic: c.msgtype for c in r.connections if c.topic in KEPT}
        conns = [c for c in r.connections if c.topic in KEPT]
        msgs = [(c.topic, int(t), bytes(raw)) for c, t, raw in r.messages(connections=conns, stop=t_stop)]
    return types, msgs


def _fingers_message(ts, width_cdr: bytes, stamp_ns: int, ros1: bool):
    """A JointState of the two fingers, each at half the Float64 width ``width_cdr`` (exact: w / 2 + w / 2 = w)."""
    w = float(get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(width_cdr, T.FLOAT64).data)
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = ts.types["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=stamp, frame_id="")
    return ts.types[T.JOINT_STATE](header=header, name=FINGERS, position=np.array([w / 2, w / 2]),
                                   velocity=np.zeros(2), effort=np.zeros(2))


def write_robot_bag(path: Path, ros1: bool) -> Path:
    """The log's first BAG_SLOTS slots as a ROS 1 ``.bag`` or a ROS 2 bag directory under :data:`RENAMED`; in
    the ROS 1 bag the width is :data:`FINGERS_TOPIC` instead of a Float64."""
    types, msgs = _log_messages()
    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC) if ros1 else ts2
    out_types = {RENAMED.get(t, t): mt for t, mt in types.items()}
    if ros1:
        del out_types[RENAMED[T.TOPIC_GRIPPER_WIDTH]]
        out_types[FINGERS_TOPIC] = T.JOINT_STATE
    writer = Rosbag1Writer(path) if ros1 else Rosbag2Writer(path, version=8)
    with writer as w:
        conns = {topic: w.add_connection(topic, mt, typestore=ts) for topic, mt in out_types.items()}
        for topic, t, raw in msgs:
            if ros1 and topic == T.TOPIC_GRIPPER_WIDTH:
                w.write(conns[FINGERS_TOPIC], t, ts.serialize_ros1(_fingers_message(ts, raw, t, True), T.JOINT_STATE))
            elif ros1:
                w.write(conns[RENAMED.get(topic, topic)], t, ts2.cdr_to_ros1(raw, types[topic]))
            else:
                w.write(conns[RENAMED.get(topic, topic)], t, raw)
    return path


def remaps(ros1: bool) -> list[str]:
    """``--remap`` options of a bag's every renamed input."""
    where = {**RENAMED, **({T.TOPIC_GRIPPER_WIDTH: FINGERS_TOPIC} if ros1 else {})}
    return [x for ours, theirs in where.items() for x in ("--remap", f"{ours}={theirs}")]


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def replay_json(log: Path, out: Path, *extra: object) -> dict:
    r = run("replay", log, "--seeds", SEEDS, "--max-slots", N, "--threads", "1", "--out", out, *extra)
    assert r.exit_code == 0, r.output
    return json.loads(out.read_text())


def one_line_error(r: Result) -> str:
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


@pytest.fixture(scope="module", params=["ros1", "ros2"])
def bag(request, tmp_path_factory) -> tuple[Path, bool]:
    ros1 = request.param == "ros1"
    d = tmp_path_factory.mktemp(f"own_{request.param}")
    return write_robot_bag(d / ("robot.bag" if ros1 else "robot_bag"), ros1), ros1


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The log itself, replayed under its own names and task."""
    return replay_json(LOG, tmp_path_factory.mktemp("ref") / "log.json")


def _without_object(summary: dict) -> dict:
    """A variant's figures but the object error (a bag carries no object model for the twin)."""
    out = {k: v for k, v in summary.items() if "object" not in k}
    if "per_seed" in out:
        out["per_seed"] = [{k: v for k, v in rec.items() if "object" not in k} for rec in out["per_seed"]]
    return out


def test_bag_replays_through_fs_as_the_log_does(bag, reference, tmp_path):
    path, ros1 = bag
    got = replay_json(path, tmp_path / "bag.json", "--task", "push_pull", *remaps(ros1))
    assert set(got["variants"]) == set(reference["variants"]) == {"wired", "wireless", "fs"}
    assert got["fs"] == reference["fs"]  # thresholds, anomalies, FS's phase accuracy against the labels
    assert got["fs"]["phase_accuracy"]["accuracy"] > 0.5
    for v in ("wired", "wireless", "fs"):
        assert _without_object(got["variants"][v]) == _without_object(reference["variants"][v]), v
    assert "mean_object_error_m" in reference["variants"]["fs"]  # the log's object model: not a bag's
    assert "mean_object_error_m" not in got["variants"]["fs"]
    fs, wired = got["variants"]["fs"], got["variants"]["wired"]
    assert wired["cumulative_load_bytes"] == 44 * N and 0 < fs["cumulative_load_bytes"] < 0.95 * 44 * N
    assert fs["mean_angle_error"] > wired["mean_angle_error"] > 0
    for k in ("n_slots", "message_bytes", "channel", "joints_only", "error_reference"):
        assert got[k] == reference[k], k
    assert (got["n_slots"], got["message_bytes"], got["joints_only"], got["error_reference"]) == (N, 44, False,
                                                                                                   "truth")
    tr = got["trajectory"]
    assert tr["remapped"] == dict(x.split("=") for x in remaps(ros1)[1::2])
    assert (tr["task"], tr["task_from"], tr["joint_topic"]) == ("push_pull", "given", RENAMED[T.TOPIC_JOINT_STATES])
    assert (reference["trajectory"]["task"], reference["trajectory"]["task_from"]) == ("push_pull",
                                                                                        "the log's metadata")


def test_bag_trajectory_equals_the_logs(bag):
    """Every signal FS and the twin read, slot for slot: the remap reads the same numbers from other names."""
    path, ros1 = bag
    spec = remaps(ros1)[1::2]
    traj = load_trajectory(path, TopicMap.from_remaps(spec), task="push_pull")
    log = load_trajectory(LOG).head(traj.n_slots)
    assert traj.n_slots >= N
    np.testing.assert_array_equal(traj.t_ns, log.t_ns)
    for name in ("q", "dq", "tau", "gripper_width", "gripper_closed", "force", "object_position", "q_true",
                 "dq_true"):
        np.testing.assert_array_equal(getattr(traj, name), getattr(log, name), err_msg=name)
    assert traj.phase_labels().tolist() == log.phase_labels().tolist()
    assert traj.task == "push_pull" and traj.missing_for_fs() == []


def test_bag_replay_text_names_the_remaps_and_the_task(bag):
    path, ros1 = bag
    r = run("replay", path, "--seeds", "0", "--max-slots", 200, "--threads", "1", "--task", "push_pull",
            *remaps(ros1))
    assert r.exit_code == 0, r.output
    width = FINGERS_TOPIC if ros1 else RENAMED[T.TOPIC_GRIPPER_WIDTH]
    assert f"  topics read: /joint_states from {RENAMED[T.TOPIC_JOINT_STATES]}, /gripper/width from {width}, " in (
        r.stdout)
    assert "  task push_pull (given; the log does not name it)" in r.stdout.splitlines()
    assert "FS: v_th" in r.stdout


def test_inspect_reads_the_bags_as_it_reads_an_mcap(bag):
    path, ros1 = bag
    joints = RENAMED[T.TOPIC_JOINT_STATES]
    r = run("inspect", path, "--json", "--joint-topic", joints)
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    types, msgs = _log_messages()
    expect = {RENAMED.get(t, t): sum(1 for topic, _, _ in msgs if topic == t) for t in types}
    if ros1:
        expect[FINGERS_TOPIC] = expect.pop(RENAMED[T.TOPIC_GRIPPER_WIDTH])
    assert {k: v["count"] for k, v in s["topics"].items()} == expect
    assert s["complete"] and s["messages"] == len(msgs)
    times = [t for topic, t, _ in msgs if topic == T.TOPIC_GRIPPER_CLOSED]
    closed = s["topics"][RENAMED[T.TOPIC_GRIPPER_CLOSED]]
    assert (closed["first_ns"], closed["last_ns"], closed["median_step_ms"], closed["gaps"]) == (
        times[0], times[-1], 1.0, 0)
    assert closed["rate_hz"] == pytest.approx(1000.0)
    js = s["topics"][joints]
    assert js["gaps"] > 0 and js["count"] < BAG_SLOTS  # the log's missing joint-state samples, counted
    assert s["joint_topic"] == joints
    assert s["joint_names"] == [*(f"panda_joint{i}" for i in range(1, 8)), *FINGERS]
    assert s["duration_s"] == pytest.approx((max(t for _, t, _ in msgs) - min(t for _, t, _ in msgs)) / 1e9)
    text = run("inspect", path, "--joint-topic", joints)
    assert text.exit_code == 0, text.output
    assert f"joints ({joints}): panda_joint1" in text.stdout


def test_inspect_shows_a_bags_phases_under_the_toolkits_name(tmp_path):
    """Under the toolkit's name, a bag's /task/phase is split into phases as an MCAP's (the whole log)."""
    types, msgs = _log_messages(None)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Rosbag2Writer(tmp_path / "bag", version=8) as w:
        conns = {t: w.add_connection(t, types[t], typestore=ts) for t in (T.TOPIC_JOINT_STATES, T.TOPIC_PHASE)}
        for topic, t, raw in msgs:
            if topic in conns:
                w.write(conns[topic], t, raw)
    r = run("inspect", tmp_path / "bag", "--json")
    assert r.exit_code == 0, r.output
    phase = [(t, raw) for topic, t, raw in msgs if topic == T.TOPIC_PHASE]
    labels = [str(ts.deserialize_cdr(raw, T.STRING).data) for _, raw in phase]
    assert json.loads(r.stdout)["phases"] == phase_segments(np.array([t for t, _ in phase]), labels)
    assert [p["phase"] for p in json.loads(r.stdout)["phases"]] == [
        "reach", "grasp", "pull", "push", "pre_release", "release", "pause"]


# --- bad input: one line, exit 1, before any work -------------------------------------------------------------


@pytest.fixture(scope="module")
def ros2_bag(tmp_path_factory) -> Path:
    return write_robot_bag(tmp_path_factory.mktemp("bad") / "robot_bag", ros1=False)


def test_a_remap_to_a_topic_the_bag_lacks_names_its_topics(ros2_bag, tmp_path):
    out = tmp_path / "r.json"
    msg = one_line_error(run("replay", ros2_bag, "--task", "push_pull", "--remap", f"/joint_states={JOINTS}",
                             "--remap", "/gripper/contact_force=/franka_state_controller/F_ext", "--out", out))
    have = ", ".join(sorted({*RENAMED.values(), T.TOPIC_ROBOT_DESCRIPTION}))
    assert msg == ("error: robot_bag has no topic /franka_state_controller/F_ext (remapped from "
                   f"/gripper/contact_force); its topics: {have}")
    assert not out.exists()


def test_a_remapped_topic_of_another_type_names_the_type_expected(ros2_bag):
    closed = RENAMED[T.TOPIC_GRIPPER_CLOSED]
    msg = one_line_error(run("replay", ros2_bag, "--task", "push_pull", "--remap", f"/gripper/width={closed}"))
    assert msg == (f"error: topic {closed} (remapped from /gripper/width) is std_msgs/msg/Bool, not "
                   "std_msgs/msg/Float64 or sensor_msgs/msg/JointState")
    msg = one_line_error(run("replay", ros2_bag, "--remap", f"/gripper/contact_force={RENAMED[T.TOPIC_PHASE]}"))
    assert msg == (f"error: topic {RENAMED[T.TOPIC_PHASE]} (remapped from /gripper/contact_force) is "
                   "std_msgs/msg/String, not geometry_msgs/msg/WrenchStamped")
    msg = one_line_error(run("replay", ros2_bag, "--remap", f"/joint_states={RENAMED[T.TOPIC_CONTACT_FORCE]}"))
    assert msg == (f"error: topic {RENAMED[T.TOPIC_CONTACT_FORCE]} (remapped from /joint_states) is "
                   "geometry_msgs/msg/WrenchStamped, not sensor_msgs/msg/JointState")


def test_an_unknown_or_contradicting_task_is_refused(ros2_bag, tmp_path):
    out = tmp_path / "r.json"
    msg = one_line_error(run("replay", ros2_bag, "--task", "pick_and_place", *remaps(False), "--out", out))
    assert msg == "error: unknown task 'pick_and_place'; tasks: pick_place, pick_toss, push_pull"
    assert not out.exists()
    msg = one_line_error(run("replay", LOG, "--task", "pick_place", "--seeds", "0"))
    assert msg == "error: push_pull_seed0.mcap records task push_pull; --task pick_place names another"


def test_a_bag_with_fs_inputs_but_no_task_asks_for_it(ros2_bag):
    msg = one_line_error(run("replay", ros2_bag, *remaps(False), "--seeds", "0"))
    assert msg == ("error: FS needs the task, which robot_bag does not name: give --task (pick_place, pick_toss, "
                   "push_pull), or run --variant wired,wireless")


@pytest.mark.parametrize(("spec", "expect"), [
    ("/gripper/width", "--remap '/gripper/width' is not TOPIC=LOG_TOPIC (e.g. "
                       "/gripper/width=/franka_gripper/joint_states)"),
    ("=/x", "--remap '=/x' is not TOPIC=LOG_TOPIC"),
    ("/gripper/force=/ft", "--remap /gripper/force=/ft: /gripper/force is not a topic gsc-replay reads; remap one "
                           "of /joint_states, /gripper/width, /gripper/closed, /gripper/contact_force, /object/pose, "
                           "/task/phase, /ground_truth/joint_states"),
])
def test_a_malformed_remap_is_refused(ros2_bag, spec, expect):
    assert one_line_error(run("replay", ros2_bag, "--remap", spec)).startswith(f"error: {expect}")


def test_two_joint_topics_and_a_width_without_fingers(ros2_bag, tmp_path):
    msg = one_line_error(run("replay", ros2_bag, "--joint-topic", "/a", "--remap", "/joint_states=/b"))
    assert msg == "error: --joint-topic /a and --remap /joint_states=/b name two joint topics; give one"
    msg = one_line_error(run("replay", ros2_bag, "--remap", "/gripper/width=/x", "--remap", "/gripper/width=/y"))
    assert msg == "error: --remap names /gripper/width twice (/x, /y)"
    from tests.fixtures.robot_logs import smooth_motion, write_rosbag2  # noqa: PLC0415

    n = 300
    arm = write_rosbag2(tmp_path / "arm", (1_700_000_000 * 10**9 + np.arange(n) * 10**6).astype(np.int64),
                        [f"panda_joint{i}" for i in range(1, 8)], smooth_motion(np.arange(n) * 1e-3))
    msg = one_line_error(run("replay", arm, "--remap", "/gripper/width=/joint_states", "--variant", "wired"))
    assert msg == ("error: a JointState topic read as /gripper/width needs one finger_joint1 and one finger_joint2 "
                   "(the width is their sum); its joints: " + ", ".join(f"panda_joint{i}" for i in range(1, 8)))


def tiny_sweep(tmp_path: Path) -> Path:
    """A sweep of push-and-pull's strict constraint, as small as one runs (one episode, 300 slots): its run
    directory, for ``evaluate``."""
    from tests.conftest import BUNDLED_DATASET  # noqa: PLC0415

    run_dir = tmp_path / "run"
    r = run("sweep", "--dataset", BUNDLED_DATASET, "--tasks", "push_pull", "--constraints", "strict", "--episodes", 1,
            "--parallel", 1, "--train-seeds", 1, "--eval-seeds", 1, "--max-slots", 300, "--baselines", "none",
            "--jobs", 1, "--out", run_dir, "--report-dir", tmp_path / "rep")
    assert r.exit_code == 0, r.output
    return run_dir


def test_evaluate_runs_a_sweeps_policies_on_a_renamed_bag(ros2_bag, tmp_path):
    """``evaluate --task --remap`` on the renamed ROS 2 bag gives the FS and FS&PPDQN figures the original log
    gives (the same runs: channel seeds, slots, policies), object error aside."""
    run_dir = tiny_sweep(tmp_path)
    got = {}
    for name, log, extra in (("log", LOG, []), ("bag", ros2_bag, ["--task", "push_pull", *remaps(False)])):
        r = run("evaluate", run_dir, log, "--eval-seeds", 2, "--max-slots", N, "--out", tmp_path / name, *extra)
        assert r.exit_code == 0, r.output
        got[name] = json.loads((tmp_path / name / "results.json").read_text())["tasks"]["push_pull"]["variants"]
    for v in ("fs", "fs_ppdqn_sc"):
        a, b = (_without_object(got[k][v]) for k in ("log", "bag"))
        assert a["load_reduction_pct"] == b["load_reduction_pct"]
        assert [x["velocity_error_increase_pct"] for x in a["per_seed"]] == \
            [x["velocity_error_increase_pct"] for x in b["per_seed"]]
