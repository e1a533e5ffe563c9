"""``gsc-replay train``: train one PPDQN policy on a dataset's training episodes and evaluate it on held-out ones.

Training and evaluation use disjoint channel seeds (training from 10 000 up,
evaluation from 0 up) and, where the dataset has several episodes of the task,
disjoint episodes (the first ``train_fraction`` of its seeds train, the rest
evaluate). Everything the run depends on is written beside its results.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.loaders import json_text
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import Trajectory, load_trajectory
from gsc_replay.policies.ppdqn import (
    DQNPolicy,
    PPDQNConfig,
    TrainResult,
    save_checkpoint,
    train,
)
from gsc_replay.provenance import provenance
from gsc_replay.replay import EPISODES_TOGETHER, ReplayConfig, replay, replay_episodes
from gsc_replay.results import (
    EPISODE_SEED_STRIDE,
    MEET_SHARE,
    METRICS,
    Constraint,
    Paired,
    RunRecord,
    SeedSummary,
    VariantSummary,
    constraint_met,
    constraint_to_json,
)
from gsc_replay.sim.metrics import clustered_mean_ci95, mean_ci95
from gsc_replay.study.stats import Interval, cell_matrix, two_way

TRAIN_SEED_BASE = 10_000
"""Training channel seeds of training seed j run from TRAIN_SEED_BASE + j x TRAIN_SEED_STRIDE up."""
TRAIN_SEED_STRIDE = 1_000
TUNE_SEED_BASE = 600_000
"""Channel seeds of the baselines' tuning runs (disjoint from evaluation, training and snapshot selection)."""
SEED_TAG = "#s"
"""A policy name ``<variant>#s<j>`` in :func:`evaluate_policies` is training seed j of ``<variant>``."""


@dataclass(frozen=True)
class Splits:
    """The train, validation and test episodes of one task in a dataset."""

    train: list[Path]
    validation: list[Path]
    test: list[Path]


def dataset_splits(dataset: Path, task: str, need_test: bool = True) -> Splits:
    """The named splits of ``task`` in a dataset whose manifest gives every episode's ``split``.

    Raises:
        GscError: no episodes of the task, a manifest without splits (with how to make one), or an empty train
            or validation split, or an empty test split when ``need_test``.
    """
    eps = sorted((e for e in load_manifest(dataset)["episodes"] if e["task"] == task), key=lambda e: e["seed"])
    if not eps:
        raise GscError(f"dataset {dataset} has no episodes of task {task!r}")
    if not all("split" in e for e in eps):
        raise GscError(f"dataset {dataset} names no train/validation/test split for task {task!r}; build one with "
                       "'gsc-replay dataset build --split train=0-7 --split validation=8-15 --split test=16-31'")
    parts = {k: [dataset / e["file"] for e in eps if e["split"] == k] for k in ("train", "validation", "test")}
    empty = [k for k, v in parts.items() if not v and (need_test or k != "test")]
    if empty:
        raise GscError(f"dataset {dataset}: task {task!r} has no episode in the {' and '.join(empty)} split; "
                       "a sweep needs train, validation and test episodes")
    return Splits(**parts)


def split_episodes(dataset: Path, task: str, train_fraction: float = 0.6) -> tuple[list[Path], list[Path]]:
    """Training and evaluation episode files of ``task`` in a dataset (disjoint where there are two or more).

    A manifest whose entries name their split gives its ``train`` and ``validation`` episodes (the test split is
    read only by a final sweep, :mod:`gsc_replay.study.ledger`); otherwise the first ``train_fraction`` of the
    seeds train and the rest evaluate.
    """
    eps = sorted((e for e in load_manifest(dataset)["episodes"] if e["task"] == task), key=lambda e: e["seed"])
    if not eps:
        raise GscError(f"dataset {dataset} has no episodes of task {task!r}")
    if all("split" in e for e in eps):
        train = [dataset / e["file"] for e in eps if e["split"] == "train"]
        held = [dataset / e["file"] for e in eps if e["split"] == "validation"]
        if not train or not held:
            raise GscError(f"dataset {dataset}: task {task!r} needs episodes in both the train and the validation "
                           "split (the test split is read only by 'gsc-replay sweep --final')")
        return train, held
    files = [dataset / e["file"] for e in eps]
    if len(files) == 1:
        return files, files
    k = min(len(files) - 1, max(1, round(train_fraction * len(files))))
    return files[:k], files[k:]


