"""``replay``: a log through each transmission variant under each channel seed, summarised per variant.

The driver of :class:`gsc_replay.env.ReplayEnv`: it asks each temporal policy for its rows' send decisions
through the env's :class:`~gsc_replay.env.SenderView`, calls :meth:`~gsc_replay.env.ReplayEnv.step` once per
slot, and accumulates the per-row sums into per-seed records and per-variant summaries (mean and 95 %
interval). It holds no slot logic of its own; the env does (see its module docstring).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from gsc_replay.env import VARIANTS, ReplayConfig, ReplayEnv, RowSpec, StepResult, TemporalPolicy, TwinState, make_rows
from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import Trajectory
from gsc_replay.sim import features as F
from gsc_replay.sim.metrics import mean_ci95

__all__ = ["VARIANTS", "ReplayConfig", "replay"]


def replay(traj: Trajectory, variants: Iterable[str] = VARIANTS, seeds: Iterable[int] = tuple(range(10)),
           cfg: ReplayConfig = ReplayConfig(), trace: bool = False,
           progress: Callable[[int, int], object] | None = None,
           policies: dict[str, TemporalPolicy] | None = None,
           on_slot: Callable[[StepResult, TwinState], object] | None = None,
           on_start: Callable[[list[RowSpec]], object] | None = None) -> dict:
    """Replay ``traj`` through each variant under each channel seed.

    Args:
        traj: the log on the slot grid.
        variants: any of ``wired``, ``wireless``, ``fs``, or a name of ``policies``.
        seeds: channel seeds (one channel realisation each, shared by all variants).
        cfg: channel, FS and twin settings.
        trace: also return per-slot arrays (for plots and ``--trace-out``).
        progress: called as ``progress(done_slots, total_slots)``.
        policies: temporal policies by variant name; each gates FS's messages.
        on_slot: called after every slot with its :class:`~gsc_replay.env.StepResult` and the twins' state
            (writing a replay MCAP, streaming it live); it sees the results, it cannot change them.
        on_start: called once before the first slot with the env's rows (what the arrays' rows are).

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
    env = ReplayEnv(traj, rows, seeds, cfg)
    view = env.reset()
    R, n = env.R, env.n
    row_variant = [r.variant for r in rows]
    gated = {name: np.array([k for k, v in enumerate(row_variant) if v == name])
             for name in variants if name in policies}
    for name, prows in gated.items():
        policies[name].reset(view, prows)
    if on_start is not None:
        on_start(list(rows))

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
    fs_rows = env.fs_rows
    report_every = max(1, n // 100)
    anomaly = F.FS_PHASES.index("anomaly")
    send = np.ones(R, dtype=bool) if gated else None
    deciders = [(policies[name].decide, prows) for name, prows in gated.items()]  # looked up once

    for t in range(n):
        if send is not None:
            for decide, prows in deciders:
                send[prows] = decide(view, prows)
        res = env.step(send)
        if on_slot is not None:
            on_slot(res, env.twin_state())
        if fs_rows.size:
            ph = res.fs_phase[fs_rows]
            fs_phase_hist[fs_rows, ph] += 1
            anomalies[fs_rows] += ph == anomaly
            if trace:
                tr["fs_phase"][fs_rows, t] = ph
        bytes_sent += res.nbytes
        sent_count += res.sent
        deliv_count += res.delivered
        sum_eq += res.e_q
        sum_edq += res.e_dq
        if res.obj_err is not None:
            sum_obj += res.obj_err
        if trace:
            tr["bytes"][:, t] = res.nbytes
            tr["features"][:, t] = res.features
            tr["delivered"][:, t] = res.delivered
            tr["e_q"][:, t] = res.e_q
            tr["e_dq"][:, t] = res.e_dq
        if progress is not None and (t % report_every == 0 or t == n - 1):
            progress(t + 1, n)

    per_row = {
        "cumulative_load_bytes": bytes_sent.astype(float),
        "packets_sent": sent_count.astype(float),
        "packets_delivered": deliv_count.astype(float),
        "mean_angle_error": sum_eq / n,
        "mean_velocity_error": sum_edq / n,
    }
    if env.have_obj:
        per_row["mean_object_error_m"] = sum_obj / n
    wireless_full = (env.full_bytes + env.header_bytes) * n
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
                rec["velocity_error_increase_pct"] = 100.0 * (rec["mean_velocity_error"]
                                                              - per_row["mean_velocity_error"][w])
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
            summary["fs_phase_share"] = {F.FS_PHASES[i]: float(hist[i]) / hist.sum()
                                         for i in range(len(hist)) if hist[i]}
        out_variants[var] = summary

    result: dict = {
        "log": traj.source.get("path"),
        "n_slots": n,
        "duration_s": n * env.dt,
        "joints_only": env.joints_only,
        "message_bytes": env.full_bytes,
        "variants": out_variants,
        "channel": {
            "analytic_loss_probability": cfg.channel.loss_probability(),
            "mean_snr_db": cfg.channel.mean_snr_db,
            "measured_loss_rate": float(1 - env.chan.mean()),
            "slots_drawn": int(env.chan.size),
        },
        "fs": None,
        "trajectory": dict(traj.source),
    }
    if env.tables is not None:
        fs_info: dict = {"thresholds": env.thresholds}
        if traj.phase is not None:
            k0 = int(fs_rows[0])
            sim_phase = env.fs_phase_of_row(k0)
            fs_info["phase_accuracy"] = F.phase_accuracy(sim_phase, traj.phase, traj.phase_names)
            fs_info["phase_accuracy_seed"] = rows[k0].seed
        result["fs"] = fs_info
    if trace:
        result["trace"] = {"rows": {"variant": row_variant, "seed": [r.seed for r in rows]}, **tr,
                           "t_s": (traj.t_ns - traj.t_ns[0]) / 1e9,
                           "log_phase": traj.phase_labels() if traj.phase is not None else None}
    return result
