"""``gsc-replay sweep``: every variant of the paper on every task, trained where needed, evaluated on held-out data.

Stages and their files under the run directory (each written atomically, each
keyed by a hash of everything it depends on, so a re-run reuses what is done
and a killed run resumes at the first unfinished stage):

- ``stages/train_<task>_<constraint>_<hash>/``: the policy (``policy.pt`` +
  sidecar), ``curves.json``, ``train.json`` (wall time, lambdas);
- ``stages/eval_<task>_<hash>.json``: the held-out replay of every variant;
- ``results.json`` (format version 1, a :class:`~gsc_replay.results.ResultsStore`):
  config, seeds, versions, git revision, per task and variant the metrics
  (means, 95 % intervals, per seed) and the share of evaluation runs that meet
  each learned variant's constraint;
- ``results.md`` and ``results.csv``: the paper's comparison table per task
  (rendered by :mod:`gsc_replay.study.tables`).

Every stage holds typed records (:mod:`gsc_replay.results`) and writes their
``to_json()``; a reused stage is read back with ``from_json()``. ``results.json``
is what the report reads; the sweep never reads it back for computing.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from gsc_replay import __version__
from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.logs.dataset import load_manifest, sha256_file
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.policies.baselines import FAMILIES, tune
from gsc_replay.policies.baselines import make_policy as make_baseline
from gsc_replay.policies.ppdqn import PPDQNConfig, TrainResult, load_checkpoint
from gsc_replay.provenance import provenance
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.results import (
    CONSTRAINTS,
    RESULTS_VERSION,
    Condition,
    ConditionStudy,
    Constraint,
    FailedTask,
    LearnedPoint,
    ParetoPoint,
    ParetoStudy,
    ResultsStore,
    TaskResult,
    TestStudy,
    TraceRef,
    TrainingRecord,
    TunedParameter,
    VariantSummary,
    constraint_met,
    constraint_to_json,
)
from gsc_replay.study.tables import store_tables
from gsc_replay.study.training import (
    TRAIN_SEED_BASE,
    evaluate_policies,
    final_lambdas,
    make_policy,
    split_episodes,
    train_and_save,
)

__all__ = ["RESULTS_VERSION", "SweepConfig", "run_sweep", "run_sweep_store", "tables"]

Log = Callable[[str], None]
Nets = dict[str, tuple[Any, Constraint]]
R = TypeVar("R", ParetoStudy, TestStudy, ConditionStudy)

tables = store_tables
"""The comparison tables of a store (:func:`gsc_replay.study.tables.store_tables`), under the name the CLI uses."""
VARIANT_NAMES = {"strict": "fs_ppdqn_sc", "relaxed": "fs_ppdqn_rc"}


@dataclass(frozen=True)
class SweepConfig:
    """What a sweep runs."""

    tasks: tuple[str, ...]
    constraints: tuple[Constraint, ...]
    dataset: Path
    eval_seeds: int = 20
    ppdqn: PPDQNConfig = field(default_factory=PPDQNConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    max_slots: int | None = None
    """Use only the first max_slots slots of every episode (smoke tests); None: whole episodes."""
    pareto: bool = False
    """Also trace load against error for every baseline family over a grid of its parameter, and for FS&PPDQN
    over several constraints (``pareto_scales``), on the held-out data."""
    pareto_scales: tuple[float, ...] = (0.5, 3.0, 30.0)
    """With ``pareto``: FS&PPDQN is also trained under these multiples of the strict constraint (both allowed
    increases scaled), which with the sweep's own constraints (strict = 1, relaxed = 10) make its curve."""
    distances: tuple[float, ...] = ()
    """Also evaluate every (already trained or tuned) policy at these distances d (m)."""
    study: tuple[str, ...] = ()
    """Also evaluate every policy under other conditions: 'channels' (Gilbert-Elliott bursts, Jakes fading),
    'acks' (10 % and 30 % of ACKs lost), 'mismatch' (twin masses +10 %, joint friction)."""
    study_seeds: int = 10
    """Held-out channel seeds per episode for the Pareto, distance and condition studies."""
    baselines: tuple[str, ...] = ("periodic", "delta", "shadow", "petc")
    """Non-learning policy families tuned per constraint and evaluated beside PPDQN (:mod:`gsc_replay.baselines`)."""
    tune_seeds: int = 2
    """Training channel seeds (from 10 000) per training episode for tuning the baselines."""
    tune_rounds: int = 2
    """Rounds of the baselines' batched bisection (8 candidates each; see :func:`gsc_replay.baselines.tune`)."""
    tune_margin: float = 0.8
    """The baselines are tuned to stay within this share of the allowed increase on every training run.

    Why this value: docs/notebook.md, 'Baselines: `SweepConfig.tune_margin` = 0.8'."""
    jobs: int = 2
    """Worker processes for the training and tuning stages (1: all in this process)."""
    test_dataset: Path | None = None
    """Also evaluate every trained and tuned policy on all of this dataset's episodes of each task (e.g.
    episodes recorded with other seeds, which no training, tuning or choice of setting has seen), under the
    evaluation channel seeds."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "tasks": list(self.tasks),
            "constraints": [constraint_to_json(c) for c in self.constraints],
            "dataset": str(self.dataset),
            "eval_seeds": list(range(self.eval_seeds)),
            "train_channel_seeds_from": TRAIN_SEED_BASE,
            "ppdqn": self.ppdqn.as_dict(),
            "replay": self.replay.as_dict(),
            "max_slots": self.max_slots,
            "baselines": list(self.baselines),
            "tune_seeds": self.tune_seeds,
            "tune_rounds": self.tune_rounds,
            "tune_margin": self.tune_margin,
            "jobs": self.jobs,
            "pareto": self.pareto,
            "pareto_scales": list(self.pareto_scales),
            "test_dataset": None if self.test_dataset is None else str(self.test_dataset),
            "distances": list(self.distances),
            "study": list(self.study),
            "study_seeds": self.study_seeds,
        }


def pareto_constraints(cfg: SweepConfig) -> list[Constraint]:
    """The extra constraints FS&PPDQN is trained under for the Pareto study (none without ``pareto``)."""
    if not cfg.pareto:
        return []
    strict = CONSTRAINTS["strict"]
    have = {(c.angle_pct, c.velocity_pct) for c in cfg.constraints}
    out = []
    for k in cfg.pareto_scales:
        c = Constraint(f"strict_x{k:g}", strict.angle_pct * k, strict.velocity_pct * k)
        if (c.angle_pct, c.velocity_pct) not in have:
            out.append(c)
    return out


def variant_name(c: Constraint) -> str:
    """The store's name of FS&PPDQN under ``c``: ``fs_ppdqn_sc``, ``fs_ppdqn_rc``, ``fs_ppdqn_<name>``."""
    return VARIANT_NAMES.get(c.name, "fs_ppdqn_" + c.name.replace("(", "_").replace(")", "").replace(",", "_"))


