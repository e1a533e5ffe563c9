"""``gsc-replay evaluate RUN_DIR LOG_OR_DATASET...``: every policy a sweep trained or tuned, on any logs.

This is the paper's own experiment: policies trained in simulation, applied to a robot's recordings. The
policies are read from the sweep's run directory (its ``results.json`` names each learned policy's training
stages, one per training seed, and each baseline's tuned parameter); Wired, Wireless and FS are replayed beside
them as references, under the sweep's replay settings (channel, FS, twin) and evaluation channel seeds
0..N-1 (+ k x :data:`~gsc_replay.results.EPISODE_SEED_STRIDE` on the k-th log).

The output directory is a results store like a sweep's (``results.json``, ``results.md``, ``results.csv``,
one per-slot trace), so ``gsc-replay report`` renders it with the same tables and figures. A log without
FS's inputs (a robot bag of joint states alone: no gripper or force topics) has no FS row; every policy then
gates the joint-state message alone, and the tables say so.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

from gsc_replay.errors import GscError, OutputExistsError
from gsc_replay.fsutil import check_output_target, ensure_subdir, inside, lock_dir, remove_stale_temporaries
from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import TopicMap, Trajectory, load_trajectory
from gsc_replay.policies.baselines import make_policy as make_baseline
from gsc_replay.policies.ppdqn import load_checkpoint
from gsc_replay.provenance import provenance
from gsc_replay.replay import ReplayConfig
from gsc_replay.results import Constraint, MatchedBaseline, ResultsStore, TaskResult, TraceRef, VariantSummary
from gsc_replay.sim.reference import log_reference, references_text
from gsc_replay.study.sweep import (
    MATCH_TAG,
    TRACE_SEED,
    Nets,
    SweepConfig,
    _slim,
    _with_paired,
    _write_trace,
    allowances,
    baseline_name,
    write_store,
)
from gsc_replay.study.training import SEED_TAG, evaluate_policies, paired_difference

Log = Callable[[str], None]
DEFAULT_TOPICS = TopicMap()
"""The toolkit's own topics (a log it recorded)."""


@dataclass(frozen=True)
class Episode:
    """One log to evaluate and the task whose policies replay it."""

    path: Path
    task: str
    split: str | None = None
    """Its split in the dataset it came from (None: a log given by itself)."""


def collect_episodes(inputs: Sequence[Path], store: ResultsStore, task: str | None,
                     topics: TopicMap = DEFAULT_TOPICS) -> list[Episode]:
    """The logs of ``inputs`` (log files, ROS 2 bag directories, or dataset directories with a manifest), each
    with its task.

    A log's task is ``task`` if given, else its own metadata's, else the run's only task.

    Raises:
        GscError: a missing input, a log whose task is unknown (say to give ``--task``), or a task the run
        has no policies for.
    """
    trained = [k for k, t in store.tasks.items() if isinstance(t, TaskResult)]
    out: list[Episode] = []
    for p in map(Path, inputs):
        if p.is_dir() and (p / "manifest.json").exists():
            for e in load_manifest(p)["episodes"]:
                if task is None or e["task"] == task:
                    out.append(Episode(p / e["file"], e["task"], e.get("split")))
            continue
        if not (p.is_file() or (p / "metadata.yaml").is_file()):
            raise GscError(f"{p} is neither a log (MCAP, ROS 1 bag, ROS 2 bag directory) nor a dataset directory "
                           "with a manifest.json")
        t = task or load_trajectory(p, topics).task or (trained[0] if len(trained) == 1 else None)
        if t is None:
            raise GscError(f"{p.name} does not say which task it records and the run has policies for "
                           f"{', '.join(trained)}; give --task")
        out.append(Episode(p, t))
    if not out:
        raise GscError("no episodes to evaluate" + (f" of task {task!r}" if task else ""))
    for i, ep in enumerate(out):
        if ep.split is None and (ep.path.parent / "manifest.json").is_file():
            # a dataset's file given by itself keeps its split
            split = next((e.get("split") for e in load_manifest(ep.path.parent)["episodes"]
                          if e["file"] == ep.path.name), None)
            out[i] = replace(ep, split=split)
    for ep in out:
        if ep.task not in trained:
            raise GscError(f"{ep.path.name}: the run has no policies for task {ep.task!r} "
                           f"(it has {', '.join(trained) or 'none'})")
    return out


