"""Feature Selection (FS), the paper's Algorithms 1-3 (Sec. IV-A, Table "Message Output").

In every slot the sender identifies the task phase from what the robot itself
measures and keeps only the features that phase needs. Joint angles Q cost
28 B, the gripper state delta^g 4 B and the contact force f 12 B (Sec. III);
the full message is 44 B.

Inputs per slot: the end-effector velocity v_ee = J(q) q_dot (Eq. ee, computed
with Pinocchio on the shared Panda model), the contact-force norm ||f|| and its
change per slot ||f||', the gripper width's rate r', the commanded gripper
state delta^g, and the twin's last acknowledged gripper state delta_hat^g
(known to the sender by ACK; the semantics-aware rule sends delta^g only
while the two differ).

Choices where the paper is silent or loose (each a setting of :class:`FSConfig`):

- ``v_th``: derived from the end-effector positional precision the twin must
  keep, ``ee_precision_m`` (0.1 mm, the Franka's repeatability), over the
  horizon ``precision_horizon_s`` (0.1 s) in which a residual motion below the
  threshold must not exceed it: v_th = 0.1 mm / 0.1 s = 1 mm/s. A static
  arm in our logs moves at < 3e-5 m/s; a moving one at up to 1.8 m/s.
- ``rho1`` and ``rho2`` come from the log's force-sensor metadata when it has
  them (our recorder writes rho1 = 0.05 N and rho2 = 2 x the reading's largest
  noise = 0.156 N per slot), else from these defaults. ||f||' is the backward
  difference per 1 ms slot, compared with rho2 in newtons per slot.
- "r' > 0" is r' > ``dwidth_eps_m_s`` (1 mm/s), since finger joints jitter
  at about 0.6 mm/s while the gripper holds still.
- Alg. 3's "v^z < v_th" (the arm moves horizontally) is read as |v^z| < v_th.
- The algorithms' "Raise error" branches are counted as anomalies and the slot
  falls back to the full 44-byte message (``on_anomaly = "full"``).
- Alg. 2 tests *reach* (||f|| <= rho1) before *toss* (||f|| > rho1 or
  delta^g != delta_hat^g), so as written a mismatch with no contact is never
  sent while moving. The text says the toss "transmission should also be
  triggered if the physical robot has a different gripper state from the
  digital robot": when the fingers let go within one slot of the open command
  (as in our recordings), the literal order never sends the release and the
  twin keeps the cube forever. ``toss_mismatch_first = True`` (default) tests
  the toss condition first, as the text intends; False keeps the literal order.

This module is pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from gsc_replay import robot
from gsc_replay.errors import ConfigError

BYTES_Q = 28
BYTES_GRIPPER = 4
BYTES_FORCE = 12
BYTES_FULL = BYTES_Q + BYTES_GRIPPER + BYTES_FORCE
"""The traditional framework's message m_t: 44 bytes (Sec. III)."""

FEAT_Q, FEAT_G, FEAT_F = 1, 2, 4
FEAT_FULL = FEAT_Q | FEAT_G | FEAT_F
FEATURE_BYTES = np.array([0, 28, 4, 32, 12, 40, 16, 44], dtype=np.int64)
"""Bytes of each feature set, indexed by its bit mask (Q = 1, delta^g = 2, f = 4)."""

FS_PHASES = ("reach", "grasp", "transport", "pre_release", "release", "pause", "pre_toss", "toss",
             "push/pull", "anomaly")
"""Labels FS can give a slot; 'push/pull' is Alg. 3's shared branch, 'anomaly' a 'Raise error' branch."""
_P = {name: i for i, name in enumerate(FS_PHASES)}


