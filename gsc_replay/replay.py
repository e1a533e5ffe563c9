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

from . import features as F
from .channel import ChannelConfig, simulate_channel
from .errors import ConfigError
from .features import FSConfig
from .metrics import error_scales, mean_ci95
from .trajectory import Trajectory
from .twin import TwinBatch, TwinConfig, object_from_metadata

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

    def as_dict(self) -> dict:
        return {"channel": self.channel.as_dict(), "fs": asdict(self.fs), "twin": self.twin.as_dict(),
                "threads": self.threads}


@dataclass
class _Rows:
    variant: list[str]
    seed: list[int]
    seed_index: np.ndarray
    wired: np.ndarray
    is_fs: np.ndarray


def _rows(variants, seeds) -> _Rows:
    v, s, si = [], [], []
    for var in variants:
        # Wired has no channel: one row stands for every seed.
        for k, seed in enumerate(seeds[:1] if var == "wired" else seeds):
            v.append(var)
            s.append(int(seed))
            si.append(k)
    v_arr = np.array(v)
    return _Rows(v, s, np.array(si), v_arr == "wired", v_arr == "fs")


def replay(traj: Trajectory, variants=VARIANTS, seeds=tuple(range(10)), cfg: ReplayConfig = ReplayConfig(),
           trace: bool = False, progress=None) -> dict:
    """Replay ``traj`` through each variant under each channel seed.

    Args:
        traj: the log on the slot grid.
        variants: any of ``wired``, ``wireless``, ``fs``.
        seeds: channel seeds (one channel realisation each, shared by all variants).
        cfg: channel, FS and twin settings.
        trace: also return per-slot arrays (for plots and ``--trace-out``).
        progress: called as ``progress(done_slots, total_slots)``.

    Returns:
        A dict with ``variants`` (per-variant summaries with ``per_seed`` lists),
        ``channel``, ``fs``, ``log`` and, with ``trace``, ``trace``.

    Raises:
        ConfigError: an unknown variant, no seeds, or FS on a log without its inputs.
    """
    variants = tuple(dict.fromkeys(variants))
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"unknown variant {unknown[0]!r}; variants: {', '.join(VARIANTS)}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("no channel seeds given; give at least one")
    missing = traj.missing_for_fs()
    if "fs" in variants and missing:
        raise ConfigError(f"FS needs {', '.join(missing)} topics, which this log lacks; run --variant wired,wireless")
    if "fs" in variants and traj.task not in ("pick_place", "pick_toss", "push_pull"):
        raise ConfigError("FS needs the task (pick_place, pick_toss or push_pull); this log does not say which")
    joints_only = bool(missing)
    full_bits = F.FEAT_Q if joints_only else F.FEAT_FULL
    full_bytes = int(F.FEATURE_BYTES[full_bits])

    rows = _rows(variants, seeds)
    R = len(rows.variant)
    n = traj.n_slots
    dt = 1e-3
    chan = simulate_channel(cfg.channel, n, seeds)  # (S, T)

    thresholds = cfg.fs.resolved(traj.metadata)
    tables = None
    if "fs" in variants:
        tables = F.fs_tables(traj.task, F.fs_inputs(traj, dt), thresholds)
    obj = object_from_metadata(traj.metadata) if not joints_only else object_from_metadata({})
    twin = TwinBatch(R, traj.q[0], traj.dq[0], cfg.twin, obj, thresholds["rho1_n"], cfg.threads, dt)

    q_rng, v_rng = error_scales()
    closed = traj.gripper_closed if traj.gripper_closed is not None else np.zeros(n, dtype=bool)
    fnorm = np.linalg.norm(traj.force, axis=1) if traj.force is not None else np.zeros(n)
    ack_gripper = np.zeros(R, dtype=bool)  # the sender's copy of the twin's gripper state, kept by ACKs
    fs_rows = np.flatnonzero(rows.is_fs)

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
    chan_rows = np.where(rows.wired[:, None], True, chan[rows.seed_index])  # (R, T)
    have_obj = obj.kind != "none" and traj.object_position is not None and cfg.twin.object_model
    report_every = max(1, n // 100)

    for t in range(n):
        feats = np.full(R, full_bits, dtype=np.int8)
        if tables is not None and fs_rows.size:
            mismatch = (ack_gripper[fs_rows] != closed[t]).astype(np.intp)
            feats[fs_rows] = tables.features[mismatch, t]
            ph = tables.phase[mismatch, t]
            fs_phase_hist[fs_rows, ph] += 1
            anomalies[fs_rows] += ph == F.FS_PHASES.index("anomaly")
            if trace:
                tr["fs_phase"][fs_rows, t] = ph
        sent = feats != 0
        delivered = sent & chan_rows[:, t]
        nbytes = F.FEATURE_BYTES[feats]
        bytes_sent += nbytes
        sent_count += sent
        deliv_count += delivered
        got_g = delivered & ((feats & F.FEAT_G) != 0)
        ack_gripper[got_g] = closed[t]
        twin.receive(t * dt, delivered & ((feats & F.FEAT_Q) != 0), traj.q[t], got_g, bool(closed[t]),
                     delivered & ((feats & F.FEAT_F) != 0), float(fnorm[t]))
        twin.step(t * dt)
        e_q = (np.abs(traj.q[t][:, None] - twin.q) / q_rng[:, None]).mean(axis=0)
        e_dq = (np.abs(traj.dq[t][:, None] - twin.v) / v_rng[:, None]).mean(axis=0)
        sum_eq += e_q
        sum_edq += e_dq
        if have_obj:
            sum_obj += np.linalg.norm(twin.obj_pos - traj.object_position[t], axis=1)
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
    if have_obj:
        per_row["mean_object_error_m"] = sum_obj / n
    wireless_full = full_bytes * n
    out_variants = {}
    wl = {s: k for k, (v, s) in enumerate(zip(rows.variant, rows.seed)) if v == "wireless"}
    for var in variants:
        idx = [k for k, v in enumerate(rows.variant) if v == var]
        per_seed = []
        for s in seeds:
            k = idx[0] if var == "wired" else idx[seeds.index(s)]
            rec = {"seed": s, **{m: float(a[k]) for m, a in per_row.items()}}
            rec["load_reduction_pct"] = 100.0 * (1 - rec["cumulative_load_bytes"] / wireless_full)
            if s in wl:
                w = wl[s]
                rec["angle_error_increase_pct"] = 100.0 * (rec["mean_angle_error"] - per_row["mean_angle_error"][w])
                rec["velocity_error_increase_pct"] = 100.0 * (rec["mean_velocity_error"] - per_row["mean_velocity_error"][w])
            if var == "fs":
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
        if var == "fs":
            hist = fs_phase_hist[idx].sum(axis=0)
            summary["fs_phase_share"] = {F.FS_PHASES[i]: float(hist[i]) / hist.sum() for i in range(len(hist)) if hist[i]}
        out_variants[var] = summary

    result = {
        "log": traj.source.get("path"),
        "n_slots": n,
        "duration_s": n * dt,
        "joints_only": joints_only,
        "message_bytes": full_bytes,
        "variants": out_variants,
        "channel": {
            "analytic_loss_probability": cfg.channel.loss_probability(),
            "mean_snr_db": cfg.channel.mean_snr_db,
            "measured_loss_rate": float(1 - chan.mean()),
            "slots_drawn": int(chan.size),
        },
        "fs": None,
        "trajectory": {k: v for k, v in traj.source.items()},
    }
    if tables is not None:
        fs_info = {"thresholds": thresholds}
        if traj.phase is not None:
            k0 = int(fs_rows[0])
            sim_phase = _fs_phase_of_row(tables, closed, chan_rows[k0])
            fs_info["phase_accuracy"] = F.phase_accuracy(sim_phase, traj.phase, traj.phase_names)
            fs_info["phase_accuracy_seed"] = rows.seed[k0]
        result["fs"] = fs_info
    if trace:
        result["trace"] = {"rows": {"variant": rows.variant, "seed": rows.seed}, **tr,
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
