"""``gsc-replay train``: train one PPDQN policy on a dataset's training episodes and evaluate it on held-out ones.

Training and evaluation use disjoint channel seeds (training from 10 000 up,
evaluation from 0 up) and, where the dataset has several episodes of the task,
disjoint episodes (the first ``train_fraction`` of its seeds train, the rest
evaluate). Everything the run depends on is written beside its results.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies.ppdqn import (
    DQNPolicy,
    PPDQNConfig,
    TrainResult,
    save_checkpoint,
    train,
)
from gsc_replay.provenance import provenance
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.results import (
    METRICS,
    Constraint,
    RunRecord,
    VariantSummary,
    constraint_met,
    constraint_to_json,
)
from gsc_replay.sim.metrics import mean_ci95

TRAIN_SEED_BASE = 10_000


def split_episodes(dataset: Path, task: str, train_fraction: float = 0.6) -> tuple[list[Path], list[Path]]:
    """Training and evaluation episode files of ``task`` in a dataset (disjoint where there are two or more).

    A manifest whose entries name their split gives its ``train`` and ``test`` episodes (``validation``
    episodes are neither); otherwise the first ``train_fraction`` of the seeds train and the rest evaluate.
    """
    eps = sorted((e for e in load_manifest(dataset)["episodes"] if e["task"] == task), key=lambda e: e["seed"])
    if not eps:
        raise GscError(f"dataset {dataset} has no episodes of task {task!r}")
    if all("split" in e for e in eps):
        train = [dataset / e["file"] for e in eps if e["split"] == "train"]
        test = [dataset / e["file"] for e in eps if e["split"] == "test"]
        if not train or not test:
            raise GscError(f"dataset {dataset}: task {task!r} needs episodes in both the train and the test split")
        return train, test
    files = [dataset / e["file"] for e in eps]
    if len(files) == 1:
        return files, files
    k = min(len(files) - 1, max(1, round(train_fraction * len(files))))
    return files[:k], files[k:]


def make_policy(x: Any) -> Any:
    """A fresh temporal policy from a trained network (greedy DQN) or a policy factory."""
    # torch is imported where a network is handled, not at module level: it is optional and heavy
    import torch  # noqa: PLC0415

    return DQNPolicy(x) if isinstance(x, torch.nn.Module) else x()


def evaluate_policies(eval_files: Sequence[Path], nets: Mapping[str, tuple[Any, Constraint | None]],
                      seeds: Iterable[int], replay_cfg: ReplayConfig,
                      max_slots: int | None = None) -> dict[str, VariantSummary]:
    """Replay held-out episodes with Wired, Wireless, FS and each policy (``name -> (net or factory, constraint)``).

    A value's first element is a trained network (run greedily) or a callable returning a fresh
    :class:`~gsc_replay.env.TemporalPolicy`.

    Returns:
        variant -> summary over all (episode, seed) runs: each metric's mean and 95 % interval, ``per_seed``
        records (with their episode), and for a policy ``constraint_met_fraction`` and ``constraint_met_on_mean``.
    """
    variants = ("wired", "wireless", "fs", *nets)
    runs: dict[str, list[RunRecord]] = {v: [] for v in variants}
    for f in eval_files:
        traj = load_trajectory(f).head(max_slots)
        # a log without FS's inputs: no FS row, and the policies gate the joint-angle message alone
        these = tuple(v for v in variants if v != "fs" or not traj.missing_for_fs())
        r = replay(traj, these, list(seeds), replay_cfg, policies={v: make_policy(x) for v, (x, _) in nets.items()})
        for v in these:
            runs[v].extend(RunRecord(seed=rec["seed"], metrics={k: x for k, x in rec.items() if k != "seed"},
                                     episode=f.name) for rec in r["variants"][v]["per_seed"])
    out = {}
    for v, recs in runs.items():
        if not recs:
            continue
        mean, ci95 = {}, {}
        for m in METRICS:
            st = mean_ci95([x[m] for x in recs if m in x])
            mean[m], ci95[m] = st["mean"], st["ci95"]
        c = nets[v][1] if v in nets else None
        out[v] = VariantSummary(
            mean=mean, ci95=ci95, constraint=c,
            constraint_met_fraction=None if c is None else float(np.mean([constraint_met(x, c) for x in recs])),
            constraint_met_on_mean=None if c is None else bool(constraint_met(mean, c)),
            runs=len(recs), per_seed=tuple(recs))
    return out


def final_lambdas(res: TrainResult) -> list[float]:
    """The Lagrange multipliers at the end of training, as JSON numbers."""
    return [float(x) for x in (res.lambdas if res.lambdas is not None else ())]


def train_and_save(trajs: Sequence[Any], constraint: Constraint, cfg: PPDQNConfig, replay_cfg: ReplayConfig,
                   out: Path, sidecar: Callable[[TrainResult], dict[str, Any]],
                   progress: Callable[[dict], None] | None = None) -> tuple[TrainResult, float]:
    """Train one PPDQN policy under the training channel seeds (from :data:`TRAIN_SEED_BASE` up) and write
    ``out/policy.pt`` with its sidecar (``sidecar(result)``, see :func:`~gsc_replay.policies.ppdqn.save_checkpoint`)
    and ``out/curves.json``.

    Used by ``gsc-replay train`` and by the sweep's training stage.

    Returns:
        The training result and its wall time (s).
    """
    t0 = time.perf_counter()
    res = train(trajs, constraint, cfg, replay_cfg, channel_seeds=range(TRAIN_SEED_BASE, 10**9), progress=progress)
    wall_s = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out / "policy.pt", res.net, sidecar(res))
    atomic_write(out / "curves.json", lambda f: f.write(json.dumps(res.curves, indent=2) + "\n"), binary=False)
    return res, wall_s


def run_train(task: str, constraint: Constraint, dataset: Path, out: Path, cfg: PPDQNConfig,
              replay_cfg: ReplayConfig = ReplayConfig(), eval_seeds: int = 10,
              progress: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Train, evaluate, and write ``policy.pt`` (+ ``.json`` sidecar), ``curves.json`` and ``result.json`` in ``out``.

    Returns:
        The contents of ``result.json``.
    """
    # torch is optional and heavy: imported only by the commands that train
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    train_files, eval_files = split_episodes(dataset, task)
    trajs = [load_trajectory(f) for f in train_files]

    def meta(res: TrainResult) -> dict[str, Any]:
        return {
            "task": task,
            "constraint": constraint_to_json(constraint),
            "config": cfg.as_dict(),
            "replay_config": replay_cfg.as_dict(),
            "train_episodes": [f.name for f in train_files],
            "train_channel_seeds": f"{TRAIN_SEED_BASE}..{TRAIN_SEED_BASE + cfg.episodes * cfg.parallel - 1}",
            "final_lambdas": final_lambdas(res),
            "selection": res.selection,
            **provenance(),
        }

    res, train_s = train_and_save(trajs, constraint, cfg, replay_cfg, out, meta, progress)
    t1 = time.perf_counter()
    evaluation = evaluate_policies(eval_files, {"fs_ppdqn": (res.net, constraint)}, range(eval_seeds), replay_cfg)
    result = {**meta(res), "eval_episodes": [f.name for f in eval_files], "eval_channel_seeds": list(range(eval_seeds)),
              "disjoint_episodes": set(train_files).isdisjoint(eval_files),
              "train_wall_s": train_s, "eval_wall_s": time.perf_counter() - t1,
              "evaluation": {v: s.to_json() for v, s in evaluation.items()}}
    atomic_write(out / "result.json", lambda f: f.write(json.dumps(result, indent=2, default=float) + "\n"),
                 binary=False)
    return result