def _hash(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _files_digest(files: Sequence[Path]) -> list[tuple[str, str]]:
    return [(f.name, sha256_file(f)) for f in files]


def run_sweep(cfg: SweepConfig, out: Path, log: Log = print) -> dict[str, Any]:
    """:func:`run_sweep_store`, returning the store as the JSON it wrote (for callers that index it)."""
    return run_sweep_store(cfg, out, log).to_json()


def run_sweep_store(cfg: SweepConfig, out: Path, log: Log = print) -> ResultsStore:
    """Run (or resume) the sweep into ``out``; write and return the results store."""
    # torch is optional and heavy: imported by the commands that train, not at module level
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    load_manifest(cfg.dataset)  # a missing or broken dataset stops the sweep before any stage
    if cfg.test_dataset is not None:
        load_manifest(cfg.test_dataset)
    out = Path(out)
    (out / "stages").mkdir(parents=True, exist_ok=True)
    # the revision and versions the sweep starts with: the code it runs was loaded now, and the checkout may
    # move on while it runs
    started = provenance(when=True)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    tasks_out: dict[str, TaskResult | FailedTask] = {}
    failed: dict[str, str] = {}
    if cfg.jobs > 1:
        _run_pending_in_parallel(cfg, out, log)
    for task in cfg.tasks:
        try:
            tasks_out[task] = _run_task(task, cfg, out, log, walls)
        except GscError as exc:
            # A failed task is recorded and the others go on; the report says what is missing.
            log(f"[{task}] FAILED: {exc}")
            tasks_out[task] = FailedTask(str(exc))
            failed[task] = str(exc)
    results = ResultsStore(config=cfg.as_dict(), provenance=started,
                           wall_s={**walls, "total (this invocation)": time.perf_counter() - t_start},
                           tasks=tasks_out, failed=failed)
    text = results.dumps()
    atomic_write(out / "results.json", lambda f: f.write(text), binary=False)
    md, rows = store_tables(results)
    atomic_write(out / "results.md", lambda f: f.write(md), binary=False)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerows(rows)
    atomic_write(out / "results.csv", lambda f: f.write(buf.getvalue()), binary=False)
    return results


def _replay_key(cfg: SweepConfig) -> dict[str, Any]:
    """The replay settings a stage's results depend on (the thread count does not change them)."""
    d = cfg.replay.as_dict()
    d.pop("threads", None)
    return d


def _train_stage(task: str, c: Constraint, cfg: SweepConfig, out: Path, inputs: dict[str, Any]) -> Path:
    key = _hash({"task": task, "constraint": c.name, "d": [c.angle_pct, c.velocity_pct], "ppdqn": cfg.ppdqn.as_dict(),
                 "replay": _replay_key(cfg), "inputs": inputs["train"], "max_slots": cfg.max_slots,
                 "v": __version__})
    return out / "stages" / f"train_{task}_{variant_name(c)}_{key}"


def _do_train(task: str, c: Constraint, cfg: SweepConfig, stage: Path, train_files: Sequence[Path], log: Log) -> None:
    """Train one policy and write its stage (policy.pt + sidecar, curves.json, then train.json last)."""
    log(f"[{task}] {c.name}: training {cfg.ppdqn.episodes} episodes x {cfg.ppdqn.parallel} twins")
    trajs = [load_trajectory(f).head(cfg.max_slots) for f in train_files]

    def show(rec: dict[str, Any]) -> None:
        log(f"[{task}] {c.name}: episode {rec['episode'] + 1}/{cfg.ppdqn.episodes} lambda "
            f"{rec['lambda1']:.3g}/{rec['lambda2']:.3g} load -{rec['load_reduction_pct']:.1f}% "
            f"increase {rec['angle_increase_pct']:.5f}/{rec['velocity_increase_pct']:.5f} %")

    def sidecar(_: TrainResult) -> dict[str, Any]:
        # the stage's sidecar records no versions: its directory name is keyed by the package version
        return {"task": task, "constraint": c.name, "config": cfg.ppdqn.as_dict()}

    res, wall = train_and_save(trajs, c, cfg.ppdqn, cfg.replay, stage, sidecar, show)
    info = {"wall_s": wall, "final_lambdas": final_lambdas(res),
            "train_episodes": [f.name for f in train_files], "selection": res.selection}
    atomic_write(stage / "train.json", lambda f: f.write(json.dumps(info, indent=2) + "\n"), binary=False)
    log(f"[{task}] {c.name}: trained in {wall:.0f} s")


def _stderr_log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _job(kind: str, task: str, c: Constraint | None, cfg: SweepConfig, path: Path, train_files: Sequence[Path]) -> None:
    """One stage in a worker process (one Pinocchio thread each, so that two workers share two cores)."""
    import torch  # noqa: PLC0415 - optional and heavy (see run_sweep_store)

    torch.set_num_threads(1)
    if kind == "train":
        assert c is not None
        _do_train(task, c, cfg, path, train_files, _stderr_log)
    else:
        _do_tune(task, cfg, path, train_files, _stderr_log)


def _run_pending_in_parallel(cfg: SweepConfig, out: Path, log: Log) -> None:
    """Run every unfinished training and tuning stage in ``cfg.jobs`` worker processes.

    The stages write the same files as in-process runs, so the per-task loop then finds them done; a stage
    whose worker fails is left unfinished and redone (and its error reported) in-process.
    """
    wcfg = replace(cfg, replay=replace(cfg.replay, threads=1))
    pending: list[tuple[str, str, Constraint | None, Path, list[Path]]] = []
    for task in cfg.tasks:
        try:
            train_files, eval_files = split_episodes(cfg.dataset, task)
        except GscError:
            continue  # reported by the per-task loop
        inputs = {"train": _files_digest(train_files), "eval": _files_digest(eval_files)}
        for c in list(cfg.constraints) + pareto_constraints(cfg):
            stage = _train_stage(task, c, cfg, out, inputs)
            if not (stage / "train.json").exists():
                pending.append(("train", task, c, stage, train_files))
        if cfg.baselines:
            path = _tune_path(task, cfg, out, inputs)
            if not path.exists():
                pending.append(("tune", task, None, path, train_files))
    if len(pending) < 2:
        return
    log(f"running {len(pending)} training and tuning stages in {cfg.jobs} processes")
    with ProcessPoolExecutor(max_workers=cfg.jobs, mp_context=get_context("spawn")) as ex:
        futs = {ex.submit(_job, kind, task, c, wcfg, path, files): (kind, task)
                for kind, task, c, path, files in pending}
        for f in as_completed(futs):
            try:
                f.result()
            except Exception as exc:  # noqa: BLE001 - the stage is redone in-process, where its error is reported
                log(f"[{futs[f][1]}] {futs[f][0]} stage failed in its worker ({type(exc).__name__}); redoing it here")


def _run_task(task: str, cfg: SweepConfig, out: Path, log: Log, walls: dict[str, float]) -> TaskResult:
    """Train (or reuse) the policies of one task, evaluate every variant, write the report's trace."""
    train_files, eval_files = split_episodes(cfg.dataset, task)
    inputs = {"train": _files_digest(train_files), "eval": _files_digest(eval_files)}
    nets: Nets = {}
    training: dict[str, TrainingRecord] = {}

    def trained(c: Constraint) -> tuple[Any, Path, dict[str, Any]]:
        stage = _train_stage(task, c, cfg, out, inputs)
        done = stage / "train.json"
        if done.exists():
            log(f"[{task}] {c.name}: trained policy reused ({stage.name})")
        else:
            _do_train(task, c, cfg, stage, train_files, log)
        net, _ = load_checkpoint(stage / "policy.pt", task=task)
        info = json.loads(done.read_text())
        walls[f"train {task} {c.name}"] = info["wall_s"]
        return net, stage, info

    for c in cfg.constraints:
        net, stage, info = trained(c)
        nets[variant_name(c)] = (net, c)
        curves = json.loads((stage / "curves.json").read_text())
        training[variant_name(c)] = TrainingRecord(constraint=c.name, stage=stage.name, curves=curves, **info)

    tuned = _tune_stage(task, cfg, out, log, walls, train_files, inputs) if cfg.baselines else {}
    unmet: dict[str, VariantSummary] = {}
    for family, per_c in tuned.items():
        if family == "wall_s":
            continue
        for c in cfg.constraints:
            r = per_c[c.name]
            vname = baseline_name(family, c)
            if r["value"] is None:
                unmet[vname] = VariantSummary(
                    constraint=c, tuned=TunedParameter(family=family, **r),
                    not_met=f"no {FAMILIES[family].param} in [{FAMILIES[family].lo:g}, "
                            f"{FAMILIES[family].hi:g}] met the constraint on the training runs")
            else:
                nets[vname] = (partial(make_baseline, family, r["value"]), c)

    ekey = _hash({"task": task, "nets": [training[v].stage for v in training],
                  "baselines": {v: [x[0].args, x[1].name] for v, x in nets.items() if v not in training},
                  "eval": inputs["eval"],
                  "seeds": cfg.eval_seeds, "replay": _replay_key(cfg), "max_slots": cfg.max_slots,
                  "v": __version__})
    epath = out / "stages" / f"eval_{task}_{ekey}.json"
    if epath.exists():
        stored = json.loads(epath.read_text())
        variants = {v: VariantSummary.from_json(x, f"{epath.name}/variants/{v}") for v, x in stored["variants"].items()}
        eval_wall_s = stored["wall_s"]
        log(f"[{task}] evaluation reused ({epath.name})")
    else:
        log(f"[{task}] evaluating on {', '.join(f.name for f in eval_files)} x {cfg.eval_seeds} channel seeds")
        t0 = time.perf_counter()
        variants = evaluate_policies(eval_files, nets, range(cfg.eval_seeds), cfg.replay, cfg.max_slots)
        eval_wall_s = time.perf_counter() - t0
        text = json.dumps({"variants": {v: x.to_json() for v, x in variants.items()}, "wall_s": eval_wall_s},
                          indent=2, default=float) + "\n"
        atomic_write(epath, lambda f: f.write(text), binary=False)
    walls[f"evaluate {task}"] = eval_wall_s
    for family, per_c in tuned.items():
        if family == "wall_s":
            continue
        for c in cfg.constraints:
            vname = baseline_name(family, c)
            if vname in variants:
                variants[vname] = replace(variants[vname], tuned=TunedParameter(
                    family=family, parameter=FAMILIES[family].param, **per_c[c.name]))
    variants.update(unmet)
    tpath = out / "stages" / f"trace_{task}_{ekey}.npz"
    if not tpath.exists():
        _write_trace(tpath, eval_files[0], nets, cfg)
    pareto = test = study = None
    if cfg.pareto:
        # FS&PPDQN under every constraint: the sweep's own and the Pareto study's extra ones
        ppdqn = {v: x for v, x in nets.items() if v in training}
        stages = [training[v].stage for v in training]
        for c in pareto_constraints(cfg):
            net, stage, _ = trained(c)
            ppdqn[variant_name(c)] = (net, c)
            stages.append(stage.name)
        key = {"ekey": ekey, "study_seeds": cfg.study_seeds, "grid": {f: PARETO_GRID[f] for f in cfg.baselines},
               "ppdqn": stages}
        pareto = _cached(out, f"pareto_{task}", key, log, ParetoStudy,
                         lambda: _pareto(eval_files, cfg, log, task, ppdqn))
    if cfg.test_dataset is not None:
        test_files = [f for f in _all_episodes(cfg.test_dataset, task) if f.resolve() not in
                      {g.resolve() for g in train_files}]
        if not test_files:
            raise GscError(f"test dataset {cfg.test_dataset} has no episodes of {task} besides the training ones")
        test = _cached(out, f"test_{task}", {"ekey": ekey, "files": _files_digest(test_files)}, log, TestStudy,
                       lambda: _test(test_files, nets, cfg, log, task))
    conds = study_conditions(cfg)
    if conds:
        study = _cached(out, f"study_{task}", {"ekey": ekey, "conds": [c[0] for c in conds],
                                               "study_seeds": cfg.study_seeds}, log, ConditionStudy,
                        lambda: _study(eval_files, nets, conds, cfg, log, task))
    return TaskResult(
        variants=variants, training=training,
        trace=TraceRef(file=f"stages/{tpath.name}", episode=eval_files[0].name, seed=TRACE_SEED),
        logs=[str(f) for f in train_files + eval_files],
        train_episodes=[f.name for f in train_files], eval_episodes=[f.name for f in eval_files],
        disjoint_episodes=set(train_files).isdisjoint(eval_files),
        pareto=pareto, test=test, study=study,
    )


PARETO_GRID: dict[str, list[float]] = {
    "periodic": [1, 2, 4, 8, 12, 16, 20, 24],
    "delta": [1e-4, 3e-4, 1e-3, 2e-3, 4e-3, 8e-3, 1.6e-2, 3.2e-2],
    "weber": [0.01, 0.03, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2],
    "shadow": [0.1, 0.3, 1, 2, 4, 8, 16, 32],
    "petc": [1, 2, 4, 8, 12, 16, 20, 24],
}
"""Parameter values the Pareto study traces for each family."""


def _cached(out: Path, name: str, key_obj: dict[str, Any], log: Log, record: type[R], compute: Callable[[], R]) -> R:
    """A study stage: reuse ``stages/<name>_<hash>.json`` or compute and write it atomically."""
    path = out / "stages" / f"{name}_{_hash({**key_obj, 'v': __version__})}.json"
    if path.exists():
        log(f"{name}: reused ({path.name})")
        return record.from_json(json.loads(path.read_text()), path.name)
    t0 = time.perf_counter()
    data = compute()
    data = replace(data, wall_s=time.perf_counter() - t0)
    text = json.dumps(data.to_json(), indent=2, default=float) + "\n"
    atomic_write(path, lambda f: f.write(text), binary=False)
    return data


def _slim(summary: VariantSummary) -> VariantSummary:
    return replace(summary, per_seed=None)


def _pareto(eval_files: Sequence[Path], cfg: SweepConfig, log: Log, task: str,
            ppdqn: Nets | None = None) -> ParetoStudy:
    """Load and error of every baseline family over its parameter grid and of FS&PPDQN under each of its
    constraints (``variant -> (net, constraint)``), on the held-out episodes."""
    ppdqn = ppdqn or {}
    log(f"[{task}] Pareto study: {', '.join(cfg.baselines) or 'no baselines'}, FS&PPDQN under "
        f"{len(ppdqn)} constraints x {cfg.study_seeds} seeds")
    pols: dict[str, tuple[Any, Constraint | None]] = {
        f"{fam}@{v:g}": (partial(make_baseline, fam, v), None) for fam in cfg.baselines for v in PARETO_GRID[fam]}
    pols.update(ppdqn)
    ev = evaluate_policies(eval_files, pols, range(cfg.study_seeds), cfg.replay, cfg.max_slots)
    families: dict[str, list[ParetoPoint]] = {fam: [] for fam in cfg.baselines}
    for name, s in ev.items():
        if "@" in name:
            fam, v = name.split("@")
            families[fam].append(ParetoPoint(float(v), _slim(s)))
    strict = CONSTRAINTS["strict"]
    learned = sorted((LearnedPoint(v, c.velocity_pct / strict.velocity_pct, _slim(ev[v]))
                      for v, (_, c) in ppdqn.items()), key=lambda p: p.scale)
    return ParetoStudy(families=families, ppdqn=learned, seeds=cfg.study_seeds, episodes=[f.name for f in eval_files])


def _all_episodes(dataset: Path, task: str) -> list[Path]:
    train, held = split_episodes(dataset, task)
    return list(dict.fromkeys(train + held))


def _test(files: Sequence[Path], nets: Nets, cfg: SweepConfig, log: Log, task: str) -> TestStudy:
    """Every policy on the test dataset's episodes x the evaluation seeds: summaries, and per episode the mean
    load reduction and increases and the share of runs within the constraint (no per-seed lists)."""
    log(f"[{task}] test: {len(files)} episodes x {cfg.eval_seeds} channel seeds")
    ev = evaluate_policies(files, nets, range(cfg.eval_seeds), cfg.replay, cfg.max_slots)
    out = {}
    for v, s in ev.items():
        per_ep: dict[str, dict[str, float]] = {}
        for f in files:
            recs = [x for x in s.per_seed or () if x.episode == f.name]
            if not recs:
                continue
            per_ep[f.name] = {m: float(np.mean([x[m] for x in recs])) for m in
                              ("load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct")}
            if s.constraint is not None:
                c = s.constraint
                per_ep[f.name]["constraint_met_fraction"] = sum(constraint_met(x, c) for x in recs) / len(recs)
        out[v] = replace(s, per_seed=None, per_episode=per_ep)
    return TestStudy(variants=out, episodes=[f.name for f in files], dataset=str(cfg.test_dataset),
                     seeds=cfg.eval_seeds)


def study_conditions(cfg: SweepConfig) -> list[tuple[str, str, ReplayConfig]]:
    """(name, kind, replay config) of every condition the study evaluates the fixed policies under."""
    base = cfg.replay
    out = []
    for d in cfg.distances:
        out.append((f"d = {d:g} m", "distance", replace(base, channel=replace(base.channel, distance_m=float(d)))))
    if "channels" in cfg.study:
        out.append(("Gilbert-Elliott (3.47 %, bursts of 4)", "channel",
                    replace(base, channel=replace(base.channel, model="gilbert_elliott", ge_loss=0.0347,
                                                  ge_burst=4.0))))
        out.append(("Jakes fading (1 m/s, 2.4 GHz)", "channel",
                    replace(base, channel=replace(base.channel, model="jakes"))))
    if "acks" in cfg.study:
        for a in (0.1, 0.3):
            out.append((f"{a:.0%} of ACKs lost", "acks", replace(base, channel=replace(base.channel, ack_loss=a))))
    if "mismatch" in cfg.study:
        out.append(("twin masses +10 %", "mismatch", replace(base, twin=replace(base.twin, mass_error=0.1))))
        out.append(("twin joint friction (0.5 N m s/rad, 0.2 N m)", "mismatch",
                    replace(base, twin=replace(base.twin, viscous_friction=0.5, coulomb_friction=0.2))))
    return out


def _study(eval_files: Sequence[Path], nets: Nets, conds: list[tuple[str, str, ReplayConfig]], cfg: SweepConfig,
           log: Log, task: str) -> ConditionStudy:
    """Every policy, as trained or tuned under the sweep's own conditions, replayed under each condition."""
    rows = []
    for name, kind, rcfg in conds:
        log(f"[{task}] study: {name}")
        ev = evaluate_policies(eval_files[:1], nets, range(cfg.study_seeds), rcfg, cfg.max_slots)
        rows.append(Condition(condition=name, kind=kind, replay=rcfg.as_dict(),
                              variants={v: _slim(s) for v, s in ev.items()}))
    return ConditionStudy(conditions=rows, episode=eval_files[0].name, seeds=cfg.study_seeds)


def baseline_name(family: str, c: Constraint) -> str:
    return "fs_" + family + variant_name(c)[len("fs_ppdqn"):]


def _tune_path(task: str, cfg: SweepConfig, out: Path, inputs: dict[str, Any]) -> Path:
    cons = [{"name": c.name, "d": [c.angle_pct, c.velocity_pct]} for c in cfg.constraints]
    key = _hash({"task": task, "families": list(cfg.baselines), "constraints": cons, "inputs": inputs["train"],
                 "seeds": cfg.tune_seeds, "rounds": cfg.tune_rounds, "margin": cfg.tune_margin,
                 "replay": _replay_key(cfg),
                 "max_slots": cfg.max_slots, "v": __version__})
    return out / "stages" / f"tune_{task}_{key}.json"


def _do_tune(task: str, cfg: SweepConfig, path: Path, train_files: Sequence[Path], log: Log) -> None:
    """Tune every baseline family for every constraint on the training episodes and seeds; write ``path``."""
    trajs = [load_trajectory(f) for f in train_files]
    seeds = list(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + cfg.tune_seeds))
    tuned: dict[str, Any] = {}
    t0 = time.perf_counter()
    for family in cfg.baselines:
        tuned[family] = tune(family, trajs, cfg.constraints, seeds, cfg.replay, rounds=cfg.tune_rounds,
                             max_slots=cfg.max_slots, margin=cfg.tune_margin)
        log(f"[{task}] tuned {FAMILIES[family].label}: " + ", ".join(
            f"{c}: {FAMILIES[family].param} = {r['value'] if r['value'] is not None else 'none meets it'}"
            for c, r in tuned[family].items()))
    tuned["wall_s"] = time.perf_counter() - t0
    atomic_write(path, lambda f: f.write(json.dumps(tuned, indent=2) + "\n"), binary=False)


