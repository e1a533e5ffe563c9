"""``replay``: a log through each transmission variant under each channel seed, summarised per variant.

The driver of :class:`gsc_replay.env.ReplayEnv`: it asks each temporal policy for its rows' send decisions
through the env's :class:`~gsc_replay.env.SenderView`, calls :meth:`~gsc_replay.env.ReplayEnv.step` once per
slot, and accumulates the per-row sums into per-seed records and per-variant summaries (mean and 95 %
interval). It holds no slot logic of its own; the env does (see its module docstring).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from gsc_replay.env import (
    VARIANTS,
    ReplayConfig,
    ReplayEnv,
    RowSpec,
    SenderView,
    StepResult,
    TemporalPolicy,
    TwinState,
    make_rows,
)
from gsc_replay.errors import ConfigError
from gsc_replay.logs.trajectory import Trajectory
from gsc_replay.sim import features as F
from gsc_replay.sim.metrics import mean_ci95
from gsc_replay.sim.twin import TwinBatch

__all__ = ["VARIANTS", "ReplayConfig", "replay", "replay_episodes"]


def _put(send: np.ndarray, rows: np.ndarray, decision: np.ndarray) -> np.ndarray:
    """``send`` with a policy's decisions for ``rows`` in it: a bool send mask while every policy decides by one,
    the env's action codes (``int8``; True is :data:`~gsc_replay.env.ACTION_FS`) from the first one that returns
    codes on."""
    if send.dtype == np.bool_ and np.asarray(decision).dtype != np.bool_:
        send = send.astype(np.int8)
    send[rows] = decision
    return send


def _per_seed_records(env: ReplayEnv, rows: list[RowSpec], variants: tuple[str, ...], seeds: list[int],
                      bytes_sent: np.ndarray, sent_count: np.ndarray, deliv_count: np.ndarray, sum_eq: np.ndarray,
                      sum_edq: np.ndarray, sum_obj: np.ndarray, anomalies: np.ndarray) -> dict[str, list[dict]]:
    """Each variant's per-seed records (``replay()``'s ``per_seed``) from the per-row sums over the env's slots."""
    n = env.n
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
    row_variant = [r.variant for r in rows]
    wl = {r.seed: k for k, r in enumerate(rows) if r.variant == "wireless"}
    out = {}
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
        out[var] = per_seed
    return out


def _start(traj: Trajectory, variants: tuple[str, ...], seeds: Iterable[int], cfg: ReplayConfig,
           policies: dict[str, TemporalPolicy]) -> tuple[list[int], list[RowSpec], ReplayEnv, SenderView,
                                                         dict[str, np.ndarray]]:
    """Check the variants and seeds, build the env's rows and reset it and the policies: the seeds as ints, the
    rows, the env, its first view and each policy's rows."""
    unknown = [v for v in variants if v not in VARIANTS and v not in policies]
    if unknown:
        raise ConfigError(f"unknown variant {unknown[0]!r}; variants: {', '.join(VARIANTS + tuple(policies))}")
    ss = [int(s) for s in seeds]
    if not ss:
        raise ConfigError("no channel seeds given; give at least one")
    rows = make_rows(variants, ss, policies)
    env = ReplayEnv(traj, rows, ss, cfg)
    view = env.reset()
    gated = {name: np.array([k for k, r in enumerate(rows) if r.variant == name])
             for name in variants if name in policies}
    for name, prows in gated.items():
        policies[name].reset(view, prows)
    return ss, rows, env, view, gated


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
    seeds, rows, env, view, gated = _start(traj, variants, seeds, cfg, policies)
    R, n = env.R, env.n
    row_variant = [r.variant for r in rows]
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
                send = _put(send, prows, decide(view, prows))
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

    records = _per_seed_records(env, rows, variants, seeds, bytes_sent, sent_count, deliv_count, sum_eq, sum_edq,
                                sum_obj, anomalies)
    out_variants = {}
    for var in variants:
        idx = [k for k, v in enumerate(row_variant) if v == var]
        per_seed = records[var]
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
        "error_reference": env.reference.name,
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