def test_split_episodes(episodes: Sequence[Episode]) -> list[Episode]:
    """The episodes of a dataset's test split among ``episodes``: evaluating them is a test read (``--final``)."""
    return [e for e in episodes if e.split == "test"]


def policies_of(run_dir: Path, t: TaskResult, task: str) -> tuple[Nets, dict[str, str], dict[str, Any]]:
    """The trained networks (``<variant>#s<j>``, every training seed) and tuned baselines of one task of a run,
    their stage names, and the tuning record per family in the sweep's tune-stage form (for the paired
    comparison's choice of the best baseline).

    Raises:
        GscError: the run has no trained or tuned policy for the task, a stage the store names lies outside the
            run's ``stages/`` (``../``, a symlink out), or a checkpoint is missing or damaged.
    """
    nets: Nets = {}
    stages: dict[str, str] = {}
    for key, rec in t.training.items():
        v = rec.variant or key
        s = t.variants.get(v)
        if s is None or s.constraint is None:
            continue
        stage = inside(run_dir / "stages", rec.stage, f"{run_dir / 'results.json'}: training stage")
        net, _ = load_checkpoint(stage / "policy.pt", task=task)
        name = f"{v}{SEED_TAG}{rec.train_seed}"
        nets[name] = (net, s.constraint)
        stages[name] = rec.stage
    tuned: dict[str, Any] = {}
    for v, s in t.variants.items():
        if s.tuned is None or s.constraint is None:
            continue
        fam = s.tuned.family
        tuned.setdefault(fam, {})[s.constraint.name] = {
            "value": s.tuned.value, "training_load_reduction_pct": s.tuned.training_load_reduction_pct}
        if s.tuned.value is not None:
            nets[v] = (partial(make_baseline, fam, s.tuned.value), s.constraint)
    if not nets:
        raise GscError(f"run directory {run_dir} has no trained or tuned policy for task {task!r}; run a sweep "
                       "into it first")
    return nets, stages, tuned


def run_evaluate(run_dir: Path, inputs: Sequence[Path], out: Path, replay_cfg: ReplayConfig, seeds: int,
                 task: str | None = None, log: Log = print, max_slots: int | None = None,
                 command: str | None = None, force: bool = False, topics: TopicMap = DEFAULT_TOPICS) -> ResultsStore:
    """Evaluate every policy of ``run_dir`` on ``inputs``; write a results store (and its tables) into ``out``,
    holding its lock (:func:`gsc_replay.fsutil.lock_dir`).

    Raises:
        OutputExistsError: ``out`` already holds a results store (``results.json``, ``.md`` or ``.csv``) and
            ``force`` is false.
        LockedError: another process writes ``out``.
        GscError: as :func:`collect_episodes` and :func:`policies_of`.
    """
    check_store_outputs(out, force)
    with lock_dir(out, "evaluate"):
        ensure_subdir(out, "stages")
        remove_stale_temporaries(out)
        return _run_evaluate_locked(run_dir, inputs, out, replay_cfg, seeds, task, log, max_slots, command, topics)


STORE_FILES = ("results.json", "results.md", "results.csv", "runs.parquet", "runs.csv")
"""The files of a results store in its directory."""


def check_store_outputs(out: Path, force: bool) -> None:
    """Refuse, unless ``force``, an ``out`` that already holds a results store (another run's, which it would
    replace); refuse a link or a device in place of one of its files (``force`` or not).

    Raises:
        OutputExistsError: naming the first file that exists.
        OutputWriteError: one of the files is a symlink, FIFO or device.
    """
    for name in STORE_FILES:
        check_output_target(Path(out) / name)
    existing = [n for n in STORE_FILES if (Path(out) / n).exists()]
    if existing and not force:
        raise OutputExistsError(f"{out} already holds a results store ({Path(out) / existing[0]}); pass --force to "
                                "replace it, or give another --out")


