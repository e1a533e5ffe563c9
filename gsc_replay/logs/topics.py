"""Topic names, message types and the episode format version, declared once.

Every message is a standard ROS 2 type, so rosbags, the mcap readers,
Foxglove and ``ros2 bag play`` read a log without any custom package.
"""

from __future__ import annotations

FORMAT_VERSION = 1
"""Version of the episode layout below; readers refuse other versions clearly."""
METADATA_NAME = "gsc_replay.episode"
"""Name of the MCAP metadata record that describes an episode."""

TOPIC_JOINT_STATES = "/joint_states"
TOPIC_TRUTH_JOINT_STATES = "/ground_truth/joint_states"
TOPIC_CONTACT_FORCE = "/gripper/contact_force"
TOPIC_OBJECT_WRENCH = "/object/wrench"
TOPIC_GRIPPER_CLOSED = "/gripper/closed"
TOPIC_GRIPPER_WIDTH = "/gripper/width"
TOPIC_OBJECT_POSE = "/object/pose"
TOPIC_PHASE = "/task/phase"
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_ROBOT_DESCRIPTION = "/robot_description"

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
BOOL = "std_msgs/msg/Bool"
FLOAT64 = "std_msgs/msg/Float64"
STRING = "std_msgs/msg/String"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
UINT8 = "std_msgs/msg/UInt8"
UINT32 = "std_msgs/msg/UInt32"

TOPIC_TYPES: dict[str, str] = {
    TOPIC_JOINT_STATES: JOINT_STATE,
    TOPIC_TRUTH_JOINT_STATES: JOINT_STATE,
    TOPIC_CONTACT_FORCE: WRENCH_STAMPED,
    TOPIC_OBJECT_WRENCH: WRENCH_STAMPED,
    TOPIC_GRIPPER_CLOSED: BOOL,
    TOPIC_GRIPPER_WIDTH: FLOAT64,
    TOPIC_OBJECT_POSE: POSE_STAMPED,
    TOPIC_PHASE: STRING,
    TOPIC_TF: TF_MESSAGE,
    TOPIC_TF_STATIC: TF_MESSAGE,
    TOPIC_ROBOT_DESCRIPTION: STRING,
}
"""Every topic an episode holds, with its ROS 2 type (:data:`OPTIONAL_TOPICS` only when the episode has them)."""

OPTIONAL_TOPICS = frozenset({TOPIC_TRUTH_JOINT_STATES})
"""Topics a valid episode may lack: the ground truth (a log made from a real arm's readings has none)."""

TOPIC_DOCS: dict[str, str] = {
    TOPIC_JOINT_STATES: "7 arm + 2 finger joints: position (rad, m), velocity, effort (applied torque N m / force N); "
    "every slot",
    TOPIC_TRUTH_JOINT_STATES: "the simulator's true state of the same 9 joints (no sensor model: no noise, no "
    "quantisation, no missing samples), the reference every twin error is measured against; every slot. Only "
    "simulated logs have it; a real robot's log lacks it",
    TOPIC_CONTACT_FORCE: "3-axis contact force f_t on the left finger pad, in panda_hand, after the force-sensor model "
    "(N); every slot",
    TOPIC_OBJECT_WRENCH: "net force and torque the object exerts on both fingers, in panda_hand, noise-free ground "
    "truth; every slot",
    TOPIC_GRIPPER_CLOSED: "commanded binary gripper state delta^g_t (true = closed); every slot",
    TOPIC_GRIPPER_WIDTH: "gripper width r_t = sum of both finger positions (m); every slot",
    TOPIC_OBJECT_POSE: "pose of the task object (cube, or drawer handle) in world; every slot",
    TOPIC_PHASE: "ground-truth phase label of the scripted controller; every slot",
    TOPIC_TF: "arm link transforms (URDF parent -> child) and world -> object, every 10 slots (100 Hz)",
    TOPIC_TF_STATIC: "fixed transforms, once at the start (transient local)",
    TOPIC_ROBOT_DESCRIPTION: "the Panda URDF, once at the start (transient local)",
}

TF_PERIOD_SLOTS = 10
"""/tf is published every 10 slots: enough for a 3D view, a tenth of the bytes."""

WORLD_FRAME = "world"