def validation_episodes(dataset: Path, task: str) -> list[Path]:
    """The episodes of ``task`` in the dataset's validation split (none for a manifest without splits)."""
    return [dataset / e["file"] for e in load_manifest(dataset)["episodes"]
            if e["task"] == task and e.get("split") == "validation"]


def make_policy(x: Any) -> Any:
    """A fresh temporal policy from a trained network (greedy DQN) or a policy factory."""
    # torch is imported where a network is handled, not at module level: it is optional and heavy
    import torch  # noqa: PLC0415

    return DQNPolicy(x) if isinstance(x, torch.nn.Module) else x()


EVAL_EPISODES_TOGETHER = EPISODES_TOGETHER
"""Held-out episodes :func:`evaluate_policies` loads and replays side by side at most (their logs and envs in memory
at once)."""


def evaluate_policies(eval_files: Sequence[Path], nets: Mapping[str, tuple[Any, Constraint | None]],
                      seeds: Iterable[int], replay_cfg: ReplayConfig,
                      max_slots: int | None = None, stages: Mapping[str, str] | None = None,
                      episode_offsets: bool = True,
                      load: Callable[[Path], Trajectory] | None = None) -> dict[str, VariantSummary]:
    """Replay held-out episodes with Wired, Wireless, FS and each policy (``name -> (net or factory, constraint)``).

    A value's first element is a trained network (run greedily) or a callable returning a fresh
    :class:`~gsc_replay.env.TemporalPolicy`. Names ``<variant>#s<j>`` are training seed j of one variant: their
    runs are summarised together (see :func:`summarise`); ``stages`` names each one's training stage.

    The k-th episode runs channel seed s as s + k x :data:`~gsc_replay.results.EPISODE_SEED_STRIDE`
    (``episode_offsets``), so that every (episode, seed) pair has its own channel realisation. ``load`` reads an
    episode (default :func:`~gsc_replay.logs.trajectory.load_trajectory` with the toolkit's topics; a robot's bag
    needs its task and topic map).

    Returns:
        variant -> summary over all (episode, seed) runs: each metric's mean and 95 % interval (clustered by
        episode; across training seeds for a variant of several), ``per_seed`` records (with their episode and
        training seed), and for a policy ``constraint_met_fraction`` and ``constraint_met_on_mean``.
    """
    variants = ("wired", "wireless", "fs", *nets)
    runs: dict[str, list[RunRecord]] = {v: [] for v in variants}
    seeds = list(seeds)
    for k0 in range(0, len(eval_files), EVAL_EPISODES_TOGETHER):
        files = eval_files[k0:k0 + EVAL_EPISODES_TOGETHER]
        trajs = [(load or load_trajectory)(f).head(max_slots) for f in files]
        # a log without FS's inputs: no FS row, and the policies gate the joint-angle message alone
        these_of = [tuple(v for v in variants if v != "fs" or not traj.missing_for_fs()) for traj in trajs]
        seeds_of = [[s + (k * EPISODE_SEED_STRIDE if episode_offsets else 0) for s in seeds]
                    for k in range(k0, k0 + len(trajs))]
        pols = [{v: make_policy(x) for v, (x, _) in nets.items()} for _ in trajs]
        if len(set(these_of)) == 1:  # the episodes side by side (replay()'s records, one twin batch for all)
            per_episode = replay_episodes(trajs, these_of[0], seeds_of, replay_cfg, pols)
        else:
            per_episode = [{v: x["per_seed"] for v, x in replay(t, th, ss, replay_cfg, policies=p)["variants"].items()}
                           for t, th, ss, p in zip(trajs, these_of, seeds_of, pols, strict=True)]
        for f, these, rec_of in zip(files, these_of, per_episode, strict=True):
            for v in these:
                base, _, j = v.partition(SEED_TAG)
                runs[v].extend(RunRecord(seed=rec["seed"], metrics={m: x for m, x in rec.items() if m != "seed"},
                                         episode=f.name, train_seed=int(j) if j else None)
                               for rec in rec_of[v])
    groups: dict[str, list[str]] = {}
    for v in variants:
        groups.setdefault(v.partition(SEED_TAG)[0], []).append(v)
    out = {}
    for base, members in groups.items():
        recs = [x for v in members for x in runs[v]]
        if not recs:
            continue
        c = nets[members[0]][1] if members[0] in nets else None
        seeded = SEED_TAG in members[0]
        out[base] = summarise(recs, c, seeded, stages or {}, base)
    return out