def _run_evaluate_locked(run_dir: Path, inputs: Sequence[Path], out: Path, replay_cfg: ReplayConfig, seeds: int,
                         task: str | None, log: Log, max_slots: int | None, command: str | None,
                         topics: TopicMap) -> ResultsStore:
    # torch is optional and heavy: imported by the commands that run networks
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    store = ResultsStore.load(run_dir / "results.json")
    episodes = collect_episodes(inputs, store, task, topics)
    task_of = {e.path: e.task for e in episodes}

    def load(f: Path) -> Trajectory:
        # a robot's bag names neither its task nor the toolkit's topics: the episode's task and the remaps
        return load_trajectory(f, topics, task=task_of[f])

    started = provenance(when=True, command=command)
    t0 = time.perf_counter()
    tasks: dict[str, TaskResult] = {}
    walls: dict[str, float] = {}
    notes: dict[str, str] = {}
    # every policy is loaded (and every bad checkpoint found) before anything is written
    loaded = _load_policies(run_dir, store, episodes)
    for tname, (src, (nets, stages, tuned)) in loaded.items():
        files = [e.path for e in episodes if e.task == tname]
        constraints = list(dict.fromkeys(c for _, c in nets.values()))
        note = _joints_only_note(files, load)
        if note is not None:
            notes[tname] = note
            log(f"[{tname}] {notes[tname]}")
        matched_nets = _matched_nets(src)
        log(f"[{tname}] evaluating {len(nets) + len(matched_nets)} policies on {len(files)} logs x {seeds} channel "
            "seeds")
        t1 = time.perf_counter()
        variants = evaluate_policies(files, {**nets, **matched_nets}, range(seeds), replay_cfg, max_slots,
                                     stages=stages, load=load)
        at_match = {k: variants.pop(k) for k in list(variants) if k.endswith(MATCH_TAG)}
        cfg = SweepConfig(tasks=(tname,), constraints=tuple(constraints), dataset=run_dir, replay=replay_cfg,
                          max_slots=max_slots)
        variants = _with_run_findings(_with_paired(variants, tuned, cfg), src)
        walls[f"evaluate {tname}"] = time.perf_counter() - t1
        tasks[tname] = _task_result(tname, src, nets, files, variants, at_match, cfg, constraints, out, replay_cfg,
                                    load)
    config = _evaluate_config(run_dir, inputs, episodes, store, replay_cfg, seeds, max_slots, notes)
    protocol = {**(store.protocol or {}), "evaluation": "gsc-replay evaluate: the run's policies, unchanged, on "
                f"{len(episodes)} logs x {seeds} channel seeds"}
    res = ResultsStore(config=config, provenance=started, protocol=protocol,
                       wall_s={**walls, "total (this invocation)": time.perf_counter() - t0},
                       tasks=dict(tasks))
    return write_store(res, out)


def _load_policies(run_dir: Path, store: ResultsStore, episodes: Sequence[Episode]
                   ) -> dict[str, tuple[TaskResult, tuple[Nets, dict[str, str], dict[str, Any]]]]:
    """Each episode task's run result and :func:`policies_of` (every bad checkpoint found before any writing)."""
    loaded = {}
    for tname in dict.fromkeys(e.task for e in episodes):
        src = store.tasks[tname]
        assert isinstance(src, TaskResult)
        loaded[tname] = (src, policies_of(run_dir, src, tname))
    return loaded


def _joints_only_note(files: Sequence[Path], load: Callable[[Path], Trajectory]) -> str | None:
    """The note on the logs of ``files`` that carry joint states alone (None: every log has FS's inputs)."""
    trajs_missing = {f.name: load(f).missing_for_fs() for f in files}
    joints_only = [n for n, m in trajs_missing.items() if m]
    if not joints_only:
        return None
    return (f"{len(joints_only)} of {len(files)} logs carry joint states alone (no "
            f"{', '.join(sorted({x for m in trajs_missing.values() for x in m}))}): no FS row "
            "for them, and every policy gates the joint-state message alone")


def _matched_nets(src: TaskResult) -> Nets:
    """Every matched-error baseline of the run (its parameter as matched on the run's validation runs)."""
    matched_nets: Nets = {}
    for v, ms in (src.matched or {}).items():
        c = src.variants[v].constraint if v in src.variants else None
        for m in ms:
            if c is not None and m.value is not None:
                matched_nets[baseline_name(m.family, c) + MATCH_TAG] = (partial(make_baseline, m.family, m.value),
                                                                        c)
    return matched_nets