def _tune_stage(task: str, cfg: SweepConfig, out: Path, log: Log, walls: dict[str, float], train_files: Sequence[Path],
                inputs: dict[str, Any]) -> dict[str, Any]:
    """The tuned parameters of every baseline family (reused when the stage is done): the tune stage's JSON,
    ``family -> constraint name -> {"value", "met_fraction", ...}`` and ``wall_s``."""
    path = _tune_path(task, cfg, out, inputs)
    if path.exists():
        log(f"[{task}] baseline tuning reused ({path.name})")
    else:
        _do_tune(task, cfg, path, train_files, log)
    tuned = json.loads(path.read_text())
    walls[f"tune baselines {task}"] = tuned["wall_s"]
    return tuned


TRACE_SEED = 0
"""The evaluation channel seed whose per-slot traces the report plots (first held-out episode)."""


def _write_trace(path: Path, eval_file: Path, nets: Nets, cfg: SweepConfig) -> None:
    """Per-slot bytes, errors and phases of every variant on one held-out episode and seed, as ``.npz``."""
    traj = load_trajectory(eval_file).head(cfg.max_slots)
    variants = ("wired", "wireless", "fs", *nets)
    r = replay(traj, variants, [TRACE_SEED], cfg.replay, trace=True,
               policies={v: make_policy(x) for v, (x, _) in nets.items()})
    tr = r["trace"]
    arrays = {"t_s": tr["t_s"].astype(np.float64), "variants": np.array(tr["rows"]["variant"])}
    for k in ("bytes", "e_q", "e_dq", "fs_phase", "delivered"):
        arrays[k] = tr[k]
    if tr["log_phase"] is not None:
        arrays["log_phase"] = np.asarray(tr["log_phase"]).astype(str)

    def write(f: Any) -> None:
        np.savez_compressed(f, **arrays)

    atomic_write(path, write)