@dataclass(frozen=True)
class FSConfig:
    """Thresholds of Feature Selection (see the module docstring for how each is derived)."""

    ee_precision_m: float = 1e-4
    """End-effector positional precision the twin must keep (m)."""
    precision_horizon_s: float = 0.1
    """Horizon over which motion below v_th stays within that precision (s)."""
    rho1_n: float | None = None
    """Force-sensor resolution rho1 (N); None: from the log's metadata, else 0.05 N."""
    rho2_n_per_slot: float | None = None
    """Force-derivative threshold rho2 (N per 1 ms slot); None: from the log, else 0.156."""
    dwidth_eps_m_s: float = 1e-3
    """Gripper-width rate above which r' > 0 holds (m/s)."""
    on_anomaly: str = "full"
    """What a 'Raise error' slot sends: 'full' (the 44-byte message) or 'none'."""
    toss_mismatch_first: bool = True
    """Alg. 2: test the toss condition (contact or gripper mismatch) before reach (see above)."""

    def __post_init__(self) -> None:
        for name in ("ee_precision_m", "precision_horizon_s", "dwidth_eps_m_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"FS {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("rho1_n", "rho2_n_per_slot"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ConfigError(f"FS {name} must be > 0, got {v!r}")
        if self.on_anomaly not in ("full", "none"):
            raise ConfigError(f"FS on_anomaly must be 'full' or 'none', got {self.on_anomaly!r}")

    @property
    def v_th_m_s(self) -> float:
        return self.ee_precision_m / self.precision_horizon_s

    def resolved(self, metadata: dict) -> dict:
        """The thresholds in force for a log (metadata values where this config leaves them open)."""
        rho1 = self.rho1_n if self.rho1_n is not None else float(metadata.get("force_rho1_n", 0.05))
        rho2 = self.rho2_n_per_slot if self.rho2_n_per_slot is not None else float(
            metadata.get("force_rho2_n_per_slot", 2 * np.sqrt(3) * (0.02 + 0.025)))
        return {**asdict(self), "v_th_m_s": self.v_th_m_s, "rho1_n": rho1, "rho2_n_per_slot": rho2}


@dataclass
class FSInputs:
    """Per-slot quantities FS looks at (all from the robot's own sensors, shape ``(T,)``)."""

    vee_norm: np.ndarray
    vz: np.ndarray
    fnorm: np.ndarray
    dfnorm: np.ndarray
    dwidth: np.ndarray
    gripper_closed: np.ndarray


def end_effector_velocity(q: np.ndarray, dq: np.ndarray, desc: robot.RobotDescription | None = None) -> np.ndarray:
    """v_ee = J(q) q_dot of the tool frame in world axes (Eq. ee) with Pinocchio, shape ``(T, 3)`` m/s (the
    Panda's, or the ``--urdf`` robot's ``desc``)."""
    import pinocchio as pin  # noqa: PLC0415 - heavy (about 0.1 s): `gsc-replay --help` does not load it

    model = robot.load_model(with_fingers=False, desc=desc)
    data = model.createData()
    ee = model.getFrameId(robot.EE_FRAME if desc is None else desc.ee_frame)
    out = np.empty((len(q), 3))
    for t in range(len(q)):
        pin.forwardKinematics(model, data, q[t], dq[t])
        out[t] = pin.getFrameVelocity(model, data, ee, pin.LOCAL_WORLD_ALIGNED).linear
    return out


def fs_inputs(traj, dt_s: float = 1e-3, desc: robot.RobotDescription | None = None) -> FSInputs:
    """FS's per-slot inputs from a trajectory that has force and gripper signals (``desc``: a ``--urdf`` robot)."""
    v = end_effector_velocity(traj.q, traj.dq, desc)
    fn = np.linalg.norm(traj.force, axis=1)
    return FSInputs(
        vee_norm=np.linalg.norm(v, axis=1),
        vz=v[:, 2],
        fnorm=fn,
        dfnorm=np.diff(fn, prepend=fn[0]),
        dwidth=np.diff(traj.gripper_width, prepend=traj.gripper_width[0]) / dt_s,
        gripper_closed=np.asarray(traj.gripper_closed, dtype=bool),
    )


@dataclass
class FSTables:
    """FS's decision in every slot for both values of the gripper mismatch.

    ``phase[m, t]`` and ``features[m, t]`` are the branch and feature mask of
    slot t when the mismatch delta^g != delta_hat^g is ``m`` (0 or 1). The
    mismatch is the only input that depends on the channel, so the per-slot
    loop only looks these up.
    """

    phase: np.ndarray
    features: np.ndarray
    thresholds: dict


def fs_tables(task: str, x: FSInputs, thresholds: dict) -> FSTables:
    """Evaluate Algorithm 1 (pick_place), 2 (pick_toss) or 3 (push_pull) in every slot."""
    if task not in ("pick_place", "pick_toss", "push_pull"):
        raise ConfigError(
            f"Feature Selection has no algorithm for task {task!r}; it knows pick_place, pick_toss, push_pull"
        )
    v_th, rho1, rho2 = thresholds["v_th_m_s"], thresholds["rho1_n"], thresholds["rho2_n_per_slot"]
    moving = x.vee_norm > v_th
    contact = x.fnorm > rho1
    steady = np.abs(x.dfnorm) <= rho2
    rising = x.dfnorm > rho2
    opening = x.dwidth > thresholds["dwidth_eps_m_s"]
    horizontal = np.abs(x.vz) < v_th
    full = FEAT_FULL if thresholds["on_anomaly"] == "full" else 0
    n = len(moving)
    phase = np.empty((2, n), dtype=np.int8)
    feats = np.empty((2, n), dtype=np.int8)
    for m in (0, 1):
        mismatch = np.full(n, bool(m))
        ph = np.full(n, _P["pause"], dtype=np.int8)
        fe = np.zeros(n, dtype=np.int8)

        def put(mask, name, bits, ph=ph, fe=fe):  # bind this pass's arrays (called only within it)
            ph[mask] = _P[name]
            fe[mask] = bits

        if task in ("pick_place", "push_pull"):
            # Alg. 1 / Alg. 3
            carry_ok = contact & steady & (horizontal if task == "push_pull" else True)
            carry = "push/pull" if task == "push_pull" else "transport"
            put(moving & ~contact, "reach", FEAT_Q)
            put(moving & carry_ok, carry, FEAT_Q | FEAT_F)
            put(moving & contact & ~carry_ok, "anomaly", full)
            still = ~moving & mismatch
            put(still & rising, "grasp", FEAT_G | FEAT_F)
            put(still & ~rising & contact, "pre_release", FEAT_G)
            put(still & ~rising & ~contact & opening, "release", FEAT_G)
            put(still & ~rising & ~contact & ~opening, "anomaly", full)
        else:
            # Alg. 2
            toss = contact | (mismatch if thresholds["toss_mismatch_first"] else False)
            put(moving & ~toss, "reach", FEAT_Q)
            put(moving & toss, "toss", FEAT_Q | FEAT_G)
            put(~moving & contact, "pre_toss", FEAT_Q)
            put(~moving & ~contact & rising & mismatch, "grasp", FEAT_G | FEAT_F)
        phase[m], feats[m] = ph, fe
    return FSTables(phase, feats, thresholds)


def phase_accuracy(fs_phase: np.ndarray, truth: np.ndarray, truth_names) -> dict:
    """Agreement of FS's labels with the recorder's ground truth.

    ``push/pull`` counts as right for ground truth ``pull`` or ``push``;
    ``anomaly`` is never right. Returns the overall fraction and, per
    ground-truth phase, the share of each FS label.
    """
    names = np.asarray(FS_PHASES, dtype=object)[fs_phase]
    gt = np.asarray(truth_names, dtype=object)[truth]
    right = (names == gt) | ((names == "push/pull") & np.isin(gt, ["pull", "push"]))
    confusion = {}
    for ph in truth_names:
        mask = gt == ph
        if mask.any():
            labels, counts = np.unique(names[mask].astype(str), return_counts=True)
            confusion[ph] = {str(k): float(c) / mask.sum() for k, c in zip(labels, counts, strict=True)}
    return {"accuracy": float(right.mean()), "per_phase": confusion}