def _with_run_findings(variants: dict[str, VariantSummary], src: TaskResult) -> dict[str, VariantSummary]:
    """``variants`` with the run's own findings: tuned parameters, unmet constraints' rows, infeasibility."""
    for v, s in src.variants.items():
        if v in variants and s.tuned is not None:
            variants[v] = replace(variants[v], tuned=s.tuned)
        elif s.not_met is not None:
            variants[v] = s
        if v in variants and s.infeasible is not None:  # infeasibility is the run's validation finding
            variants[v] = replace(variants[v], infeasible=s.infeasible)
    return variants


def _task_result(tname: str, src: TaskResult, nets: Nets, files: Sequence[Path], variants: dict[str, VariantSummary],
                 at_match: dict[str, VariantSummary], cfg: SweepConfig, constraints: Sequence[Constraint], out: Path,
                 replay_cfg: ReplayConfig, load: Callable[[Path], Trajectory]) -> TaskResult:
    """Write the task's per-slot trace into ``out/stages``; returns the task's results on the evaluated logs."""
    trace_nets: Nets = {v.partition(SEED_TAG)[0]: x for v, x in nets.items()
                        if SEED_TAG not in v or v.endswith(f"{SEED_TAG}0")}
    tpath = out / "stages" / f"trace_{tname}.npz"
    _write_trace(tpath, files[0], trace_nets, cfg, load)
    return TaskResult(
        variants=_order(variants), training=src.training,
        trace=TraceRef(file=f"stages/{tpath.name}", episode=files[0].name, seed=TRACE_SEED),
        logs=[str(f) for f in files], train_episodes=src.train_episodes,
        eval_episodes=[f.name for f in files],
        disjoint_episodes=set(src.train_episodes + (src.validation_episodes or [])).isdisjoint(
            f.name for f in files),
        validation_episodes=src.validation_episodes,
        allowances=allowances(variants.get("wireless"), constraints, variants.get("wired")),
        error_reference=references_text(log_reference(f, replay_cfg.error_reference) for f in files),
        validation=src.validation, matched_note=src.matched_note,
        matched=None if src.matched is None else {v: [_rematched(m, src, at_match, variants) for m in ms]
                                                  for v, ms in src.matched.items()})


def _evaluate_config(run_dir: Path, inputs: Sequence[Path], episodes: Sequence[Episode], store: ResultsStore,
                     replay_cfg: ReplayConfig, seeds: int, max_slots: int | None,
                     notes: dict[str, str]) -> dict[str, Any]:
    """The evaluation's ``config`` record: the run, the logs, the seeds, the replay settings and the notes."""
    return {"evaluated_run": str(run_dir), "source_revision": store.provenance.get("git_revision"),
            "inputs": [str(p) for p in inputs], "eval_seeds": list(range(seeds)), "max_slots": max_slots,
            "episodes": [{"file": str(e.path), "task": e.task, "split": e.split} for e in episodes],
            "replay": replay_cfg.as_dict(), "constraints": store.config.get("constraints", []),
            "baselines": store.config.get("baselines", []), "notes": notes}


def _rematched(m: MatchedBaseline, src: TaskResult, at_match: dict[str, VariantSummary],
               variants: dict[str, VariantSummary]) -> MatchedBaseline:
    """A run's matched-error baseline with its figures on the evaluated logs (share and parameter as the run
    matched them on its validation runs), and the learned policy against it on the same runs."""
    c = src.variants[m.learned].constraint if m.learned in src.variants else None
    name = None if c is None else baseline_name(m.family, c) + MATCH_TAG
    got = None if name is None else at_match.get(name)
    mine = variants.get(m.learned)
    return replace(m, summary=None if got is None else _slim(got),
                   paired=None if got is None or mine is None or name is None else paired_difference(mine, got, name))


def _order(variants: dict[str, VariantSummary]) -> dict[str, VariantSummary]:
    """Wired, Wireless, FS first, then the policies as evaluated."""
    head = [v for v in ("wired", "wireless", "fs") if v in variants]
    return {v: variants[v] for v in head + [v for v in variants if v not in head]}


__all__ = ["STORE_FILES", "Episode", "check_store_outputs", "collect_episodes", "policies_of", "run_evaluate",
           "test_split_episodes", "write_store"]