def _interval_text(recs: Sequence[RunRecord]) -> str:
    g = len({x.episode for x in recs})
    return (f"over channel seeds, clustered by episode ({g} episodes, t with {g - 1} dof)" if g > 1
            else "over channel seeds of one episode (t)")


def summarise(recs: Sequence[RunRecord], c: Constraint | None, seeded: bool = False,
              stages: Mapping[str, str] | None = None, base: str = "") -> VariantSummary:
    """One variant's summary of its runs.

    Means are over all runs. Without training seeds (``seeded`` False) the interval is over the channel seeds,
    clustered by episode (:func:`~gsc_replay.sim.metrics.clustered_mean_ci95`). With training seeds (records
    with ``train_seed``), each seed gets its own summary, the variant's mean is the mean of the seeds' means, and
    its interval is the t-interval across the seeds' means (with one seed: that seed's clustered interval).
    """
    def stat(rs: Sequence[RunRecord], m: str) -> dict[str, float]:
        have = [x for x in rs if m in x]
        return clustered_mean_ci95([x[m] for x in have], [x.episode for x in have])

    mean, ci95 = {}, {}
    two: dict[str, dict[str, Any]] = {}
    per_train: list[SeedSummary] = []
    interval = _interval_text(recs)
    if seeded:
        by_seed: dict[int, list[RunRecord]] = {}
        for x in recs:
            by_seed.setdefault(int(x.train_seed or 0), []).append(x)
        for j, rs in sorted(by_seed.items()):
            sm = {m: stat(rs, m) for m in METRICS if any(m in x for x in rs)}
            frac = float(np.mean([constraint_met(x, c) for x in rs])) if c is not None else math.nan
            per_train.append(SeedSummary(train_seed=j, stage=(stages or {}).get(f"{base}{SEED_TAG}{j}", ""),
                                         mean={m: v["mean"] for m, v in sm.items()},
                                         ci95={m: v["ci95"] for m, v in sm.items()},
                                         constraint_met_fraction=frac, meets=bool(frac >= MEET_SHARE)))
        for m in METRICS:
            vals = [s.mean[m] for s in per_train if m in s.mean]
            if not vals:
                continue
            if len(vals) > 1:
                iv = _two_way_of(recs, m)
                if iv is None:  # not a crossed design (a seed without some episode): across the seeds' means
                    st = mean_ci95(vals)
                    mean[m], ci95[m] = st["mean"], st["ci95"]
                else:
                    two[m] = iv.to_json()
                    mean[m], ci95[m] = float(np.mean(vals)), iv.half_width
            else:
                mean[m], ci95[m] = vals[0], per_train[0].ci95[m]
        if len(per_train) > 1:
            g = len({x.episode for x in recs})
            interval = (TWO_WAY_TEXT.format(seeds=len(per_train), episodes=g) if two else
                        f"across {len(per_train)} training seeds (t with {len(per_train) - 1} dof)")
    else:
        for m in METRICS:
            if any(m in x for x in recs):
                st = stat(recs, m)
                mean[m], ci95[m] = st["mean"], st["ci95"]
    return VariantSummary(
        mean=mean, ci95=ci95, constraint=c,
        constraint_met_fraction=None if c is None else float(np.mean([constraint_met(x, c) for x in recs])),
        constraint_met_on_mean=None if c is None else bool(constraint_met(mean, c)),
        runs=len(recs), per_seed=tuple(recs), interval=interval,
        train_seeds=tuple(per_train) if seeded else None,
        seeds_meeting=float(np.mean([s.meets for s in per_train])) if seeded and c is not None else None,
        two_way=two or None)


