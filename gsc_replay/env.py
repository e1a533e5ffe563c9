"""The environment: a log through FS, temporal gating, the channel and the digital twin, one 1 ms slot a step.

Every row of the environment is one (variant, channel seed) twin; all rows advance together. Per slot:

1. the env knows, for every row, the message FS would send in the slot before any temporal gating
   (Wired and Wireless: the full message; FS rows: the semantic message of Algorithms 1-3, with the
   gripper state the sender knows from its ACKs);
2. :meth:`ReplayEnv.step` takes a send mask (or per-row action codes, :data:`ACTIONS`), gates the rows that
   ride a temporal policy (the rest always send what they have), draws the channel (Wired: everything
   arrives) and the ACKs, advances the twins and returns a :class:`StepResult` (bytes, delivery, errors
   against the log).

A temporal policy sees the env only through a :class:`SenderView`: the robot's own measurements up to now,
what it heard back by ACKs, and its shadow copy of the twin's one-step prediction (paper Sec. IV-B: the
sender knows its own state and delta^c_{t-1}). It never holds the env, the log or the twins. This module
must not import the policies (they import it) nor touch the file system.

``replay`` (summaries over seeds), PPDQN training and baseline tuning all drive :meth:`ReplayEnv.step`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from gsc_replay import robot
from gsc_replay.errors import ConfigError, GscError
from gsc_replay.logs.trajectory import Trajectory
from gsc_replay.sim import features as F
from gsc_replay.sim.channel import ChannelConfig, simulate_acks, simulate_channel
from gsc_replay.sim.features import FSConfig
from gsc_replay.sim.metrics import error_scales
from gsc_replay.sim.reference import check_setting as check_reference
from gsc_replay.sim.reference import resolve as resolve_reference
from gsc_replay.sim.twin import TwinBatch, TwinConfig, object_from_metadata

STALENESS_SCALE = 32.0
"""Slots since the last decoded packet are given to policies as min(slots / 32, 1)."""

VARIANTS = ("wired", "wireless", "fs")
"""The paper's baselines (Sec. V-A): Traditional Wired, Traditional Wireless, GSC with FS only."""

FS_TASKS = ("pick_place", "pick_toss", "push_pull")
"""The tasks FS has phase rules for (Algorithms 1-3)."""

ACTION_NOTHING, ACTION_FS, ACTION_FULL = 0, 1, 2
"""A gated row's action codes for :meth:`ReplayEnv.step`: send nothing, FS's message (the semantic message of
Algorithms 1-3), or the full message (every feature, ``features.FEAT_FULL``: what Wireless sends; on a
joints-only log the joint-angle message)."""
ACTIONS = (ACTION_NOTHING, ACTION_FS, ACTION_FULL)
"""Every action code, in order (a code is its index)."""
ACTION_SETS = {"paper": (ACTION_NOTHING, ACTION_FS), "full": ACTIONS, "no_fs": (ACTION_NOTHING, ACTION_FULL)}
"""The action sets a learned sender can choose from: ``paper``, the paper's two (Sec. IV-B: drop, or send FS's
message m*_t); ``full``, those and the full message; and ``no_fs``, drop or the full message (the learned
sender without FS, an ablation). An action's index in its set is the network's output; the set maps it to
its code."""


MAX_THREADS = 256
"""The most threads a replay's twin dynamics take: more than any machine here has cores (each thread holds a
copy of the model, so a larger number costs memory and start-up time for nothing)."""