def _bound(policy: TemporalPolicy, rows: np.ndarray) -> Callable[[SenderView], np.ndarray]:
    """``policy.decide`` for its rows."""
    decide = policy.decide

    def call(view: SenderView) -> np.ndarray:
        return decide(view, rows)
    return call


def _deciders(policies: dict[str, TemporalPolicy], gated: dict[str, np.ndarray]
              ) -> list[tuple[Callable[[SenderView], np.ndarray], np.ndarray]]:
    """Each policy's decision call in a slot and the rows it decides for, in order; the members of one shared
    decider (a policy's ``shared_decider``, e.g. the networks of a DQN bank, with its ``decide_all`` and
    ``all_rows``) as one call for all their rows, when every member is here with the rows it was reset with."""
    out: list[tuple[Callable[[SenderView], np.ndarray], np.ndarray]] = []
    shared: dict[int, list] = {}
    for name, prows in gated.items():
        owner = getattr(policies[name], "shared_decider", None)
        if owner is None:
            out.append((_bound(policies[name], prows), prows))
            continue
        shared.setdefault(id(owner), [owner, []])[1].append((name, prows))
    for owner, members in shared.values():
        if len(members) == len(owner.members) and np.array_equal(np.concatenate([r for _, r in members]),
                                                                  owner.all_rows):
            out.append((owner.decide_all, owner.all_rows))
        else:
            out.extend((_bound(policies[n], r), r) for n, r in members)
    return out


EPISODES_TOGETHER = 8
"""Episodes :func:`replay_episodes` runs side by side at most (more run in groups of this many)."""


@dataclass
class _Episode:
    """One episode of :func:`replay_episodes`: its env, view, rows, policies' deciders and per-row sums."""

    env: ReplayEnv
    view: SenderView
    rows: list[RowSpec]
    seeds: list[int]
    deciders: list[tuple[Callable[[SenderView], np.ndarray], np.ndarray]]
    send: np.ndarray | None
    sums: list[np.ndarray]
    """bytes sent, packets sent, packets delivered, angle and velocity errors, object errors, FS anomalies."""