TWO_WAY_TEXT = ("95 % two-way bootstrap over {seeds} training seeds x {episodes} episodes (pigeonhole: seeds and "
                "episodes resampled independently; percentile)")
"""How a learned policy's interval of several training seeds is obtained (:func:`gsc_replay.study.stats.two_way`)."""


def cell_means(pairs: Iterable[tuple[RunRecord, float]]) -> dict[tuple[int, str], float]:
    """(training seed, episode) -> the mean of the values of that cell's runs (its channel seeds)."""
    acc: dict[tuple[int, str], list[float]] = {}
    for x, v in pairs:
        acc.setdefault((int(x.train_seed or 0), str(x.episode)), []).append(v)
    return {k: float(np.mean(v)) for k, v in acc.items()}


def _two_way(cells: dict[tuple[int, str], float]) -> Interval | None:
    """The two-way interval of a crossed design's cells (None: a cell of it is missing)."""
    try:
        x, _, _ = cell_matrix(cells)
    except ValueError:
        return None
    return two_way(x)


def _two_way_of(recs: Sequence[RunRecord], m: str) -> Interval | None:
    return _two_way(cell_means((x, x[m]) for x in recs if m in x))


PAIRED_METRICS = ("load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct")


def paired_difference(policy: VariantSummary, ref: VariantSummary, ref_name: str) -> Paired | None:
    """``policy - ref`` on the runs both made (same episode and channel seed), per :data:`PAIRED_METRICS`.

    The interval is the t-interval across training seeds of each seed's mean difference when the policy has
    several seeds, otherwise over the runs clustered by episode. None when the two share no run.
    """
    refs = {(x.episode, x.seed): x for x in ref.per_seed or ()}
    pairs = [(x, refs[(x.episode, x.seed)]) for x in policy.per_seed or () if (x.episode, x.seed) in refs]
    if not pairs:
        return None
    seeds = sorted({x.train_seed for x, _ in pairs if x.train_seed is not None})
    mean, ci95 = {}, {}
    two: dict[str, dict[str, Any]] = {}
    for m in PAIRED_METRICS:
        d = [(x, x[m] - y[m]) for x, y in pairs if m in x and m in y]
        if not d:
            continue
        iv = _two_way(cell_means(d))
        if iv is not None:
            two[m] = iv.to_json()
        if len(seeds) > 1:
            per = [float(np.mean([v for x, v in d if x.train_seed == j])) for j in seeds]
            st = {"mean": float(np.mean(per)), "ci95": iv.half_width} if iv is not None else mean_ci95(per)
        else:
            st = clustered_mean_ci95([v for _, v in d], [x.episode for x, _ in d])
        mean[m], ci95[m] = st["mean"], st["ci95"]
    g = len({x.episode for x, _ in pairs})
    how = ("the mean paired difference; " + TWO_WAY_TEXT.format(seeds=len(seeds), episodes=g)
           if len(seeds) > 1 and two else _interval_text([x for x, _ in pairs])
           + ("; p-values: bootstrap over episodes" if two else ""))
    return Paired(against=ref_name, runs=len(pairs), mean=mean, ci95=ci95, interval=how, two_way=two or None)