@dataclass(frozen=True)
class ReplayConfig:
    """Everything a replay depends on besides the log and the seeds."""

    channel: ChannelConfig = field(default_factory=ChannelConfig)
    fs: FSConfig = field(default_factory=FSConfig)
    twin: TwinConfig = field(default_factory=TwinConfig)
    threads: int = 2
    """Threads for Pinocchio's batched dynamics."""
    header_bytes: int = 0
    """Per-packet overhead added to every transmission (0: the paper's accounting, payload only)."""
    error_reference: str = "auto"
    """What the twin's errors are measured against (:mod:`gsc_replay.sim.reference`): ``auto`` (the log's truth
    topic, else the smoothed readings), ``truth``, ``smoothed`` or ``readings``."""
    urdf: str | None = None
    """The robot description of another 7-joint arm with a two-finger gripper (``--urdf``): the twin's model,
    and the names its log's joints are matched by (:func:`gsc_replay.robot.robot_description`); None: the
    Panda of example-robot-data."""

    def __post_init__(self) -> None:
        check_reference(self.error_reference)
        if not (isinstance(self.threads, int) and not isinstance(self.threads, bool)
                and 1 <= self.threads <= MAX_THREADS):
            raise ConfigError(f"threads must be an integer in 1..{MAX_THREADS}, got {self.threads!r}")
        if not (isinstance(self.header_bytes, int) and 0 <= self.header_bytes <= 65_535):
            raise ConfigError(f"header bytes must be an integer in 0..65535, got {self.header_bytes!r}")

    def as_dict(self) -> dict:
        """The settings; the robot description's path and content hash only when one is given, so that the
        stores and content keys of the Panda's runs are unchanged."""
        d = {"channel": self.channel.as_dict(), "fs": asdict(self.fs), "twin": self.twin.as_dict(),
             "threads": self.threads, "header_bytes": self.header_bytes, "error_reference": self.error_reference}
        if self.urdf is not None:
            d["urdf"] = self.urdf
            d["urdf_sha256"] = robot.robot_description(self.urdf).sha256
        return d

    def robot_description(self) -> robot.RobotDescription | None:
        """The ``--urdf`` robot's description (read and checked once), or None for the Panda."""
        return None if self.urdf is None else robot.robot_description(self.urdf)


@dataclass
class RowSpec:
    """One twin of a replay: which variant, under which channel seed."""

    variant: str
    seed: int
    seed_index: int
    kind: str
    """'wired', 'wireless' or 'fs' (temporal policies ride on 'fs')."""
    gated: bool = False
    """A temporal policy gates this row's messages (the send mask of :meth:`ReplayEnv.step` applies)."""