def replay_episodes(trajs: Sequence[Trajectory], variants: Iterable[str], seeds: Sequence[Sequence[int]],
                    cfg: ReplayConfig, policies: Sequence[dict[str, TemporalPolicy]]) -> list[dict[str, list[dict]]]:
    """The per-seed records of ``replay(trajs[i], variants, seeds[i], cfg, policies=policies[i])`` for every
    episode i (``["variants"][variant]["per_seed"]`` of each), the same numbers, with the episodes run side by
    side: one :class:`~gsc_replay.sim.twin.TwinBatch` steps the twins of all of them in each slot (every
    computation of a slot is per twin), so the per-slot cost of the twins is paid once for all the episodes.

    The longest episode's twins come first in the batch; once an episode has ended, its twins (the batch's
    last) are dropped from it and no longer stepped. With a lossy downlink (the sender's copies of the twins),
    one episode, or an episode of one row, the episodes run one by one through :func:`replay`.
    """
    variants = tuple(dict.fromkeys(variants))
    if len(trajs) != len(seeds) or len(trajs) != len(policies):
        raise ConfigError("replay_episodes needs one seed list and one policy dict per episode")
    if len(trajs) > EPISODES_TOGETHER:  # in groups: every episode's env is in memory while its group runs
        return [rec for k in range(0, len(trajs), EPISODES_TOGETHER)
                for rec in replay_episodes(trajs[k:k + EPISODES_TOGETHER], variants, seeds[k:k + EPISODES_TOGETHER],
                                           cfg, policies[k:k + EPISODES_TOGETHER])]
    # one row alone steps by Pinocchio's serial calls (see TwinBatch.step): such an episode runs on its own too
    lone = any(len(make_rows(variants, [int(x) for x in ss], p)) == 1 for ss, p in zip(seeds, policies, strict=True))
    if cfg.channel.ack_loss > 0 or len(trajs) < 2 or lone:
        return [{v: x["per_seed"] for v, x in replay(t, variants, s, cfg, policies=p)["variants"].items()}
                for t, s, p in zip(trajs, seeds, policies, strict=True)]
    eps: list[_Episode] = []
    for traj, seeds_in, pols in zip(trajs, seeds, policies, strict=True):
        ss, rows, env, view, gated = _start(traj, variants, seeds_in, cfg, pols)
        R = env.R
        eps.append(_Episode(env, view, rows, ss, _deciders(pols, gated),
                            np.ones(R, dtype=bool) if gated else None,
                            [np.zeros(R, dtype=np.int64), np.zeros(R, dtype=np.int64), np.zeros(R, dtype=np.int64),
                             np.zeros(R), np.zeros(R), np.zeros(R), np.zeros(R, dtype=np.int64)]))
    # the longest episode first: those that end are the batch's last twins, which then stop being stepped
    run = sorted(eps, key=lambda e: -e.env.n)
    twin = TwinBatch.stack([e.env.twin for e in run])
    bounds = [0]
    for e in run:
        e.env._share_twin(twin, bounds[-1])  # the policies that read the twins (predicted errors) read these
        bounds.append(bounds[-1] + e.env.R)
    anomaly = F.FS_PHASES.index("anomaly")
    dt = run[0].env.dt
    n_live = len(run)
    for t in range(run[0].env.n):
        while t >= run[n_live - 1].env.n:
            n_live -= 1
        n_all = bounds[n_live]
        if twin.n > n_all:
            twin.keep_first(n_all)
        live = list(enumerate(run[:n_live]))
        # what every twin receives in the slot
        no_rows = np.zeros(n_all, dtype=bool)
        rows_q, rows_g, rows_f, closed_all = no_rows, no_rows.copy(), no_rows.copy(), no_rows.copy()
        q_all = np.zeros((n_all, 7))
        fnorm_all = np.zeros(n_all)
        rxs = []
        for k, e in live:
            if e.send is not None:
                for decide, prows in e.deciders:
                    e.send = _put(e.send, prows, decide(e.view))
            rx = e.env._send(e.send)
            rxs.append(rx)
            a, b = bounds[k], bounds[k + 1]
            delivered, has_q, has_g, has_f = rx[2], rx[4], rx[5], rx[6]
            rows_q[a:b] = delivered & has_q
            rows_g[a:b] = delivered & has_g
            rows_f[a:b] = delivered & has_f
            q_all[a:b] = rx[8]
            closed_all[a:b] = rx[9]
            fnorm_all[a:b] = rx[10]
        twin.receive(t * dt, rows_q, q_all, rows_g, closed_all, rows_f, fnorm_all)
        twin.step(t * dt)
        for (k, e), rx in zip(live, rxs, strict=True):
            a, b = bounds[k], bounds[k + 1]
            res = e.env._finish(rx, twin.q[:, a:b], twin.v[:, a:b], twin.obj_pos[a:b])
            bytes_sent, sent_count, deliv_count, sum_eq, sum_edq, sum_obj, anomalies = e.sums
            fs_rows = e.env.fs_rows
            if fs_rows.size:
                anomalies[fs_rows] += res.fs_phase[fs_rows] == anomaly
            bytes_sent += res.nbytes
            sent_count += res.sent
            deliv_count += res.delivered
            sum_eq += res.e_q
            sum_edq += res.e_dq
            if res.obj_err is not None:
                sum_obj += res.obj_err
    return [_per_seed_records(e.env, e.rows, variants, e.seeds, *e.sums) for e in eps]