def selection_met(selection: Mapping[str, Any] | None) -> bool | None:
    """Whether any candidate network of a snapshot selection met its constraint on every selection (validation)
    run: some candidate's worst run within the allowance (``worst_increase_over_allowed`` <= 1, without the
    selection's margin). The record's ``any_met`` if it has one; None for no selection (``select = 'last'``)."""
    if not selection:
        return None
    if "any_met" in selection:
        return bool(selection["any_met"])
    cands = selection.get("candidates") or ()
    if not cands:
        return None
    return any(float(c["worst_increase_over_allowed"]) <= 1.0 for c in cands)


def final_lambdas(res: TrainResult) -> list[float]:
    """The Lagrange multipliers at the end of training, as JSON numbers."""
    return [float(x) for x in (res.lambdas if res.lambdas is not None else ())]


def train_and_save(trajs: Sequence[Any], constraint: Constraint, cfg: PPDQNConfig, replay_cfg: ReplayConfig,
                   out: Path, sidecar: Callable[[TrainResult], dict[str, Any]],
                   progress: Callable[[dict], None] | None = None, train_seed: int = 0,
                   select_trajs: Sequence[Any] | None = None) -> tuple[TrainResult, float]:
    """Train one PPDQN policy (network seed ``cfg.seed``) under the training channel seeds of ``train_seed``
    (from :data:`TRAIN_SEED_BASE` + ``train_seed`` x :data:`TRAIN_SEED_STRIDE` up), selecting its snapshot on
    ``select_trajs`` (None: the training episodes), and write
    ``out/policy.pt`` with its sidecar (``sidecar(result)``, see :func:`~gsc_replay.policies.ppdqn.save_checkpoint`)
    and ``out/curves.json``.

    Used by ``gsc-replay train`` and by the sweep's training stage.

    Returns:
        The training result and its wall time (s).
    """
    t0 = time.perf_counter()
    first = TRAIN_SEED_BASE + train_seed * TRAIN_SEED_STRIDE
    res = train(trajs, constraint, cfg, replay_cfg, channel_seeds=range(first, 10**9), progress=progress,
                select_trajs=select_trajs)
    if res.selection:
        # whether any candidate met the constraint itself on every selection run (the selection's own
        # ``any_feasible`` asks for its margin): a cell none of whose candidates did is infeasible
        res.selection = {**res.selection, "any_met": selection_met(res.selection)}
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
    val_files = validation_episodes(dataset, task)
    select = [load_trajectory(f) for f in val_files] or None

    def meta(res: TrainResult) -> dict[str, Any]:
        return {
            "task": task,
            "constraint": constraint_to_json(constraint),
            "config": cfg.as_dict(),
            "replay_config": replay_cfg.as_dict(),
            "train_episodes": [f.name for f in train_files],
            "selection_episodes": [f.name for f in val_files or train_files],
            "train_channel_seeds": f"{TRAIN_SEED_BASE}..{TRAIN_SEED_BASE + cfg.episodes * cfg.parallel - 1}",
            "final_lambdas": final_lambdas(res),
            "selection": res.selection,
            **provenance(),
        }

    res, train_s = train_and_save(trajs, constraint, cfg, replay_cfg, out, meta, progress, select_trajs=select)
    t1 = time.perf_counter()
    evaluation = evaluate_policies(eval_files, {"fs_ppdqn": (res.net, constraint)}, range(eval_seeds), replay_cfg)
    result = {**meta(res), "eval_episodes": [f.name for f in eval_files], "eval_channel_seeds": list(range(eval_seeds)),
              "disjoint_episodes": set(train_files).isdisjoint(eval_files),
              "train_wall_s": train_s, "eval_wall_s": time.perf_counter() - t1,
              "evaluation": {v: s.to_json() for v, s in evaluation.items()}}
    atomic_write(out / "result.json", lambda f: f.write(json_text(result) + "\n"),
                 binary=False)
    return result
