"""The replay command's library side: load, replay, and write the JSON summary and the Parquet trace.

Files are written atomically (temporary name, then rename).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from gsc_replay.config import TASKS
from gsc_replay.errors import ConfigError, GscError
from gsc_replay.fsutil import atomic_write, check_outputs
from gsc_replay.loaders import json_text
from gsc_replay.logs import topics as T
from gsc_replay.logs.trajectory import TopicMap, Trajectory, check_task, load_trajectory
from gsc_replay.provenance import provenance
from gsc_replay.replay import VARIANTS, ReplayConfig, replay
from gsc_replay.sim.features import FS_PHASES
from gsc_replay.sim.twin import object_from_metadata
from gsc_replay.study import replay_mcap as RM
from gsc_replay.study.tables import replay_table


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def trace_frame(result: Mapping[str, Any], traj: Trajectory) -> pd.DataFrame:
    """The per-slot trace as a long DataFrame: one row per (variant, seed, slot)."""
    tr = result["trace"]
    rows = tr["rows"]
    n = len(tr["t_s"])
    frames = []
    log_phase = tr["log_phase"]
    fs_names = np.asarray(FS_PHASES, dtype=object)
    for k, (variant, seed) in enumerate(zip(rows["variant"], rows["seed"], strict=True)):
        frames.append(pd.DataFrame({
            "variant": variant,
            "seed": seed,
            "slot": np.arange(n),
            "t_s": tr["t_s"],
            "log_phase": log_phase if log_phase is not None else None,
            "fs_phase": fs_names[tr["fs_phase"][k]] if variant == "fs" else None,
            "bytes": tr["bytes"][k],
            "features": tr["features"][k],
            "delivered": tr["delivered"][k],
            "e_q": tr["e_q"][k],
            "e_dq": tr["e_dq"][k],
        }))
    df = pd.concat(frames, ignore_index=True)
    df["variant"] = df["variant"].astype("category")
    return df


def run_replay_command(log: str | Path, variants: Sequence[str] | None, seeds: Sequence[int], cfg: ReplayConfig,
                       joint_topic: str | None, json_out: str | Path | None, trace_out: str | Path | None,
                       progress: Callable[..., Any] | None = None, policies: dict[str, Any] | None = None,
                       mcap_out: str | Path | None = None, mcap_seed: int | None = None,
                       head: int | None = None, warn: Callable[[str], Any] | None = None,
                       remaps: Sequence[str] = (), task: str | None = None, as_json: bool = False) -> str:
    """Everything ``gsc-replay replay`` does; returns the text it prints (``as_json``: the results as JSON, the
    notes told to ``warn``).

    With ``mcap_out``, also writes the replay file of :mod:`gsc_replay.study.replay_mcap` for the twins of
    channel seed ``mcap_seed`` (default: the first of ``seeds``, which must hold it); ``head`` keeps the
    first slots of the log only; ``warn`` is told (one line) of the log's topics the replay file leaves out.
    ``remaps`` (``TOPIC=LOG_TOPIC``) say where the log keeps the inputs (:meth:`TopicMap.from_remaps`), ``task``
    which task a log whose metadata does not name one records.
    """
    # before any work: the remaps and the task well-formed, an output that does not destroy the log nor another
    # output and is writable
    topics = _replay_topics(remaps, joint_topic, cfg, mcap_out)
    check_task(task)
    check_outputs([log], [json_out, trace_out, mcap_out])
    seeds = [int(x) for x in seeds]
    mcap_seed = _checked_mcap_seed(seeds, mcap_out, mcap_seed)
    traj = load_trajectory(log, topics, task=task).head(head)
    log_topics, log_meta, skipped = (RM.read_log_topics(log, int(traj.t_ns[-1])) if mcap_out is not None
                                     else (None, {}, {}))
    notes = list(traj.source.get("warnings", []))
    variants = _variants_to_run(variants, traj, notes)
    _check_fs_task(traj, variants, policies, log)
    hooks: dict[str, Any] = {}
    collector = None
    if mcap_out is not None:
        assert mcap_seed is not None  # set above
        collector, hooks = _mcap_collector(traj, cfg, mcap_seed)
    result = replay(traj, variants, seeds, cfg, trace=trace_out is not None, progress=progress, policies=policies,
                    **hooks)
    summary = _replay_summary(log, cfg, variants, seeds, result)
    text = json_text(_jsonable(summary))  # standard JSON: a NaN (no value) is null
    _write_replay_outputs(text, result, traj, json_out, trace_out)
    if collector is not None and mcap_out is not None and log_topics is not None:
        wrote = _write_replay_mcap(collector, mcap_out, log, variants, mcap_seed, summary, traj, log_topics,
                                   log_meta, skipped, warn)
        if as_json:
            _warn_all(warn, [*notes, wrote])
            return text
        return render_replay(summary, notes, json_out, trace_out) + "\n" + wrote
    if as_json:
        _warn_all(warn, notes)
        return text
    return render_replay(summary, notes, json_out, trace_out)


def _replay_topics(remaps: Sequence[str], joint_topic: str | None, cfg: ReplayConfig,
                   mcap_out: str | Path | None) -> TopicMap:
    """The topics to read the log by (the remaps; the --urdf robot's joint names); refuses --mcap-out with --urdf."""
    topics = TopicMap.from_remaps(remaps, joint_topic)
    desc = cfg.robot_description()
    if desc is not None:  # the log's joints named as the --urdf robot's
        topics = replace(topics, joint_names=desc.joint_names)
        if mcap_out is not None:
            raise ConfigError("--mcap-out draws the Panda's twins (its meshes and joint frames); it does not draw "
                              "a --urdf robot: leave one of them out")
    return topics


def _checked_mcap_seed(seeds: Sequence[int], mcap_out: str | Path | None, mcap_seed: int | None) -> int | None:
    """The replay file's channel seed (``mcap_seed`` as given without ``mcap_out``), refused if not in ``seeds``."""
    if mcap_out is not None:
        mcap_seed = seeds[0] if mcap_seed is None else int(mcap_seed)
        if mcap_seed not in seeds:
            raise GscError(f"--mcap-seed {mcap_seed} is not one of the replayed --seeds; add it to --seeds")
    return mcap_seed


def _variants_to_run(variants: Sequence[str] | None, traj: Trajectory, notes: list[str]) -> Sequence[str]:
    """The variants to replay: as given, else all the log allows (a note added to ``notes`` if FS is left out)."""
    if variants is None:
        variants = list(VARIANTS)
        if traj.missing_for_fs():
            variants.remove("fs")
            notes.append(f"FS needs {', '.join(traj.missing_for_fs())}, which this log lacks: ran Wired and "
                         f"Wireless on joint angles alone (28-byte messages); a log that keeps them under other "
                         f"names replays with --remap (docs/own-bags.md).")
    return variants


def _check_fs_task(traj: Trajectory, variants: Sequence[str], policies: dict[str, Any] | None,
                   log: str | Path) -> None:
    """Refuse to run FS (the fs variant or a policy's gate) on a log whose task is unknown."""
    if (traj.task is None and not traj.missing_for_fs()
            and any(v == "fs" or v in (policies or {}) for v in variants)):
        raise ConfigError(f"FS needs the task, which {Path(log).name} does not name: give --task "
                          f"({', '.join(TASKS)}), or run --variant wired,wireless")


def _mcap_collector(traj: Trajectory, cfg: ReplayConfig, mcap_seed: int) -> tuple[RM.McapCollector, dict[str, Any]]:
    """The replay file's collector of the twins of channel seed ``mcap_seed``, and the replay hooks that feed it."""
    obj = object_from_metadata(traj.metadata if not traj.missing_for_fs() else {})  # as ReplayEnv decides
    have_obj = obj.kind != "none" and traj.object_position is not None and cfg.twin.object_model
    collector = RM.McapCollector(traj, have_obj)
    rec = RM.TwinRecorder(traj.n_slots, mcap_seed, traj.n_slots, collector.on_block)
    return collector, {"on_start": rec.on_start, "on_slot": rec.on_slot}


def _replay_summary(log: str | Path, cfg: ReplayConfig, variants: Sequence[str], seeds: list[int],
                    result: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON summary of a replay: the log, the settings, the results and the provenance."""
    return {
        "log": str(log),
        "config": {**cfg.as_dict(), "variants": list(variants), "seeds": seeds},
        "variants": result["variants"],
        "channel": result["channel"],
        "fs": result["fs"],
        "trajectory": result["trajectory"],
        "n_slots": result["n_slots"],
        "message_bytes": result["message_bytes"],
        "joints_only": result["joints_only"],
        "error_reference": result["error_reference"],
        "provenance": provenance(),
    }


def _write_replay_outputs(text: str, result: Mapping[str, Any], traj: Trajectory, json_out: str | Path | None,
                          trace_out: str | Path | None) -> None:
    """Write the JSON summary ``text`` to ``json_out`` and the per-slot trace to ``trace_out`` (each if given)."""
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write(json_out, lambda f: f.write(text + "\n"), binary=False)
    if trace_out is not None:
        Path(trace_out).parent.mkdir(parents=True, exist_ok=True)
        df = trace_frame(result, traj)
        atomic_write(trace_out, lambda f: df.to_parquet(f, index=False))


def _write_replay_mcap(collector: RM.McapCollector, mcap_out: str | Path, log: str | Path, variants: Sequence[str],
                       mcap_seed: int | None, summary: Mapping[str, Any], traj: Trajectory,
                       log_topics: Mapping[str, RM.LogTopic], log_meta: Mapping[str, Mapping[str, str]],
                       skipped: Mapping[str, str], warn: Callable[[str], Any] | None) -> str:
    """Write the replay file (the log's topics and the collected twins); returns the line that says so."""
    Path(mcap_out).parent.mkdir(parents=True, exist_ok=True)
    meta = {**log_meta, T.REPLAY_METADATA_NAME: RM.replay_metadata(log, list(variants), int(mcap_seed or 0),
                                                   summary["config"], traj.n_slots)}
    collector.write(mcap_out, log_topics, meta)
    if skipped and warn is not None:
        warn(RM.skipped_note(skipped))
    return (f"wrote {mcap_out} (the log's topics and the twins of channel seed {mcap_seed}: "
            f"{', '.join(collector.variants)})")


def _warn_all(warn: Callable[[str], Any] | None, notes: Sequence[str]) -> None:
    """The notes the table would show, told to ``warn`` (stderr) when stdout carries JSON."""
    for n in notes:
        if warn is not None:
            warn(n)


def render_replay(s: Mapping[str, Any], notes: Sequence[str], json_out: str | Path | None,
                  trace_out: str | Path | None) -> str:
    tr = s["trajectory"]
    seeds = s["config"]["seeds"]
    lines = [f"{s['log']}: {s['n_slots']} slots ({s['n_slots'] / 1000:.3f} s), "
             f"{len(seeds)} channel seed{'s' if len(seeds) != 1 else ''} ({seeds[0]}..{seeds[-1]}); "
             f"message {s['message_bytes']} B; mean ± 95% interval over seeds"]
    if tr.get("resampled"):
        lines.append(f"  resampled onto 1 ms slots from a median step of {tr['median_step_ms']:.3f} ms "
                     f"({tr['method']}); {len(tr['gaps'])} gap(s)"
                     + (f", largest {max(g['length_ms'] for g in tr['gaps']):.1f} ms" if tr["gaps"] else ""))
    if tr.get("remapped"):
        lines.append("  topics read: " + ", ".join(f"{ours} from {theirs}" for ours, theirs in tr["remapped"].items()))
    if tr.get("task_from") == "given":
        lines.append(f"  task {tr['task']} (given; the log does not name it)")
    if tr.get("duplicates_dropped"):
        lines.append(f"  dropped {tr['duplicates_dropped']} message(s) with a duplicate timestamp")
    ref = s.get("error_reference")
    if ref is not None:
        lines.append("  errors against " + {"truth": f"the truth ({tr.get('truth_topic')})",
                                            "smoothed": "the smoothed readings (the log has no truth topic)",
                                            "readings": "the readings"}.get(ref, ref))
    lines.extend(f"  note: {n}" for n in notes)
    lines.append("")
    lines.append(replay_table(s["variants"]))
    ch = s["channel"]
    lines.append("")
    lines.append(f"channel: mean SNR {ch['mean_snr_db']:.2f} dB; "
                 f"loss probability analytic {ch['analytic_loss_probability']:.4%}, "
                 f"measured {ch['measured_loss_rate']:.4%} over {ch['slots_drawn']} slots")
    if s["fs"] is not None:
        fs = s["variants"].get("fs")  # FS ran under a policy's gate even when the fs variant itself was not asked for
        th = s["fs"]["thresholds"]
        lines.append(f"FS: v_th {th['v_th_m_s']:.4g} m/s, rho1 {th['rho1_n']:.4g} N, "
                     f"rho2 {th['rho2_n_per_slot']:.4g} N/slot"
                     + (f"; anomalies (full message sent) {fs.get('fs_anomalies', 0):.2f} per run" if fs else ""))
        if "phase_accuracy" in s["fs"]:
            lines.append(f"FS phase accuracy against the log's labels: {s['fs']['phase_accuracy']['accuracy']:.1%} "
                         f"(seed {s['fs']['phase_accuracy_seed']})")
    if "wired" in s["variants"] and "mean_object_error_m" in s["variants"]["wired"]:
        lines.append("object position error (m): " + ", ".join(
            f"{k} {v['mean_object_error_m']:.4f}" for k, v in s["variants"].items()))
    if json_out:
        lines.append(f"wrote {json_out}")
    if trace_out:
        lines.append(f"wrote {trace_out}")
    return "\n".join(lines)
