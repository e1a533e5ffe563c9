"""The replay engine: a log through a transmission variant, the channel and the digital twin, slot by slot.

For every 1 ms slot, for every (variant, channel seed) row at once:

1. the sender decides what to send from what the robot measures and from the
   ACKs of earlier slots (Wired and Wireless: the full message; FS: the
   semantic message of Algorithms 1-3);
2. the channel decides what is decoded (Wired: everything);
3. the twins take in what arrived and advance one slot (``twin.TwinBatch``);
4. the errors against the log are measured (``metrics``).

The sender never sees the twin's state except through ACKs, and the twin
never sees the log except through delivered messages.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from gsc_replay.sim import features as F
from gsc_replay import robot
from gsc_replay.sim.channel import ChannelConfig, simulate_acks, simulate_channel
from gsc_replay.errors import ConfigError
from gsc_replay.sim.features import FSConfig
from gsc_replay.sim.metrics import error_scales, mean_ci95
from gsc_replay.logs.trajectory import Trajectory
from gsc_replay.sim.twin import TwinBatch, TwinConfig, object_from_metadata

STALENESS_SCALE = 32.0
"""Slots since the last decoded packet are given to policies as min(slots / 32, 1)."""

VARIANTS = ("wired", "wireless", "fs")
"""The paper's baselines (Sec. V-A): Traditional Wired, Traditional Wireless, GSC with FS only."""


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

    def __post_init__(self) -> None:
        if not (isinstance(self.header_bytes, int) and 0 <= self.header_bytes <= 65_535):
            raise ConfigError(f"header bytes must be an integer in 0..65535, got {self.header_bytes!r}")

    def as_dict(self) -> dict:
        return {"channel": self.channel.as_dict(), "fs": asdict(self.fs), "twin": self.twin.as_dict(),
                "threads": self.threads, "header_bytes": self.header_bytes}