def qos_profile_yaml(transient_local: bool) -> str:
    """The ``offered_qos_profiles`` string rosbag2 writes for a reliable keep-last publisher.

    Args:
        transient_local: durability TRANSIENT_LOCAL (latched topics such as
            /tf_static and /robot_description) instead of VOLATILE.
    """
    durability = 1 if transient_local else 2
    return (
        "- history: 3\n"
        "  depth: 0\n"
        "  reliability: 1\n"
        f"  durability: {durability}\n"
        "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  liveliness: 1\n"
        "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  avoid_ros_namespace_conventions: false"
    )


LATCHED_TOPICS = frozenset({TOPIC_TF_STATIC, TOPIC_ROBOT_DESCRIPTION})


# --- replay files (``gsc-replay replay --mcap-out``, ``gsc-replay serve``): one digital twin per variant ---------

REPLAY_METADATA_NAME = "gsc_replay.replay"
"""Name of the MCAP metadata record that describes a replay file (variants, seed, config, topics)."""
TWIN_NAMESPACE = "/twin"
"""Every topic of a variant's twin is ``/twin/<variant>/<suffix>``; its frames are ``<variant>/<URDF link>``."""

TWIN_JOINT_STATES = "joint_states"
TWIN_GRIPPER_CLOSED = "gripper/closed"
TWIN_OBJECT_POSE = "object/pose"
TWIN_SENT_BYTES = "sent/bytes"
TWIN_SENT_FEATURES = "sent/features"
TWIN_DELIVERED = "delivered"
TWIN_ERROR_ANGLE = "error/angle"
TWIN_ERROR_VELOCITY = "error/velocity"
TWIN_ERROR_OBJECT = "error/object_m"
TWIN_FS_PHASE = "phase"

TWIN_TOPIC_TYPES: dict[str, str] = {
    TWIN_JOINT_STATES: JOINT_STATE,
    TWIN_GRIPPER_CLOSED: BOOL,
    TWIN_OBJECT_POSE: POSE_STAMPED,
    TWIN_SENT_BYTES: UINT32,
    TWIN_SENT_FEATURES: UINT8,
    TWIN_DELIVERED: BOOL,
    TWIN_ERROR_ANGLE: FLOAT64,
    TWIN_ERROR_VELOCITY: FLOAT64,
    TWIN_ERROR_OBJECT: FLOAT64,
    TWIN_FS_PHASE: STRING,
}
"""A twin's topics (suffixes under ``/twin/<variant>/``) with their ROS 2 types; every slot."""

TWIN_TOPIC_DOCS: dict[str, str] = {
    TWIN_JOINT_STATES: "the twin's 7 arm joints (position rad, velocity rad/s; no effort) and its 2 finger joints "
    "as drawn (the log's fingers while the twin's gripper belief matches the command, else fully open / closed)",
    TWIN_GRIPPER_CLOSED: "the gripper state the twin believes (the last one delivered)",
    TWIN_OBJECT_POSE: "the twin's object position in world (orientation: the object's first logged one); only with "
    "an object model",
    TWIN_SENT_BYTES: "bytes sent in the slot, L_t (0: nothing sent)",
    TWIN_SENT_FEATURES: "features sent, bit mask: 1 joint angles, 2 gripper state, 4 contact force",
    TWIN_DELIVERED: "the slot's packet reached the twin",
    TWIN_ERROR_ANGLE: "normalised mean absolute joint-angle error against the log after the slot (paper Eq. error)",
    TWIN_ERROR_VELOCITY: "the same for joint velocities",
    TWIN_ERROR_OBJECT: "distance of the twin's object from the logged one (m); only with an object model",
    TWIN_FS_PHASE: "FS's phase (Alg. 1-3); only on variants that run FS",
}


def twin_topic(variant: str, suffix: str) -> str:
    """``/twin/<variant>/<suffix>``."""
    return f"{TWIN_NAMESPACE}/{variant}/{suffix}"


def twin_frame(variant: str, link: str) -> str:
    """The TF frame of a twin's link: ``<variant>/<link>`` (a Foxglove URDF layer with frame prefix
    ``<variant>/`` draws the one ``/robot_description`` on these frames)."""
    return f"{variant}/{link}"
