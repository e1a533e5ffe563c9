"""``gsc-replay train``: train one PPDQN policy on a dataset's training episodes and evaluate it on held-out ones.

Training and evaluation use disjoint channel seeds (training from 10 000 up,
evaluation from 0 up) and, where the dataset has several episodes of the task,
disjoint episodes (the first ``train_fraction`` of its seeds train, the rest
evaluate). Everything the run depends on is written beside its results.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from gsc_replay import __version__
from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.results import METRICS, Constraint, constraint_met
from gsc_replay.policies.ppdqn import DQNPolicy, PPDQNConfig, save_checkpoint, train
from gsc_replay.provenance import git_revision, package_versions
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.logs.trajectory import load_trajectory

TRAIN_SEED_BASE = 10_000


def split_episodes(dataset: Path, task: str, train_fraction: float = 0.6) -> tuple[list[Path], list[Path]]:
    """Training and evaluation episode files of ``task`` in a dataset (disjoint where there are two or more)."""
    eps = sorted((e for e in load_manifest(dataset)["episodes"] if e["task"] == task), key=lambda e: e["seed"])
    if not eps:
        raise GscError(f"dataset {dataset} has no episodes of task {task!r}")
    files = [dataset / e["file"] for e in eps]
    if len(files) == 1:
        return files, files
    k = min(len(files) - 1, max(1, int(round(train_fraction * len(files)))))
    return files[:k], files[k:]


def make_policy(x):
    """A fresh temporal policy from a trained network (greedy DQN) or a policy factory."""
    import torch  # noqa: PLC0415

    return DQNPolicy(x) if isinstance(x, torch.nn.Module) else x()


def evaluate_policies(eval_files, nets: dict, seeds, replay_cfg: ReplayConfig, max_slots: int | None = None) -> dict:
    """Replay held-out episodes with Wired, Wireless, FS and each policy (``name -> (net or factory, constraint)``).

    A value's first element is a trained network (run greedily) or a callable returning a fresh
    :class:`~gsc_replay.env.TemporalPolicy`.

    Returns:
        variant -> summary over all (episode, seed) runs: each metric's mean and 95 % interval, ``per_seed``
        records (with their episode), and for a policy ``constraint_met_fraction`` and ``constraint_met_on_mean``.
    """
    from gsc_replay.sim.metrics import mean_ci95  # noqa: PLC0415

    variants = ("wired", "wireless", "fs") + tuple(nets)
    runs = {v: [] for v in variants}
    for f in eval_files:
        traj = load_trajectory(f).head(max_slots)
        # a log without FS's inputs: no FS row, and the policies gate the joint-angle message alone
        these = tuple(v for v in variants if v != "fs" or not traj.missing_for_fs())
        r = replay(traj, these, list(seeds), replay_cfg, policies={v: make_policy(x) for v, (x, _) in nets.items()})
        for v in these:
            runs[v].extend({"episode": f.name, **rec} for rec in r["variants"][v]["per_seed"])
    runs = {v: recs for v, recs in runs.items() if recs}
    out = {}
    for v, recs in runs.items():
        summary = {}
        for m in METRICS:
            st = mean_ci95([x[m] for x in recs if m in x])
            summary[m], summary[f"{m}_ci95"] = st["mean"], st["ci95"]
        if v in nets and nets[v][1] is not None:
            c = nets[v][1]
            summary["constraint"] = {"name": c.name, "angle_pct": c.angle_pct, "velocity_pct": c.velocity_pct}
            summary["constraint_met_fraction"] = float(np.mean([constraint_met(x, c) for x in recs]))
            summary["constraint_met_on_mean"] = bool(constraint_met(summary, c))
        summary["runs"] = len(recs)
        summary["per_seed"] = recs
        out[v] = summary
    return out


def run_train(task: str, constraint: Constraint, dataset: Path, out: Path, cfg: PPDQNConfig,
              replay_cfg: ReplayConfig = ReplayConfig(), eval_seeds: int = 10, progress=None) -> dict:
    """Train, evaluate, and write ``policy.pt`` (+ ``.json`` sidecar), ``curves.json`` and ``result.json`` in ``out``."""
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    train_files, eval_files = split_episodes(dataset, task)
    trajs = [load_trajectory(f) for f in train_files]
    t0 = time.perf_counter()
    res = train(trajs, constraint, cfg, replay_cfg, channel_seeds=range(TRAIN_SEED_BASE, 10**9), progress=progress)
    train_s = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "task": task,
        "constraint": {"name": constraint.name, "angle_pct": constraint.angle_pct, "velocity_pct": constraint.velocity_pct},
        "config": cfg.as_dict(),
        "replay_config": replay_cfg.as_dict(),
        "train_episodes": [f.name for f in train_files],
        "train_channel_seeds": f"{TRAIN_SEED_BASE}..{TRAIN_SEED_BASE + cfg.episodes * cfg.parallel - 1}",
        "final_lambdas": [float(x) for x in res.lambdas],
        "selection": res.selection,
        "gsc_replay": __version__,
        "git_revision": git_revision(),
        "packages": package_versions(),
    }
    save_checkpoint(out / "policy.pt", res.net, meta)
    atomic_write(out / "curves.json", lambda f: f.write(json.dumps(res.curves, indent=2) + "\n"), binary=False)
    t1 = time.perf_counter()
    evaluation = evaluate_policies(eval_files, {"fs_ppdqn": (res.net, constraint)}, range(eval_seeds), replay_cfg)
    result = {**meta, "eval_episodes": [f.name for f in eval_files], "eval_channel_seeds": list(range(eval_seeds)),
              "disjoint_episodes": set(train_files).isdisjoint(eval_files),
              "train_wall_s": train_s, "eval_wall_s": time.perf_counter() - t1, "evaluation": evaluation}
    atomic_write(out / "result.json", lambda f: f.write(json.dumps(result, indent=2, default=float) + "\n"), binary=False)
    return result