def make_rows(variants: Sequence[str], seeds: Sequence[int], policies: dict | Sequence[str]) -> list[RowSpec]:
    """Rows for ``variants`` under ``seeds``; variants named in ``policies`` ride on FS and are gated."""
    rows = []
    for var in variants:
        gated = var in policies
        kind = "fs" if gated else var
        # Wired has no channel: one row stands for every seed.
        for k, seed in enumerate(seeds[:1] if var == "wired" else seeds):
            rows.append(RowSpec(var, int(seed), k, kind, gated))
    return rows


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one slot did, per row (arrays of length R, the env's rows in order)."""

    t: int
    """The slot index."""
    features: np.ndarray
    """int8: the feature mask sent (0: nothing; ``features.FEAT_*`` bits)."""
    nbytes: np.ndarray
    """int: bytes sent, payload plus any header (L_t of Sec. IV-B)."""
    sent: np.ndarray
    """bool: a packet went out."""
    delivered: np.ndarray
    """bool: it was decoded by the twin."""
    acked: np.ndarray
    """bool: it was decoded and the sender heard so (the ACK arrived); delta^c_t of Sec. IV-B."""
    e_q: np.ndarray
    """Normalised mean absolute joint-angle error of the twin against the error reference after the slot."""
    e_dq: np.ndarray
    """The same for joint velocities."""
    obj_err: np.ndarray | None
    """Distance (m) of the twin's object from the logged one; None when the replay has no object model."""
    fs_phase: np.ndarray
    """int8: FS's phase (index into ``features.FS_PHASES``) on FS rows; 0 on rows FS does not run on, and on
    every row of a joints-only log."""


@dataclass(frozen=True, slots=True)
class TwinState:
    """The digital twins' state after a slot, per row (copies; for visualisation and replay files).

    Nothing here feeds back into the replay: it is what a renderer of the digital world would draw.
    """

    q: np.ndarray
    """``(R, 7)`` rad: each twin's joint angles."""
    dq: np.ndarray
    """``(R, 7)`` rad/s: its joint velocities."""
    gripper_closed: np.ndarray
    """``bool (R,)``: the gripper state each twin believes (the last one delivered)."""
    obj_pos: np.ndarray
    """``(R, 3)`` m: each twin's object position in world (its start position when the replay has no object)."""


@runtime_checkable
class SenderView(Protocol):
    """All a temporal policy may see: the sender's own measurements, its ACKs, its shadow of the twin.

    Arrays are copies or read-only and describe the current slot only; ``rows`` index the env's rows.
    """

    @property
    def t(self) -> int:
        """The current slot (the one being decided); ``n_slots`` once the log is done."""
        ...

    @property
    def n_rows(self) -> int:
        """Rows of the env (R)."""
        ...

    @property
    def q(self) -> np.ndarray:
        """``(7,)`` rad: the robot's measured joint angles in slot t (the log's)."""
        ...

    @property
    def dq(self) -> np.ndarray:
        """``(7,)`` rad/s: the measured joint velocities in slot t."""
        ...

    def observation(self, rows: np.ndarray) -> np.ndarray:
        """``(k, 16)``: the paper's state (Sec. IV-B) and the staleness column for ``rows``."""
        ...

    @property
    def last_delivered(self) -> np.ndarray:
        """``bool (R,)``: delta^c_{t-1}, the previous slot's packet was sent, decoded and ACK'd."""
        ...

    @property
    def since_delivery(self) -> np.ndarray:
        """``(R,)``: slots since the last ACK'd delivery (0 when the previous slot's was)."""
        ...

    @property
    def delivered_q(self) -> np.ndarray:
        """``(R, 7)`` rad: the angles the twin was last given, as known from ACKs."""
        ...

    @property
    def delivered_dq(self) -> np.ndarray:
        """``(R, 7)`` rad/s: the robot's velocities when those angles were measured."""
        ...

    @property
    def ack_gripper(self) -> np.ndarray:
        """``bool (R,)``: the twin's gripper state, as known from ACKs (closed: True)."""
        ...

    def predicted_errors(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised angle and velocity errors the sender's copy of the twin predicts after slot t if
        nothing arrives in it (see :meth:`ReplayEnv.predicted_errors`)."""
        ...


class TemporalPolicy(Protocol):
    """Decides, in every slot and for every row it drives, whether to send FS's semantic message.

    ``reset`` is called once before the first slot with the rows the policy drives; ``decide`` once per
    slot with the same rows, and returns ``bool (len(rows),)``: send FS's message in this slot, or an integer
    array of action codes (:data:`ACTIONS`: nothing, FS's message, the full message). Both see only the view
    (paper Sec. IV-B: the state S_t = (Q_t, Q_dot_t, delta^c_{t-1}) and what the sender knows beyond it).
    """

    def reset(self, view: SenderView, rows: np.ndarray) -> None: ...

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray: ...


_HAS_Q, _HAS_G, _HAS_F = ((np.arange(8) & bit) != 0 for bit in (F.FEAT_Q, F.FEAT_G, F.FEAT_F))
"""Whether a feature mask (0..7, the index) holds the joint angles, the gripper state, the contact force."""


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only copy (a copy has no ``base`` through which the env's own array could be reached)."""
    c = np.array(a, copy=True)
    c.flags.writeable = False
    return c


class ReplayEnv:
    """The vectorised environment over R rows: construct, :meth:`reset`, then :meth:`step` once per slot.

    Construction draws the channel and ACK realisations from ``seeds`` and builds the twins and FS's
    tables; :meth:`reset` prepares slot 0 and returns the :class:`SenderView` for the policies.
    The attributes are the driver's (``replay``, training); policies get the view only.
    """

    def __init__(self, traj: Trajectory, rows: list[RowSpec], seeds: Sequence[int], cfg: ReplayConfig):
        self.traj, self.rows, self.cfg = traj, rows, cfg
        missing = traj.missing_for_fs()
        self.joints_only = bool(missing)
        # On a log without FS's inputs a temporal policy gates the joint-angle message itself (28 B): the
        # policy runs on joint angles alone. The FS variant itself needs the inputs.
        if any(r.variant == "fs" for r in rows) and missing:
            raise ConfigError(f"FS needs {', '.join(missing)} topics, which this log lacks; "
                              "run --variant wired,wireless")
        if any(r.kind == "fs" for r in rows) and not missing and traj.task not in FS_TASKS:
            raise ConfigError("FS needs the task (pick_place, pick_toss or push_pull); this log does not say which")
        self.seeds = [int(s) for s in seeds]
        self.desc = cfg.robot_description()
        self.full_bits = F.FEAT_Q if self.joints_only else F.FEAT_FULL
        self.full_bytes = int(F.FEATURE_BYTES[self.full_bits])
        self.header_bytes = int(cfg.header_bytes)
        self.n = traj.n_slots
        self.dt = 1e-3
        self.R = len(rows)
        self.chan = simulate_channel(cfg.channel, self.n, self.seeds)  # (S, T)
        self.thresholds = cfg.fs.resolved(traj.metadata)
        self.tables = None
        if any(r.kind == "fs" for r in rows) and not self.joints_only:
            self.tables = F.fs_tables(str(traj.task), F.fs_inputs(traj, self.dt, self.desc), self.thresholds)
        self.obj = object_from_metadata(traj.metadata if not self.joints_only else {})
        self.q_rng, self.v_rng = error_scales(self.desc)
        self.reference = resolve_reference(traj, cfg.error_reference)
        lim = robot.arm_limits(self.desc)
        self.q_min, self.v_max = lim["q_min"], lim["v_max"]
        n = self.n
        self.closed = traj.gripper_closed if traj.gripper_closed is not None else np.zeros(n, dtype=bool)
        self.fnorm = np.linalg.norm(traj.force, axis=1) if traj.force is not None else np.zeros(n)
        kinds = np.array([r.kind for r in rows])
        self.fs_rows = np.flatnonzero(kinds == "fs")
        self.gated = np.array([r.gated for r in rows], dtype=bool)
        self.gated_rows = np.flatnonzero(self.gated)
        wired = kinds == "wired"
        self.chan_rows = np.where(wired[:, None], True, self.chan[[r.seed_index for r in rows]])
        # The downlink: which outcomes reach the sender (Wired's always do). Without an ACK the sender takes
        # the packet as lost, so everything it knows of the twin (below) follows ``known``, not ``delivered``.
        self.ack_rows = np.where(wired[:, None], True, simulate_acks(cfg.channel, self.n, self.seeds)[
            [r.seed_index for r in rows]])
        self.have_obj = self.obj.kind != "none" and traj.object_position is not None and cfg.twin.object_model
        # per-slot constants: the message before FS, the error scales as columns
        self._full_message = np.full(self.R, self.full_bits, dtype=np.int8)
        self._q_rng_col, self._v_rng_col = self.q_rng[:, None], self.v_rng[:, None]
        self.t = 0
        self._started = False
        self._obs_base: np.ndarray | None = None

    # -- episode ------------------------------------------------------------------------------------------

    def reset(self) -> SenderView:
        """Fresh twins and sender state at slot 0; returns the view policies see."""
        traj, cfg, R = self.traj, self.cfg, self.R
        self.twin = TwinBatch(R, traj.q[0], traj.dq[0], cfg.twin, self.obj, self.thresholds["rho1_n"], cfg.threads,
                              self.dt, self.desc)
        self.sender_twin: TwinBatch | None = None
        if cfg.channel.ack_loss > 0:
            # the sender's copy of the twin, fed with the deliveries it knows of (the shadow trigger uses it)
            self.sender_twin = TwinBatch(R, traj.q[0], traj.dq[0], cfg.twin, self.obj, self.thresholds["rho1_n"],
                                         cfg.threads, self.dt, self.desc)
        self.ack_gripper = np.zeros(R, dtype=bool)  # the sender's copy of the twin's gripper state, kept by ACKs
        self.last_delivered = np.ones(R, dtype=bool)  # delta^c_{t-1}: a packet went out and was decoded
        self.since_delivery = np.zeros(R)  # slots since the last decoded packet (known to the sender by ACKs)
        # what the twin was last given (the sender knows it from the ACKs): angles, and the robot's velocity then
        self.delivered_q = np.tile(traj.q[0], (R, 1))
        self.delivered_dq = np.tile(traj.dq[0], (R, 1))
        self.t = 0
        self._obs_cache: np.ndarray | None = None
        self._twin_offset: int | None = None  # this env's first column in a twin batch shared with other envs
        self._started = True
        self._prepare_slot()
        return _View(self)

    @property
    def done(self) -> bool:
        return self.t >= self.n

    @property
    def message(self) -> np.ndarray:
        """``int8 (R,)``: the feature mask each row's sender would send in the current slot, before gating."""
        return _frozen(self._message)

    def _prepare_slot(self) -> None:
        """FS's message of every row in slot t (Alg. 1-3 with the ACK'd gripper state) and its phase."""
        t = self.t
        feats = self._full_message.copy()
        phase = np.zeros(self.R, dtype=np.int8)
        if self.tables is not None and self.fs_rows.size:
            mismatch = (self.ack_gripper[self.fs_rows] != self.closed[t]).astype(np.intp)
            feats[self.fs_rows] = self.tables.features[mismatch, t]
            phase[self.fs_rows] = self.tables.phase[mismatch, t]
        self._message, self._phase = feats, phase

    def step(self, send_mask: np.ndarray | None = None) -> StepResult:
        """Slot t: gate FS's messages by ``send_mask``, send, draw the channel and ACKs, advance the twins.

        Args:
            send_mask: ``bool (R,)``: a gated row with True sends FS's message, with False nothing; or an
                integer array ``(R,)`` of action codes (:data:`ACTIONS`: 0 nothing, 1 FS's message, 2 the full
                message; code 1 is True exactly). Only the gated rows' entries count; None: every row sends
                its message.

        Returns:
            The slot's :class:`StepResult`; afterwards the env (and its view) is at slot t + 1.

        Raises:
            GscError: stepping before :meth:`reset` or past the end of the log, or an action code outside
                :data:`ACTIONS` on a gated row.
        """
        if not self._started or self.t >= self.n:
            raise GscError("step() needs reset() first, and the log has no slot after the last")
        if self._twin_offset is not None:
            raise GscError("this env's twins are stepped with other episodes' (replay_episodes); it has no step()")
        rx = self._send(send_mask)
        t_s, delivered, known, has_q, has_g, has_f, kq, q_t, closed_t, fnorm_t = rx[1:11]
        twin = self.twin
        twin.receive(t_s, delivered & has_q, q_t, delivered & has_g, closed_t, delivered & has_f, fnorm_t)
        twin.step(t_s)
        if self.sender_twin is not None:
            self.sender_twin.receive(t_s, kq, q_t, known & has_g, closed_t, known & has_f, fnorm_t)
            self.sender_twin.step(t_s)
        return self._finish(rx, twin.q, twin.v, twin.obj_pos)

    def _send(self, send_mask: np.ndarray | None) -> tuple:
        """Slot t's sender side: gate FS's messages, draw the channel and the ACKs, update what the sender knows.
        Returns what the twins receive and :meth:`_finish` needs (see :meth:`step`)."""
        t, traj = self.t, self.traj
        q_t, dq_t, closed_t, t_s = traj.q[t], traj.dq[t], bool(self.closed[t]), t * self.dt
        feats = self._message
        if send_mask is not None and self.gated_rows.size:
            mask = np.asarray(send_mask)
            if mask.dtype == np.bool_:
                feats = np.where(self.gated & ~mask, 0, feats).astype(np.int8)
            else:
                feats = self._gate_actions(mask, feats)
        sent = feats != 0
        delivered = sent & self.chan_rows[:, t]
        known = delivered & self.ack_rows[:, t]  # delivered, and the sender heard so
        nbytes = F.FEATURE_BYTES[feats]
        if self.header_bytes:
            nbytes = nbytes + self.header_bytes * sent
        has_q, has_g, has_f = _HAS_Q[feats], _HAS_G[feats], _HAS_F[feats]
        kq = known & has_q
        self.delivered_q[kq] = q_t
        self.delivered_dq[kq] = dq_t
        self.ack_gripper[known & has_g] = closed_t
        self.last_delivered = known
        self.since_delivery = np.where(known, 0.0, self.since_delivery + 1.0)
        return (t, t_s, delivered, known, has_q, has_g, has_f, kq, q_t, closed_t, float(self.fnorm[t]), feats, nbytes,
                sent)

    def _gate_actions(self, codes: np.ndarray, feats: np.ndarray) -> np.ndarray:
        """The feature masks the rows send under action codes (:data:`ACTIONS`; only gated rows obey them)."""
        if codes.dtype.kind not in "iu" or codes.shape != (self.R,):
            raise GscError(f"step() takes a bool send mask or integer action codes of shape ({self.R},), got "
                           f"{codes.dtype} {codes.shape}")
        g = codes[self.gated_rows]
        if g.min() < ACTION_NOTHING or g.max() > ACTION_FULL:
            bad = g[(g < ACTION_NOTHING) | (g > ACTION_FULL)][0]
            raise GscError(f"action code {bad} on a gated row; the codes are 0 (nothing), 1 (FS's message) and "
                           "2 (the full message)")
        out = np.where(codes == ACTION_FULL, self._full_message, feats)
        out = np.where(codes == ACTION_NOTHING, 0, out)
        return np.where(self.gated, out, feats).astype(np.int8)

    def _finish(self, rx: tuple, twin_q: np.ndarray, twin_v: np.ndarray, twin_obj_pos: np.ndarray) -> StepResult:
        """Slot t's errors against the error reference from the twins' state after the slot (``(7, R)``,
        ``(7, R)``, ``(R, 3)``: this env's twins), then on to slot t + 1."""
        t, delivered, known = rx[0], rx[2], rx[3]
        feats, nbytes, sent = rx[11], rx[12], rx[13]
        traj = self.traj
        q_t, dq_t = self.reference.q[t], self.reference.dq[t]  # the truth, or the reference the setting names
        # means over the 7 joints and the norm written out as the reductions numpy's mean and norm make (the
        # same numbers, without their per-call overhead: this runs every slot)
        e_q = np.add.reduce(np.abs(q_t[:, None] - twin_q) / self._q_rng_col, axis=0) / 7.0
        e_dq = np.add.reduce(np.abs(dq_t[:, None] - twin_v) / self._v_rng_col, axis=0) / 7.0
        pos = traj.object_position  # not None when have_obj
        obj_err = None
        if self.have_obj and pos is not None:
            d = twin_obj_pos - pos[t]
            obj_err = np.sqrt(np.add.reduce(d * d, axis=1))
        res = StepResult(t, feats, nbytes, sent, delivered, known, e_q, e_dq, obj_err, self._phase)
        self.t = t + 1
        self._obs_cache = None
        if self.t < self.n:
            self._prepare_slot()
        return res

    def _share_twin(self, twin: TwinBatch, offset: int) -> None:
        """Take columns ``offset`` .. ``offset + R - 1`` of ``twin`` (a :meth:`TwinBatch.stack` of the twins of
        several episodes, this env's own among them) as this env's twins, stepped by the driver of all."""
        self.twin, self._twin_offset = twin, offset

    def twin_state(self) -> TwinState:
        """Copies of every twin's state after the last :meth:`step` (the initial state before the first)."""
        tw, a = self.twin, self._twin_offset
        if a is not None:
            b = a + self.R
            return TwinState(tw.q[:, a:b].T.copy(), tw.v[:, a:b].T.copy(), tw.gripper_closed[a:b].copy(),
                             tw.obj_pos[a:b].copy())
        return TwinState(tw.q.T.copy(), tw.v.T.copy(), tw.gripper_closed.copy(), tw.obj_pos.copy())

    # -- what the sender knows (read through the view) ----------------------------------------------------

    def observation(self) -> np.ndarray:
        """``(R, 16)``: the paper's state (Sec. IV-B: min-max normalised joint angles and velocities, and
        delta^c_{t-1}; columns 0-14), then the slots since the last decoded packet divided by
        :data:`STALENESS_SCALE` and clipped at 1 (column 15, used by the ``staleness`` state layout).

        Once the log is done, the last slot's measurements stand in for the next state (the terminal state
        of training's last transition). Computed once per slot."""
        if self._obs_cache is None:
            if self._obs_base is None:
                # the normalised measurements of every slot, once per env (elementwise: the same numbers)
                self._obs_base = np.hstack([(self.traj.q - self.q_min) / self.q_rng,
                                            (self.traj.dq + self.v_max) / self.v_rng])
            obs = np.empty((self.R, 16))
            obs[:, :14] = self._obs_base[min(self.t, self.n - 1)]
            obs[:, 14] = self.last_delivered
            obs[:, 15] = np.minimum(self.since_delivery / STALENESS_SCALE, 1.0)
            self._obs_cache = obs
        return self._obs_cache

    def predicted_errors(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised angle and velocity errors the given rows' twins would have after slot t if nothing
        arrived in it: the twin's own reference and tracking law, one semi-implicit Euler step, without the
        object's load (the computed-torque controller cancels the arm's dynamics on its own model). With a
        lossy downlink this is the sender's copy of the twin, fed with the deliveries it knows of."""
        t = self.t
        tw = self.twin if self.sender_twin is None else self.sender_twin
        # one reference for every twin of the batch per slot, however many policies and envs ask for it
        q_fb, v_fb, a_ff = tw.reference_memo(t * self.dt)
        c = rows if self._twin_offset is None else rows + self._twin_offset  # columns of a shared batch
        a = a_ff[:, c] + tw.cfg.kp * (q_fb[:, c] - tw.q[:, c]) + tw.cfg.kd * (v_fb[:, c] - tw.v[:, c])
        v = tw.v[:, c] + a * self.dt
        q = tw.q[:, c] + v * self.dt
        e_q = (np.abs(self.traj.q[t][:, None] - q) / self.q_rng[:, None]).mean(axis=0)
        e_dq = (np.abs(self.traj.dq[t][:, None] - v) / self.v_rng[:, None]).mean(axis=0)
        return e_q, e_dq

    def fs_phase_of_row(self, k: int) -> np.ndarray:
        """FS's phase label in every slot for row ``k``'s channel realisation (the ACK loop, replayed)."""
        tables = self.tables
        assert tables is not None, "FS's phases need FS's tables"
        n = len(self.closed)
        ack = False
        out = np.empty(n, dtype=np.int8)
        chan_row = self.chan_rows[k]
        for t in range(n):
            m = int(ack != self.closed[t])
            out[t] = tables.phase[m, t]
            if chan_row[t] and (tables.features[m, t] & F.FEAT_G):
                ack = bool(self.closed[t])
        return out


class _View:
    """The :class:`SenderView` over a :class:`ReplayEnv`: read-only copies of the sender's knowledge.

    The env sits in one name-mangled slot and the class has no ``__dict__``; nothing public leads to the
    env, the log or the twins (Python cannot forbid reaching into the slot; a policy that does breaks the
    contract the tests check).
    """

    __slots__ = ("__env",)

    def __init__(self, env: ReplayEnv):
        self.__env = env

    @property
    def t(self) -> int:
        return self.__env.t

    @property
    def n_rows(self) -> int:
        return self.__env.R

    @property
    def q(self) -> np.ndarray:
        e = self.__env
        return _frozen(e.traj.q[min(e.t, e.n - 1)])

    @property
    def dq(self) -> np.ndarray:
        e = self.__env
        return _frozen(e.traj.dq[min(e.t, e.n - 1)])

    def observation(self, rows: np.ndarray) -> np.ndarray:
        return _frozen(self.__env.observation()[rows])

    @property
    def last_delivered(self) -> np.ndarray:
        return _frozen(self.__env.last_delivered)

    @property
    def since_delivery(self) -> np.ndarray:
        return _frozen(self.__env.since_delivery)

    @property
    def delivered_q(self) -> np.ndarray:
        return _frozen(self.__env.delivered_q)

    @property
    def delivered_dq(self) -> np.ndarray:
        return _frozen(self.__env.delivered_dq)

    @property
    def ack_gripper(self) -> np.ndarray:
        return _frozen(self.__env.ack_gripper)

    def predicted_errors(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.__env.predicted_errors(np.asarray(rows))

    def __repr__(self) -> str:
        return f"SenderView(t={self.t}, rows={self.n_rows})"