class TemporalPolicy:
    """Decides, in every slot and for every row it drives, whether to send FS's semantic message.

    ``decide`` sees only what the sender knows: the robot's own normalised
    state and the ACK outcome of its previous slot (paper Sec. IV-B, the state
    S_t = (Q_t, Q_dot_t, delta^c_{t-1})), the slots since the last ACK'd
    packet (column 15, see :meth:`ReplayEngine.observation`), and whether FS
    has anything to send.
    """

    name = "policy"

    def reset(self, n_rows: int) -> None:  # pragma: no cover - interface
        pass

    def decide(self, obs: np.ndarray, has_message: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        """``obs (k, 16)`` -> ``bool (k,)``: send in this slot."""
        raise NotImplementedError


@dataclass
class RowSpec:
    """One twin of a replay: which variant, under which channel seed."""

    variant: str
    seed: int
    seed_index: int
    kind: str
    """'wired', 'wireless' or 'fs' (temporal policies ride on 'fs')."""


def make_rows(variants, seeds, policies) -> list[RowSpec]:
    rows = []
    for var in variants:
        kind = "fs" if var in policies else var
        # Wired has no channel: one row stands for every seed.
        for k, seed in enumerate(seeds[:1] if var == "wired" else seeds):
            rows.append(RowSpec(var, int(seed), k, kind))
    return rows


class ReplayEngine:
    """The per-slot machinery shared by :func:`replay` and policy training.

    Per slot: :meth:`features` gives what each row's sender would send (before
    any temporal gating), then :meth:`advance` sends, draws the channel,
    updates ACK state and twins, and returns per-row bytes, delivery and errors.
    """

    def __init__(self, traj: Trajectory, rows: list[RowSpec], seeds, cfg: ReplayConfig):
        self.traj, self.rows, self.cfg = traj, rows, cfg
        missing = traj.missing_for_fs()
        self.joints_only = bool(missing)
        # On a log without FS's inputs a temporal policy gates the joint-angle message itself (28 B): the
        # policy runs on joint angles alone. The FS variant itself needs the inputs.
        if any(r.variant == "fs" for r in rows) and missing:
            raise ConfigError(f"FS needs {', '.join(missing)} topics, which this log lacks; run --variant wired,wireless")
        if any(r.kind == "fs" for r in rows) and not missing and traj.task not in ("pick_place", "pick_toss", "push_pull"):
            raise ConfigError("FS needs the task (pick_place, pick_toss or push_pull); this log does not say which")
        self.full_bits = F.FEAT_Q if self.joints_only else F.FEAT_FULL
        self.full_bytes = int(F.FEATURE_BYTES[self.full_bits])
        self.n = traj.n_slots
        self.dt = 1e-3
        self.chan = simulate_channel(cfg.channel, self.n, seeds)  # (S, T)
        self.thresholds = cfg.fs.resolved(traj.metadata)
        self.tables = None
        if any(r.kind == "fs" for r in rows) and not self.joints_only:
            self.tables = F.fs_tables(traj.task, F.fs_inputs(traj, self.dt), self.thresholds)
        self.obj = object_from_metadata(traj.metadata if not self.joints_only else {})
        R = len(rows)
        self.R = R
        self.twin = TwinBatch(R, traj.q[0], traj.dq[0], cfg.twin, self.obj, self.thresholds["rho1_n"], cfg.threads, self.dt)
        self.q_rng, self.v_rng = error_scales()
        lim = robot.arm_limits()
        self.q_min, self.v_max = lim["q_min"], lim["v_max"]
        n = self.n
        self.closed = traj.gripper_closed if traj.gripper_closed is not None else np.zeros(n, dtype=bool)
        self.fnorm = np.linalg.norm(traj.force, axis=1) if traj.force is not None else np.zeros(n)
        self.ack_gripper = np.zeros(R, dtype=bool)  # the sender's copy of the twin's gripper state, kept by ACKs
        self.last_delivered = np.ones(R, dtype=bool)  # delta^c_{t-1}: a packet went out and was decoded
        self.since_delivery = np.zeros(R)  # slots since the last decoded packet (known to the sender by ACKs)
        # what the twin was last given (the sender knows it from the ACKs): angles, and the robot's velocity then
        self.delivered_q = np.tile(traj.q[0], (R, 1))
        self.delivered_dq = np.tile(traj.dq[0], (R, 1))
        self.t = 0
        self._ref_cache = None
        self.header_bytes = int(cfg.header_bytes)
        kinds = np.array([r.kind for r in rows])
        self.fs_rows = np.flatnonzero(kinds == "fs")
        wired = kinds == "wired"
        self.chan_rows = np.where(wired[:, None], True, self.chan[[r.seed_index for r in rows]])
        # The downlink: which outcomes reach the sender (Wired's always do). Without an ACK the sender takes
        # the packet as lost, so everything it knows of the twin (below) follows ``known``, not ``delivered``.
        self.ack_rows = np.where(wired[:, None], True, simulate_acks(cfg.channel, self.n, seeds)[
            [r.seed_index for r in rows]])
        self.sender_twin = None
        if cfg.channel.ack_loss > 0:
            # the sender's copy of the twin, fed with the deliveries it knows of (the shadow trigger uses it)
            self.sender_twin = TwinBatch(R, traj.q[0], traj.dq[0], cfg.twin, self.obj, self.thresholds["rho1_n"],
                                         cfg.threads, self.dt)
        self.have_obj = self.obj.kind != "none" and traj.object_position is not None and cfg.twin.object_model
        self.fs_phase = np.zeros(R, dtype=np.int8)

    def observation(self, t: int) -> np.ndarray:
        """``(R, 16)``: the paper's state (Sec. IV-B: min-max normalised joint angles and velocities, and
        delta^c_{t-1}; columns 0-14), then the slots since the last decoded packet divided by
        :data:`STALENESS_SCALE` and clipped at 1 (column 15, used by the ``staleness`` state layout)."""
        qn = (self.traj.q[t] - self.q_min) / self.q_rng
        vn = (self.traj.dq[t] + self.v_max) / self.v_rng
        base = np.concatenate([qn, vn])
        stale = np.minimum(self.since_delivery / STALENESS_SCALE, 1.0)
        return np.hstack([np.tile(base, (self.R, 1)), self.last_delivered[:, None].astype(float), stale[:, None]])

    def predicted_errors(self, t: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised angle and velocity errors the given rows' twins would have after slot t if nothing
        arrived in it: the twin's own reference and tracking law, one semi-implicit Euler step, without the
        object's load (the computed-torque controller cancels the arm's dynamics on its own model). With a
        lossy downlink this is the sender's copy of the twin, fed with the deliveries it knows of."""
        tw = self.twin if self.sender_twin is None else self.sender_twin
        if self._ref_cache is None or self._ref_cache[0] != t:
            # one reference for every row per slot, however many policies ask for it
            with np.errstate(invalid="ignore", divide="ignore"):
                self._ref_cache = (t, *tw.reference(t * self.dt))
        _, q_fb, v_fb, a_ff = self._ref_cache
        c = rows
        a = a_ff[:, c] + tw.cfg.kp * (q_fb[:, c] - tw.q[:, c]) + tw.cfg.kd * (v_fb[:, c] - tw.v[:, c])
        v = tw.v[:, c] + a * self.dt
        q = tw.q[:, c] + v * self.dt
        e_q = (np.abs(self.traj.q[t][:, None] - q) / self.q_rng[:, None]).mean(axis=0)
        e_dq = (np.abs(self.traj.dq[t][:, None] - v) / self.v_rng[:, None]).mean(axis=0)
        return e_q, e_dq

    def features(self, t: int) -> np.ndarray:
        """Feature mask each row's sender would send in slot t (FS rows: Alg. 1-3 with the ACK'd gripper state)."""
        self.t = t
        feats = np.full(self.R, self.full_bits, dtype=np.int8)
        if self.tables is not None and self.fs_rows.size:
            mismatch = (self.ack_gripper[self.fs_rows] != self.closed[t]).astype(np.intp)
            feats[self.fs_rows] = self.tables.features[mismatch, t]
            self.fs_phase[self.fs_rows] = self.tables.phase[mismatch, t]
        return feats

    def advance(self, t: int, feats: np.ndarray):
        """Send ``feats`` (0 = nothing) in slot t; returns ``(bytes, sent, delivered, e_q, e_dq, obj_err)`` per row."""
        traj, twin = self.traj, self.twin
        sent = feats != 0
        delivered = sent & self.chan_rows[:, t]
        known = delivered & self.ack_rows[:, t]  # delivered, and the sender heard so
        nbytes = F.FEATURE_BYTES[feats] + self.header_bytes * sent
        has_q, has_g, has_f = ((feats & F.FEAT_Q) != 0), ((feats & F.FEAT_G) != 0), ((feats & F.FEAT_F) != 0)
        kq = known & has_q
        self.delivered_q[kq] = traj.q[t]
        self.delivered_dq[kq] = traj.dq[t]
        self.ack_gripper[known & has_g] = self.closed[t]
        self.last_delivered = known
        self.since_delivery = np.where(known, 0.0, self.since_delivery + 1.0)
        got_g = delivered & has_g
        twin.receive(t * self.dt, delivered & has_q, traj.q[t], got_g, bool(self.closed[t]),
                     delivered & has_f, float(self.fnorm[t]))
        twin.step(t * self.dt)
        if self.sender_twin is not None:
            self.sender_twin.receive(t * self.dt, kq, traj.q[t], known & has_g, bool(self.closed[t]),
                                     known & has_f, float(self.fnorm[t]))
            self.sender_twin.step(t * self.dt)
        e_q = (np.abs(traj.q[t][:, None] - twin.q) / self.q_rng[:, None]).mean(axis=0)
        e_dq = (np.abs(traj.dq[t][:, None] - twin.v) / self.v_rng[:, None]).mean(axis=0)
        obj_err = np.linalg.norm(twin.obj_pos - traj.object_position[t], axis=1) if self.have_obj else None
        return nbytes, sent, delivered, e_q, e_dq, obj_err


def replay(traj: Trajectory, variants=VARIANTS, seeds=tuple(range(10)), cfg: ReplayConfig = ReplayConfig(),
           trace: bool = False, progress=None, policies: dict[str, TemporalPolicy] | None = None) -> dict:
    """Replay ``traj`` through each variant under each channel seed.

    Args:
        traj: the log on the slot grid.
        variants: any of ``wired``, ``wireless``, ``fs``, or a name of ``policies``.
        seeds: channel seeds (one channel realisation each, shared by all variants).
        cfg: channel, FS and twin settings.
        trace: also return per-slot arrays (for plots and ``--trace-out``).
        progress: called as ``progress(done_slots, total_slots)``.
        policies: temporal policies by variant name; each gates FS's messages.

    Returns:
        A dict with ``variants`` (per-variant summaries with ``per_seed`` lists),
        ``channel``, ``fs``, ``log`` and, with ``trace``, ``trace``.

    Raises:
        ConfigError: an unknown variant, no seeds, or FS on a log without its inputs.
    """
    policies = dict(policies or {})
    variants = tuple(dict.fromkeys(variants))
    unknown = [v for v in variants if v not in VARIANTS and v not in policies]
    if unknown:
        raise ConfigError(f"unknown variant {unknown[0]!r}; variants: {', '.join(VARIANTS + tuple(policies))}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("no channel seeds given; give at least one")
    rows = make_rows(variants, seeds, policies)
    eng = ReplayEngine(traj, rows, seeds, cfg)
    R, n = eng.R, eng.n
    row_variant = [r.variant for r in rows]
    gated = {name: np.array([k for k, v in enumerate(row_variant) if v == name]) for name in variants if name in policies}
    for name, idx in gated.items():
        policies[name].reset(len(idx))
        if hasattr(policies[name], "bind"):
            policies[name].bind(eng, idx)

    sum_eq = np.zeros(R)
    sum_edq = np.zeros(R)
    sum_obj = np.zeros(R)
    bytes_sent = np.zeros(R, dtype=np.int64)
    sent_count = np.zeros(R, dtype=np.int64)
    deliv_count = np.zeros(R, dtype=np.int64)
    anomalies = np.zeros(R, dtype=np.int64)
    fs_phase_hist = np.zeros((R, len(F.FS_PHASES)), dtype=np.int64)
    if trace:
        tr = {k: np.zeros((R, n), dtype=dt_) for k, dt_ in
              (("bytes", np.int16), ("features", np.int8), ("delivered", np.bool_), ("e_q", np.float64),
               ("e_dq", np.float64), ("fs_phase", np.int8))}
    fs_rows = eng.fs_rows
    report_every = max(1, n // 100)
    anomaly = F.FS_PHASES.index("anomaly")

    for t in range(n):
        feats = eng.features(t)
        if fs_rows.size:
            ph = eng.fs_phase[fs_rows]
            fs_phase_hist[fs_rows, ph] += 1
            anomalies[fs_rows] += ph == anomaly
            if trace:
                tr["fs_phase"][fs_rows, t] = ph
        if gated:
            obs = eng.observation(t)
            for name, idx in gated.items():
                send = policies[name].decide(obs[idx], feats[idx] != 0)
                feats[idx] = np.where(send, feats[idx], 0)
        nbytes, sent, delivered, e_q, e_dq, obj_err = eng.advance(t, feats)
        bytes_sent += nbytes
        sent_count += sent
        deliv_count += delivered
        sum_eq += e_q
        sum_edq += e_dq
        if obj_err is not None:
            sum_obj += obj_err
        if trace:
            tr["bytes"][:, t] = nbytes
            tr["features"][:, t] = feats
            tr["delivered"][:, t] = delivered
            tr["e_q"][:, t] = e_q
            tr["e_dq"][:, t] = e_dq
        if progress is not None and (t % report_every == 0 or t == n - 1):
            progress(t + 1, n)

    per_row = {
        "cumulative_load_bytes": bytes_sent.astype(float),
        "packets_sent": sent_count.astype(float),
        "packets_delivered": deliv_count.astype(float),
        "mean_angle_error": sum_eq / n,
        "mean_velocity_error": sum_edq / n,
    }
    if eng.have_obj:
        per_row["mean_object_error_m"] = sum_obj / n
    wireless_full = (eng.full_bytes + eng.header_bytes) * n
    out_variants = {}
    wl = {r.seed: k for k, r in enumerate(rows) if r.variant == "wireless"}
    for var in variants:
        idx = [k for k, v in enumerate(row_variant) if v == var]
        per_seed = []
        for s in seeds:
            k = idx[0] if var == "wired" else idx[seeds.index(s)]
            rec = {"seed": s, **{m: float(a[k]) for m, a in per_row.items()}}
            rec["load_reduction_pct"] = 100.0 * (1 - rec["cumulative_load_bytes"] / wireless_full)
            if s in wl:
                w = wl[s]
                rec["angle_error_increase_pct"] = 100.0 * (rec["mean_angle_error"] - per_row["mean_angle_error"][w])
                rec["velocity_error_increase_pct"] = 100.0 * (rec["mean_velocity_error"] - per_row["mean_velocity_error"][w])
            if rows[k].kind == "fs":
                rec["fs_anomalies"] = int(anomalies[k])
            per_seed.append(rec)
        summary = {}
        for m in per_seed[0]:
            if m == "seed":
                continue
            stats = mean_ci95([r[m] for r in per_seed])
            summary[m] = stats["mean"]
            summary[f"{m}_ci95"] = stats["ci95"]
        summary["seeds"] = seeds
        summary["per_seed"] = per_seed
        if rows[idx[0]].kind == "fs":
            hist = fs_phase_hist[idx].sum(axis=0)
            summary["fs_phase_share"] = {F.FS_PHASES[i]: float(hist[i]) / hist.sum() for i in range(len(hist)) if hist[i]}
        out_variants[var] = summary

    result = {
        "log": traj.source.get("path"),
        "n_slots": n,
        "duration_s": n * eng.dt,
        "joints_only": eng.joints_only,
        "message_bytes": eng.full_bytes,
        "variants": out_variants,
        "channel": {
            "analytic_loss_probability": cfg.channel.loss_probability(),
            "mean_snr_db": cfg.channel.mean_snr_db,
            "measured_loss_rate": float(1 - eng.chan.mean()),
            "slots_drawn": int(eng.chan.size),
        },
        "fs": None,
        "trajectory": dict(traj.source),
    }
    if eng.tables is not None:
        fs_info = {"thresholds": eng.thresholds}
        if traj.phase is not None:
            k0 = int(fs_rows[0])
            sim_phase = _fs_phase_of_row(eng.tables, eng.closed, eng.chan_rows[k0])
            fs_info["phase_accuracy"] = F.phase_accuracy(sim_phase, traj.phase, traj.phase_names)
            fs_info["phase_accuracy_seed"] = rows[k0].seed
        result["fs"] = fs_info
    if trace:
        result["trace"] = {"rows": {"variant": row_variant, "seed": [r.seed for r in rows]}, **tr,
                           "t_s": (traj.t_ns - traj.t_ns[0]) / 1e9,
                           "log_phase": traj.phase_labels() if traj.phase is not None else None}
    return result


def _fs_phase_of_row(tables, closed: np.ndarray, chan_row: np.ndarray) -> np.ndarray:
    """FS's phase label in every slot for one channel realisation (the ACK loop, replayed)."""
    n = len(closed)
    ack = False
    out = np.empty(n, dtype=np.int8)
    for t in range(n):
        m = int(ack != closed[t])
        out[t] = tables.phase[m, t]
        if chan_row[t] and (tables.features[m, t] & F.FEAT_G):
            ack = bool(closed[t])
    return out
