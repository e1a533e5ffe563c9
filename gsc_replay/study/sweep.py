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
``to_json()``; a reused stage is read back with ``from_json()``. A stage file
that does not read back (not JSON, a wrong shape, a policy that does not load)
is treated as unfinished: the sweep logs one line naming the file and the
field, and redoes the stage. The run directory is locked while a sweep writes
it (:func:`gsc_replay.fsutil.lock_dir`): a second sweep into it is refused. ``results.json``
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
from concurrent.futures import as_completed
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from gsc_replay import __version__, numerics
from gsc_replay.errors import GscError
from gsc_replay.executors import ExecutorConfig, Pool, error_text, open_pool, running
from gsc_replay.fsutil import atomic_write, atomic_write_all, ensure_subdir, lock_dir, remove_stale_temporaries
from gsc_replay.loaders import load_json
from gsc_replay.logs.dataset import load_manifest, sha256_file
from gsc_replay.logs.trajectory import Trajectory, load_trajectory
from gsc_replay.policies.baselines import FAMILIES, tune_families
from gsc_replay.policies.baselines import make_policy as make_baseline
from gsc_replay.policies.ppdqn import SELECT_SEED_BASE, PPDQNConfig, TrainResult, load_checkpoint
from gsc_replay.provenance import provenance
from gsc_replay.replay import ReplayConfig, replay
from gsc_replay.results import (
    CONSTRAINTS,
    EPISODE_SEED_STRIDE,
    MEET_SHARE,
    RESULTS_VERSION,
    Condition,
    ConditionStudy,
    Constraint,
    FailedTask,
    Fallback,
    LearnedPoint,
    MatchedBaseline,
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
    worst_share,
)
from gsc_replay.sim.reference import log_reference, references_text
from gsc_replay.study.comparisons import store_aggregates, store_comparisons
from gsc_replay.study.runs_table import parquet_bytes, runs_frame
from gsc_replay.study.tables import store_tables
from gsc_replay.study.training import (
    SEED_TAG,
    TRAIN_SEED_BASE,
    TRAIN_SEED_STRIDE,
    TUNE_SEED_BASE,
    Splits,
    dataset_splits,
    evaluate_policies,
    final_lambdas,
    make_policy,
    paired_difference,
    selection_met,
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
    """Channel seeds (from 600 000) per validation episode for tuning the baselines."""
    tune_rounds: int = 2
    """Unused since the baselines are tuned on a grid over each parameter's whole range (decision record 0037);
    kept so that stored configurations and ``--config`` files that set it still read."""
    tune_margin: float = 0.8
    """The baselines are tuned to stay within this share of the allowed increase on every tuning run.

    Why this value: docs/notebook.md, 'Baselines: `SweepConfig.tune_margin` = 0.8'."""
    jobs: int = 2
    """Worker processes for the training and tuning stages (1: all in this process)."""
    train_seeds: int = 3
    """Every learned cell is trained this many times (training seed j: network seed ``ppdqn.seed`` + j and the
    training channel seeds from 10 000 + 1 000 j); its figures are the mean across seeds with a t-interval."""
    test_dataset: Path | None = None
    """Also evaluate every trained and tuned policy on all of this dataset's episodes of each task (e.g.
    episodes recorded with other seeds, which no training, tuning or choice of setting has seen), under the
    evaluation channel seeds."""
    final: bool = field(default=False, compare=False)
    """Evaluate on the test split (the final run of a revision of the settings, recorded in the test ledger);
    False: on the validation split, and the store says so. Set by ``sweep --final`` only: no config file
    or stored config turns it on, so that no test read happens unasked."""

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
            "train_seeds": self.train_seeds,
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
        c = strict.scaled(k, f"strict_x{k:g}")
        if (c.angle_pct, c.velocity_pct) not in have:
            out.append(c)
    return out


def variant_name(c: Constraint) -> str:
    """The store's name of FS&PPDQN under ``c``: ``fs_ppdqn_sc``, ``fs_ppdqn_rc``, ``fs_ppdqn_<name>``."""
    return VARIANT_NAMES.get(c.name, "fs_ppdqn_" + c.name.replace("(", "_").replace(")", "").replace(",", "_")
                             .replace("-", "_"))


def _hash(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _files_digest(files: Sequence[Path]) -> list[tuple[str, str]]:
    return [(f.name, sha256_file(f)) for f in files]


def run_sweep(cfg: SweepConfig, out: Path, log: Log = print, command: str | None = None,
              executor: ExecutorConfig = ExecutorConfig()) -> dict[str, Any]:
    """:func:`run_sweep_store`, returning the store as the JSON it wrote (for callers that index it)."""
    return run_sweep_store(cfg, out, log, command, executor).to_json()


def run_sweep_store(cfg: SweepConfig, out: Path, log: Log = print, command: str | None = None,
                    executor: ExecutorConfig = ExecutorConfig()) -> ResultsStore:
    """Run (or resume) the sweep into ``out``; write and return the results store (``command``: the command
    line that runs it, recorded in its provenance).

    ``executor`` says where the training, tuning and evaluation stages run (``cfg.jobs`` local processes, or
    Ray tasks); it is not part of the config: the store is the same whichever runs them."""
    # torch is optional and heavy: imported by the commands that train, not at module level
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    load_manifest(cfg.dataset)  # a missing or broken dataset stops the sweep before any stage
    if cfg.test_dataset is not None:
        load_manifest(cfg.test_dataset)
    out = Path(out)
    with lock_dir(out, "sweep"):  # one writer per run directory; a second sweep into it is refused
        ensure_subdir(out, "stages")  # a symlinked stages/ would take the stages' files elsewhere: refused
        remove_stale_temporaries(out)  # .NAME.*.tmp of a killed sweep
        return _run_sweep_locked(cfg, out, log, command, executor)


def _run_sweep_locked(cfg: SweepConfig, out: Path, log: Log, command: str | None,
                      executor: ExecutorConfig) -> ResultsStore:
    # the revision and versions the sweep starts with: the code it runs was loaded now, and the checkout may
    # move on while it runs
    started = provenance(when=True, command=command)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    tasks_out: dict[str, TaskResult | FailedTask] = {}
    failed: dict[str, str] = {}
    if executor.kind == "ray":
        # joined and checked (workers, run directory, dataset) before the first stage
        pool = open_pool(executor, cfg.jobs, out=out / "stages", files=_dataset_manifests(cfg),
                         modules=["gsc_replay.study.sweep", "torch"], extra="learn")
        with running(pool):
            _run_pending_in_parallel(cfg, out, log, pool)
    elif cfg.jobs > 1:
        _run_pending_in_parallel(cfg, out, log, None)
    stage_cfg = _one_thread(cfg)
    for task in cfg.tasks:
        try:
            tasks_out[task] = _run_task(task, stage_cfg, out, log, walls)
        except GscError as exc:
            # A failed task is recorded and the others go on; the report says what is missing.
            log(f"[{task}] FAILED: {exc}")
            tasks_out[task] = FailedTask(str(exc))
            failed[task] = str(exc)
    results = ResultsStore(config=cfg.as_dict(), provenance=started, protocol=protocol(cfg),
                           wall_s={**walls, "total (this invocation)": time.perf_counter() - t_start},
                           tasks=tasks_out, failed=failed)
    return write_store(results, out)


def write_store(res: ResultsStore, out: Path) -> ResultsStore:
    """``results.json``, ``results.md``, ``results.csv`` and the per-run table (``runs.parquet``, ``runs.csv``,
    :mod:`gsc_replay.study.runs_table`) of a store into ``out``, as one
    (:func:`gsc_replay.fsutil.atomic_write_all`: a failure leaves the old three or none), with its comparisons
    and aggregates computed from its runs; returns the store as written. The Markdown ends with the store's
    ``config["notes"]``, if any (``evaluate`` writes them)."""
    res = with_comparisons(res)
    text = res.dumps()
    md, rows = store_tables(res)
    notes = res.config.get("notes") or {}
    if notes:
        md += "\n" + "\n".join(f"- {k}: {v}" for k, v in notes.items()) + "\n"
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    runs = runs_frame(res)
    runs_csv = runs.to_csv(index=False)
    runs_pq = parquet_bytes(runs)
    atomic_write_all([(out / "runs.parquet", lambda f: f.write(runs_pq), True),
                      (out / "runs.csv", lambda f: f.write(runs_csv), False),
                      (out / "results.md", lambda f: f.write(md), False),
                      (out / "results.csv", lambda f: f.write(buf.getvalue()), False),
                      (out / "results.json", lambda f: f.write(text), False)])
    return res


def with_comparisons(res: ResultsStore) -> ResultsStore:
    """The store with its comparisons (two-way intervals, Holm-adjusted p-values, verdicts) and aggregates
    (IQM, performance profiles) computed from its per-run records."""
    return replace(res, comparisons=[c.to_json() for c in store_comparisons(res)], aggregates=store_aggregates(res))


def _replay_key(cfg: SweepConfig) -> dict[str, Any]:
    """The replay settings a stage's results depend on (the thread count does not change them), and the numerics
    mode (a stage computed with another mode's floats is not reused)."""
    d = cfg.replay.as_dict()
    d.pop("threads", None)
    d["numerics"] = numerics.mode()
    return d


def _inputs(splits: Splits, final: bool = False) -> dict[str, Any]:
    """The digests each kind of stage is keyed by: training stages by the train and validation episodes,
    tuning by the validation episodes, evaluation by the episodes it evaluates (``eval``: the test split's
    with ``final``, else the validation split's). No test episode enters a training, selection or tuning key,
    so changing one changes none of those stages; without ``final`` no test file is even hashed here."""
    validation = _files_digest(splits.validation)
    return {"train": _files_digest(splits.train), "validation": validation,
            "eval": _files_digest(splits.test) if final else validation}


MAX_TRAIN_SEEDS = (SELECT_SEED_BASE - TRAIN_SEED_BASE) // TRAIN_SEED_STRIDE
"""Training seeds whose blocks of training channel seeds (``TRAIN_SEED_BASE + TRAIN_SEED_STRIDE j`` up) stay
below the selection seeds: more would train on the channel realisations the snapshots are selected on."""


def check_train_seeds(n: int) -> None:
    """Raises GscError for a number of training seeds the channel-seed budget does not allow."""
    if not 1 <= n <= MAX_TRAIN_SEEDS:
        raise GscError(f"--train-seeds {n} is more than the channel-seed budget allows: training seed j trains on "
                       f"channel seeds from {TRAIN_SEED_BASE} + {TRAIN_SEED_STRIDE} j, which must stay below the "
                       f"selection seeds ({SELECT_SEED_BASE}); give 1 to {MAX_TRAIN_SEEDS}")


def final_read_cells(cfg: SweepConfig) -> tuple[list[str], list[str]]:
    """The cells (``task/constraint``) and test episodes a final run of ``cfg`` reads, for its ledger entry."""
    cells, episodes = [], []
    for task in cfg.tasks:
        splits = dataset_splits(cfg.dataset, task, need_test=True)
        cells += [f"{task}/{c.name}" for c in cfg.constraints]
        episodes += [f.name for f in splits.test]
    return cells, episodes


def evaluated_files(splits: Splits, final: bool) -> list[Path]:
    """The episodes a sweep evaluates: the test split's in a final run, else the validation split's."""
    return splits.test if final else splits.validation


def evaluated_split(final: bool) -> str:
    return "test" if final else "validation"


def _seed_cfg(cfg: SweepConfig, j: int) -> PPDQNConfig:
    return replace(cfg.ppdqn, seed=cfg.ppdqn.seed + j)


def _train_stage(task: str, c: Constraint, cfg: SweepConfig, out: Path, inputs: dict[str, Any], j: int = 0) -> Path:
    key = _hash({"task": task, "constraint": c.name, "d": [c.angle_pct, c.velocity_pct, c.relative],
                 "ppdqn": _seed_cfg(cfg, j).as_dict(), "train_seed": j,
                 "replay": _replay_key(cfg), "inputs": inputs["train"], "validation": inputs["validation"],
                 "max_slots": cfg.max_slots, "v": __version__})
    return out / "stages" / f"train_{task}_{variant_name(c)}_s{j}_{key}"


def _do_train(task: str, c: Constraint, cfg: SweepConfig, stage: Path, splits: Splits, log: Log, j: int = 0) -> None:
    """Train one policy (training seed ``j``) and write its stage (policy.pt + sidecar, curves.json, then
    train.json last); its snapshot is selected on the validation episodes."""
    pcfg = _seed_cfg(cfg, j)
    log(f"[{task}] {c.name} seed {j}: training {pcfg.episodes} episodes x {pcfg.parallel} twins")
    trajs = [load_trajectory(f).head(cfg.max_slots) for f in splits.train]
    select = [load_trajectory(f).head(cfg.max_slots) for f in splits.validation]

    def show(rec: dict[str, Any]) -> None:
        log(f"[{task}] {c.name} seed {j}: episode {rec['episode'] + 1}/{pcfg.episodes} lambda "
            f"{rec['lambda1']:.3g}/{rec['lambda2']:.3g} load -{rec['load_reduction_pct']:.1f}% "
            f"increase {rec['angle_increase_pct']:.5f}/{rec['velocity_increase_pct']:.5f} %")

    def sidecar(_: TrainResult) -> dict[str, Any]:
        # the stage's sidecar records no versions: its directory name is keyed by the package version
        return {"task": task, "constraint": c.name, "config": pcfg.as_dict(), "train_seed": j}

    res, wall = train_and_save(trajs, c, pcfg, cfg.replay, stage, sidecar, show, train_seed=j, select_trajs=select)
    info = {"wall_s": wall, "final_lambdas": final_lambdas(res),
            "train_episodes": [f.name for f in splits.train], "selection": res.selection}
    atomic_write(stage / "train.json", lambda f: f.write(json.dumps(info, indent=2) + "\n"), binary=False)
    log(f"[{task}] {c.name} seed {j}: trained in {wall:.0f} s")


_STAGE_ERRORS = (OSError, ValueError, GscError, KeyError, TypeError)
"""What reading back a damaged stage file raises (the guarded loader's refusals are GscErrors; a checker's own
KeyError or TypeError on a shape it did not foresee)."""


def _stage_json(path: Path, check: Callable[[Any, str], Any], log: Log | None = None) -> Any | None:
    """A finished stage file, read back and checked by ``check(data, where)`` (which raises on a wrong shape):
    its value, or None when the file is missing or damaged (then the stage is unfinished and is redone; a
    damaged one is logged in one line naming the file and what is wrong)."""
    if not path.exists():
        return None
    try:
        return check(load_json(path, "stage file", where=path.name), path.name)
    except _STAGE_ERRORS as exc:
        if log is not None:
            log(f"{path} is damaged ({' '.join(str(exc).split()) or type(exc).__name__}); redoing its stage")
        return None


def _check_train_info(d: Any, where: str) -> dict[str, Any]:
    """train.json: the wall time, final multipliers, episodes and selection of a :class:`TrainingRecord`."""
    if not isinstance(d, dict):
        raise GscError(f"field {where}: expected an object, found {type(d).__name__}")
    TrainingRecord.from_json({"constraint": "", "stage": "", "curves": [], **d}, where)
    if not all(isinstance(x, (int, float)) for x in d["final_lambdas"]):
        raise GscError(f"field {where}/final_lambdas: expected numbers")
    return d


def _check_curves(d: Any, where: str) -> list[dict[str, Any]]:
    """curves.json: one object of numbers per training episode."""
    if not isinstance(d, list) or not all(isinstance(x, dict) for x in d):
        raise GscError(f"field {where}: expected a list of objects (one per training episode)")
    return d


def _check_eval(d: Any, where: str) -> tuple[dict[str, VariantSummary], float]:
    """eval_*.json: every variant's summary and the wall time."""
    if not isinstance(d, dict) or not isinstance(d.get("variants"), dict):
        raise GscError(f"field {where}/variants: expected an object of variant summaries")
    wall = d.get("wall_s")
    if not isinstance(wall, (int, float)) or isinstance(wall, bool):
        raise GscError(f"field {where}/wall_s: expected a number")
    return {v: VariantSummary.from_json(x, f"{where}/variants/{v}") for v, x in d["variants"].items()}, float(wall)


def _tune_checker(cfg: SweepConfig) -> Callable[[Any, str], dict[str, Any]]:
    """tune_*.json: per family of the sweep, per constraint, a :class:`TunedParameter`; and the wall time."""
    def check(d: Any, where: str) -> dict[str, Any]:
        if not isinstance(d, dict) or not isinstance(d.get("wall_s"), (int, float)):
            raise GscError(f"field {where}/wall_s: expected a number")
        for family in cfg.baselines:
            per_c = d.get(family)
            if not isinstance(per_c, dict):
                raise GscError(f"field {where}/{family}: expected an object of constraints")
            for c in cfg.constraints:
                TunedParameter.from_json({**(per_c.get(c.name) or {}), "family": family}, f"{where}/{family}/{c.name}")
            if "frontier" in per_c:
                check_frontier(per_c["frontier"], f"{where}/{family}/frontier")
        return d
    return check


FRONTIER_FIELDS = ("value", "load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct",
                   "mean_angle_error", "mean_velocity_error")
"""The numbers every point of a family's validation frontier holds (means over the validation runs)."""


def check_frontier(pts: Any, where: str) -> list[dict[str, Any]]:
    """A tune stage's frontier of one family: a list of points, each with the :data:`FRONTIER_FIELDS` as numbers
    and ``met_fraction`` (constraint name -> share); raises a GscError naming the field otherwise."""
    if not isinstance(pts, list):
        raise GscError(f"field {where}: expected a list of points")
    for i, pt in enumerate(pts):
        if not isinstance(pt, dict):
            raise GscError(f"field {where}[{i}]: expected an object")
        for k in FRONTIER_FIELDS:
            x = pt.get(k)
            if not isinstance(x, (int, float)) or isinstance(x, bool) or not np.isfinite(x):
                raise GscError(f"field {where}[{i}]/{k}: expected a finite number")
        if not isinstance(pt.get("met_fraction", {}), dict):
            raise GscError(f"field {where}[{i}]/met_fraction: expected an object of constraint -> share")
    return pts


def _train_done(stage: Path, task: str, log: Log | None = None) -> bool:
    """A training stage is finished when its train.json and curves.json read back and its policy loads."""
    if _stage_json(stage / "train.json", _check_train_info, log) is None:
        return False
    if _stage_json(stage / "curves.json", _check_curves, log) is None:
        return False
    try:
        load_checkpoint(stage / "policy.pt", task=task)
    except GscError as exc:
        if log is not None:
            log(f"{stage / 'policy.pt'} is damaged ({exc}); redoing its stage")
        return False
    return True


def _stderr_log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _job(kind: str, task: str, c: Constraint | None, cfg: SweepConfig, path: Path, splits: Splits, j: int) -> None:
    """One stage in a worker process (one Pinocchio thread each, so that two workers share two cores)."""
    import torch  # noqa: PLC0415 - optional and heavy (see run_sweep_store)

    torch.set_num_threads(1)
    if kind == "train":
        assert c is not None
        _do_train(task, c, cfg, path, splits, _stderr_log, j)
    else:
        _do_tune(task, cfg, path, splits, _stderr_log)


def _train_cells(cfg: SweepConfig) -> list[tuple[Constraint, int]]:
    """(constraint, training seed) of every policy a task trains: each sweep constraint and each Pareto
    constraint x every training seed."""
    return [(c, j) for c in (*cfg.constraints, *pareto_constraints(cfg)) for j in range(cfg.train_seeds)]


def _one_thread(cfg: SweepConfig) -> SweepConfig:
    """The config a sweep's stages run with, in worker processes and in the sweep's own (``--jobs 1``, a stage
    redone after its worker failed): the twins' dynamics on one thread. A stage's replays are small batches, which
    a second thread does not speed up, and on a busy machine OpenMP's spinning second thread makes a replay about 10x
    slower (docs/notebook.md, 'Replay: OpenMP's waiting policy'); the numbers do not depend on it (``threads`` is not
    part of any stage's key)."""
    return replace(cfg, replay=replace(cfg.replay, threads=1))


def _dataset_manifests(cfg: SweepConfig) -> list[Path]:
    return [d / "manifest.json" for d in (cfg.dataset, cfg.test_dataset) if d is not None]


def _run_pending_in_parallel(cfg: SweepConfig, out: Path, log: Log, pool: Pool | None) -> None:
    """Run every unfinished training and tuning stage, and then each task's evaluation, in ``pool`` (None:
    ``cfg.jobs`` local worker processes, made only when there are at least two stages to run).

    The stages write the same files as in-process runs, so the per-task loop then finds them done; a stage
    whose worker fails is left unfinished and redone (and its error reported) in-process.
    """
    pending: Pending = []
    for task in cfg.tasks:
        try:
            splits = dataset_splits(cfg.dataset, task, need_test=cfg.final)
        except GscError:
            continue  # reported by the per-task loop
        inputs = _inputs(splits, cfg.final)
        if cfg.baselines:
            path = _tune_path(task, cfg, out, inputs)
            if _stage_json(path, _tune_checker(cfg), log) is None:
                pending.append(("tune", task, None, path, splits, 0))
        for c, j in _train_cells(cfg):
            stage = _train_stage(task, c, cfg, out, inputs, j)
            if not _train_done(stage, task, log):
                pending.append(("train", task, c, stage, splits, j))
    tasks = [t for t in cfg.tasks if any(p[1] == t for p in pending)]
    if not pending or (pool is None and len(pending) + len(tasks) < 2):
        return
    if pool is None:
        with running(open_pool(ExecutorConfig(), cfg.jobs)) as local:
            _run_stages(cfg, out, log, local, pending, tasks)
    else:
        _run_stages(cfg, out, log, pool, pending, tasks)


Pending = list[tuple[str, str, Constraint | None, Path, Splits, int]]


def _run_stages(cfg: SweepConfig, out: Path, log: Log, pool: Pool, pending: Pending, tasks: list[str]) -> None:
    """Submit the training and tuning stages, and each task's evaluation once its own stages are done; log a
    progress line as each finishes (the same lines whichever executor runs them)."""
    wcfg = _one_thread(cfg)
    # Longest first: training stages, then tuning; each task's evaluation (and its studies) follows in a worker
    # as soon as that task's own stages are done, so that the tasks' evaluations overlap other tasks' training.
    pending.sort(key=lambda p: p[0] != "train")
    total = len(pending) + len(tasks)
    log(f"running {len(pending)} training and tuning stages and {len(tasks)} evaluations in {pool.where}")
    t0 = time.perf_counter()
    futs = {pool.submit(_job, kind, task, c, wcfg, path, splits, j, name=_stage_label(kind, task, c, j)): (kind, task)
            for kind, task, c, path, splits, j in pending}
    left = {t: sum(p[1] == t for p in pending) for t in tasks}
    done = 0
    while futs:
        f = next(as_completed(futs))
        kind, task = futs.pop(f)
        done += 1
        try:
            f.result()
        except Exception as exc:  # noqa: BLE001 - the stage is redone in-process, where its error is reported
            log(f"[{task}] {kind} stage failed in its worker ({error_text(exc)}); redoing it here")
        el = time.perf_counter() - t0
        running = min(len(futs), pool.workers)
        log(f"stages: {done}/{total} done, {running} running, {len(futs) - running} pending, {el:.0f} s"
            + (f", about {el / done * (total - done):.0f} s left" if done < total else ""))
        if kind != "task":
            left[task] -= 1
            if left[task] == 0:
                futs[pool.submit(_task_job, task, wcfg, out, name=_stage_label("evaluate", task, None, 0))] = (
                    "task", task)


def _stage_label(kind: str, task: str, c: Constraint | None, j: int) -> str:
    """A stage's name on the cluster (Ray's dashboard and state API): ``train push_pull strict s0``."""
    return f"{kind} {task}" + ("" if c is None else f" {c.name} s{j}")


def _task_job(task: str, cfg: SweepConfig, out: Path) -> None:
    """A task's evaluation, trace and studies in a worker (its stages are done): writes their stage files,
    which the per-task loop of the sweep then reuses."""
    import torch  # noqa: PLC0415 - optional and heavy (see run_sweep_store)

    torch.set_num_threads(1)
    _run_task(task, cfg, out, _stderr_log, {})


def protocol(cfg: SweepConfig) -> dict[str, Any]:
    """The evaluation protocol of a sweep, as its results store records it."""
    return {
        "splits": "the dataset manifest's: train episodes train, validation episodes select PPDQN's snapshot and "
                  "tune the baselines, test episodes are evaluated by a final run only (sweep --final, recorded in "
                  "the test ledger); no test episode enters a training, selection or tuning stage",
        "evaluated_split": evaluated_split(cfg.final),
        "evaluated": ("the test split: a final run, recorded in the test ledger" if cfg.final else
                      "the validation split (no --final): the episodes that also selected the snapshots and tuned "
                      "the baselines, under other channel seeds; optimistic, not a result to report"),
        "training_seeds": list(range(cfg.train_seeds)),
        "channel_seeds": {
            "evaluation": f"0..{cfg.eval_seeds - 1} (+ k x {EPISODE_SEED_STRIDE} on the k-th evaluated episode)",
            "training": f"{TRAIN_SEED_BASE} + {TRAIN_SEED_STRIDE} j up for training seed j",
            "selection": f"{SELECT_SEED_BASE}..{SELECT_SEED_BASE + cfg.ppdqn.select_seeds - 1} "
                         f"(+ k x {EPISODE_SEED_STRIDE} on the k-th validation episode)",
            "tuning": f"{TUNE_SEED_BASE}..{TUNE_SEED_BASE + cfg.tune_seeds - 1} "
                      f"(+ k x {EPISODE_SEED_STRIDE} on the k-th validation episode)",
        },
        "intervals": {
            "single policy": "95 % over channel seeds, clustered by episode (CR1, t with episodes - 1 dof)",
            "learned policy": "95 % t-interval across training seeds of each seed's mean (one seed: clustered)",
            "paired": "mean paired difference against the best non-learning baseline on the same runs; t across "
                      "training seeds (one seed: clustered by episode)",
        },
        "best_baseline": "per constraint, the tuned baseline with the highest load reduction on its tuning "
                         "(validation) runs",
        "meets": f"a training seed's policy meets its constraint on >= {MEET_SHARE:.0%} of its test runs",
        "settings": "chosen on the training and validation splits (docs/notebook.md)",
        "error_reference": {"setting": cfg.replay.error_reference,
                            "meaning": "every error is the twin's estimate against this reference: truth (the log's "
                                       "truth topic), smoothed (a non-causal smoother of the readings) or readings; "
                                       "each task's error_reference names the one its test runs used"},
    }


def _run_task(task: str, cfg: SweepConfig, out: Path, log: Log, walls: dict[str, float]) -> TaskResult:
    """Train (or reuse) the policies of one task, evaluate every variant on the test split, write the trace."""
    splits = dataset_splits(cfg.dataset, task, need_test=cfg.final)
    inputs = _inputs(splits, cfg.final)
    eval_files = evaluated_files(splits, cfg.final)
    training: dict[str, TrainingRecord] = {}
    seeded: dict[str, tuple[Any, Constraint]] = {}  # <variant>#s<j> -> (net, constraint)
    stage_names: dict[str, str] = {}

    def trained(c: Constraint, j: int) -> tuple[Any, Path, dict[str, Any]]:
        stage = _train_stage(task, c, cfg, out, inputs, j)
        if _train_done(stage, task, log):
            log(f"[{task}] {c.name} seed {j}: trained policy reused ({stage.name})")
        else:
            _do_train(task, c, cfg, stage, splits, log, j)
        net, _ = load_checkpoint(stage / "policy.pt", task=task)
        info = _check_train_info(load_json(stage / "train.json", "stage file"), "train.json")
        walls[f"train {task} {c.name} seed {j}"] = info["wall_s"]
        return net, stage, info

    for c in cfg.constraints:
        for j in range(cfg.train_seeds):
            net, stage, info = trained(c, j)
            key = f"{variant_name(c)}{SEED_TAG}{j}"
            seeded[key] = (net, c)
            stage_names[key] = stage.name
            curves = load_json(stage / "curves.json", "stage file")
            training[variant_name(c) if j == 0 else key] = TrainingRecord(
                constraint=c.name, stage=stage.name, curves=curves, train_seed=j, variant=variant_name(c),
                validation_episodes=[f.name for f in splits.validation], **info)

    tuned = _tune_stage(task, cfg, out, log, walls, splits, inputs) if cfg.baselines else {}
    validation = _validation_stage(task, cfg, out, log, walls, splits, inputs, seeded, stage_names)
    infeasible = {variant_name(c): why for c in cfg.constraints if (why := learned_infeasible(
        [r for r in training.values() if r.variant == variant_name(c)], c)) is not None}
    for v, why in infeasible.items():
        log(f"[{task}] {v}: infeasible ({why})")
    matched_nets, matches, matched_note = (_matched_nets(tuned, validation, cfg, infeasible) if cfg.baselines
                                           else ({}, {}, None))
    if matched_note:
        log(f"[{task}] {matched_note}")
    baselines: Nets = {}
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
                            f"{FAMILIES[family].hi:g}] met the constraint on the tuning (validation) runs")
            else:
                baselines[vname] = (partial(make_baseline, family, r["value"]), c)

    ekey = _hash({"task": task, "nets": stage_names,
                  "baselines": {v: [x[0].args, x[1].name] for v, x in baselines.items()},
                  "matched": {v: [x[0].args, x[1].name] for v, x in matched_nets.items()},
                  "eval": inputs["eval"],
                  "seeds": cfg.eval_seeds, "replay": _replay_key(cfg), "max_slots": cfg.max_slots,
                  "v": __version__})
    epath = out / "stages" / f"eval_{task}_{ekey}.json"
    stored = _stage_json(epath, _check_eval, log)
    if stored is not None:
        variants, eval_wall_s = stored
        log(f"[{task}] evaluation reused ({epath.name})")
    else:
        log(f"[{task}] evaluating on the {evaluated_split(cfg.final)} split "
            f"({', '.join(f.name for f in eval_files)}) x {cfg.eval_seeds} channel seeds")
        t0 = time.perf_counter()
        ev = evaluate_policies(eval_files, {**seeded, **baselines, **matched_nets}, range(cfg.eval_seeds),
                               cfg.replay, cfg.max_slots, stages=stage_names)
        at_match = {k: ev.pop(k) for k in list(ev) if k.endswith(MATCH_TAG)}
        variants = {**_with_paired(ev, tuned, cfg), **at_match}
        eval_wall_s = time.perf_counter() - t0
        text = json.dumps({"variants": {v: x.to_json() for v, x in variants.items()}, "wall_s": eval_wall_s},
                          indent=2, default=float) + "\n"
        atomic_write(epath, lambda f: f.write(text), binary=False)
    at_match = {k: variants.pop(k) for k in list(variants) if k.endswith(MATCH_TAG)}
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
    for c in cfg.constraints:
        # an infeasible cell (no candidate network, or no baseline parameter, met c on the validation runs)
        # falls back to FS alone or to Wireless, as the validation runs say
        fs_share = fs_validation_share(validation, c)
        v = variant_name(c)
        if v in infeasible and v in variants:
            variants[v] = replace(variants[v], infeasible=fallback(infeasible[v], fs_share))
        for family in cfg.baselines:
            b = baseline_name(family, c)
            if b in unmet:
                variants[b] = replace(variants[b], infeasible=fallback(unmet[b].not_met or "", fs_share))
    # the trace and the test study use every learned cell's training seed 0 (the Pareto and condition studies use
    # every seed's)
    nets: Nets = {variant_name(c): seeded[f"{variant_name(c)}{SEED_TAG}0"] for c in cfg.constraints}
    nets.update(baselines)
    tpath = out / "stages" / f"trace_{task}_{ekey}.npz"
    if not tpath.exists():
        _write_trace(tpath, eval_files[0], nets, cfg)
    pareto = test = study = None
    if cfg.pareto:
        # FS&PPDQN under every constraint, the sweep's own and the Pareto study's extra ones, each training
        # seed's policy (``<variant>#s<j>``): each point is the mean across the seeds, each seed's beside it
        ppdqn = dict(seeded)
        stages = [stage_names[k] for k in ppdqn]
        for c in pareto_constraints(cfg):
            for j in range(cfg.train_seeds):
                net, stage, _ = trained(c, j)
                ppdqn[f"{variant_name(c)}{SEED_TAG}{j}"] = (net, c)
                stages.append(stage.name)
        pkey = {"ekey": ekey, "study_seeds": cfg.study_seeds, "grid": {f: PARETO_GRID[f] for f in cfg.baselines},
                "ppdqn": stages}
        pareto = _cached(out, f"pareto_{task}", pkey, log, ParetoStudy,
                         lambda: _pareto(eval_files, cfg, log, task, ppdqn))
    if cfg.test_dataset is not None:
        # the dataset's own test split is left out unless this is a final run
        seen = {g.resolve() for g in splits.train + splits.validation + ([] if cfg.final else splits.test)}
        test_files = [f for f in _all_episodes(cfg.test_dataset, task) if f.resolve() not in seen]
        if not test_files:
            raise GscError(f"test dataset {cfg.test_dataset} has no episodes of {task} besides the training and "
                           "validation ones")
        test = _cached(out, f"test_{task}", {"ekey": ekey, "files": _files_digest(test_files)}, log, TestStudy,
                       lambda: _test(test_files, nets, cfg, log, task))
    conds = study_conditions(cfg)
    if conds:
        # the conditions replay every training seed's learned policy (``<variant>#s<j>``): each learned variant's
        # figures are then the mean across the seeds, with each seed's beside them, as in the evaluation
        learned = {variant_name(c) for c in cfg.constraints}
        study_nets: Nets = {**{k: x for k, x in nets.items() if k not in learned}, **seeded}
        study = _cached(out, f"study_{task}", {"ekey": ekey, "conds": [c[0] for c in conds],
                                               "study_seeds": cfg.study_seeds, "train_seeds": cfg.train_seeds},
                        log, ConditionStudy, lambda: _study(eval_files, study_nets, conds, cfg, log, task))
    return TaskResult(
        variants=variants, training=training,
        trace=TraceRef(file=f"stages/{tpath.name}", episode=eval_files[0].name, seed=TRACE_SEED),
        logs=[str(f) for f in splits.train + splits.validation + eval_files],
        train_episodes=[f.name for f in splits.train], eval_episodes=[f.name for f in eval_files],
        disjoint_episodes=set(splits.train + splits.validation).isdisjoint(eval_files),
        pareto=pareto, test=test, study=study,
        validation_episodes=[f.name for f in splits.validation],
        allowances=allowances(variants.get("wireless"), cfg.constraints, variants.get("wired")),
        error_reference=references_text(log_reference(f, cfg.replay.error_reference) for f in eval_files),
        validation={v: _slim(x) for v, x in validation.items()},
        matched=_matched_records(matches, cfg, at_match, variants) if matches else None, matched_note=matched_note,
    )


def _validation_stage(task: str, cfg: SweepConfig, out: Path, log: Log, walls: dict[str, float], splits: Splits,
                      inputs: dict[str, Any], seeded: Nets, stage_names: dict[str, str]) -> dict[str, VariantSummary]:
    """Wired, Wireless, FS and every learned policy (each training seed) on the validation episodes under the
    tuning channel seeds, the runs the baselines were tuned on (``stages/validate_<task>_<hash>.json``, reused
    when done): FS alone's share of them within each constraint decides an infeasible cell's fallback, and the
    learned policies' mean errors on them are what the matched-error comparison matches."""
    key = _hash({"task": task, "nets": stage_names, "validation": inputs["validation"], "seeds": cfg.tune_seeds,
                 "replay": _replay_key(cfg), "max_slots": cfg.max_slots, "v": __version__})
    path = out / "stages" / f"validate_{task}_{key}.json"
    stored = _stage_json(path, _check_eval, log)
    if stored is not None:
        log(f"[{task}] validation runs reused ({path.name})")
        variants, wall = stored
    else:
        log(f"[{task}] replaying FS and the learned policies on the validation split x {cfg.tune_seeds} tuning "
            "channel seeds")
        t0 = time.perf_counter()
        variants = evaluate_policies(splits.validation, seeded, range(TUNE_SEED_BASE, TUNE_SEED_BASE + cfg.tune_seeds),
                                     cfg.replay, cfg.max_slots, stages=stage_names)
        wall = time.perf_counter() - t0
        text = json.dumps({"variants": {v: x.to_json() for v, x in variants.items()}, "wall_s": wall},
                          indent=2, default=float) + "\n"
        atomic_write(path, lambda f: f.write(text), binary=False)
    walls[f"validate {task}"] = wall
    return variants


def allowances(wireless: VariantSummary | None, constraints: Sequence[Constraint],
               wired: VariantSummary | None = None) -> dict[str, dict[str, float | None]]:
    """Per constraint, its allowed increases as multiples of the Wireless twin's mean error on the same runs
    (``angle_x_wireless``, ``velocity_x_wireless``) and, given Wired's summary of the same runs, of the
    Wired-to-Wireless gap, Wireless's mean error minus Wired's (``angle_x_gap``, ``velocity_x_gap``; None for a
    gap that is zero or negative: there is no gap to be a multiple of), with the gaps (``angle_gap``,
    ``velocity_gap``). A relative constraint's allowance is its share of the mean Wireless error (the mean of
    the per-run allowances)."""
    if wireless is None:
        return {}
    wq, wdq = wireless.mean.get("mean_angle_error"), wireless.mean.get("mean_velocity_error")
    if not wq or not wdq:
        return {}
    gaps: tuple[float, float] | None = None
    if wired is not None:
        rq, rdq = wired.mean.get("mean_angle_error"), wired.mean.get("mean_velocity_error")
        if rq is not None and rdq is not None:
            gaps = (float(wq - rq), float(wdq - rdq))
    out: dict[str, dict[str, float | None]] = {}
    for c in constraints:
        a, v = (c.angle_pct / 100, c.velocity_pct / 100) if c.relative else (c.delta_q / wq, c.delta_dq / wdq)
        entry: dict[str, float | None] = {"angle_x_wireless": float(a), "velocity_x_wireless": float(v)}
        if gaps is not None:
            allowed = (float(a * wq), float(v * wdq))  # the allowed increases in the errors' own unit
            entry.update({"angle_gap": gaps[0], "velocity_gap": gaps[1],
                          "angle_x_gap": allowed[0] / gaps[0] if gaps[0] > 0 else None,
                          "velocity_x_gap": allowed[1] / gaps[1] if gaps[1] > 0 else None})
        out[c.name] = entry
    return out


def fs_validation_share(validation: dict[str, VariantSummary] | None, c: Constraint) -> float | None:
    """Share of FS alone's validation runs within ``c`` (None: no FS runs on the validation episodes)."""
    fs = (validation or {}).get("fs")
    if fs is None or not fs.per_seed:
        return None
    return float(np.mean([constraint_met(r, c) for r in fs.per_seed]))


def fallback(reason: str, fs_share: float | None) -> Fallback:
    """What stands in for an infeasible sender: FS alone where it meets the constraint on at least
    :data:`~gsc_replay.results.MEET_SHARE` of the validation runs (every FS-based sender only removes FS's
    messages, so FS is the most such a sender can keep), else Wireless (every message, 0 % load reduction)."""
    if fs_share is not None and fs_share >= MEET_SHARE:
        return Fallback(reason, "fs", f"FS alone meets it on {100 * fs_share:.0f} % of the validation runs", fs_share)
    basis = ("FS alone was not run on the validation episodes" if fs_share is None else
             f"FS alone meets it on only {100 * fs_share:.0f} % of the validation runs, below "
             f"{100 * MEET_SHARE:.0f} %")
    return Fallback(reason, "wireless", basis + ", so every message is sent", fs_share)


def learned_infeasible(records: Sequence[TrainingRecord], c: Constraint) -> str | None:
    """Why a learned cell is infeasible, or None: it is when no candidate network of any of its training seeds
    met ``c`` on every validation run (:func:`~gsc_replay.study.training.selection_met`); a cell whose
    selections recorded nothing (``select = 'last'``) is not judged."""
    mets = [selection_met(r.selection) for r in records]
    if not records or any(m is not False for m in mets):
        return None
    n = sum(len((r.selection or {}).get("candidates") or ()) for r in records)
    return (f"no candidate network ({n} over {len(records)} training seeds) met {c.name} on every validation run "
            "of its snapshot selection")


@dataclass(frozen=True)
class Match:
    """Where a family's validation frontier reaches a given error share (:func:`match_on_frontier`)."""

    value: float | None
    """The interpolated parameter (None: the frontier does not reach the share)."""
    evaluated: float | None
    """The parameter to evaluate: ``value``, rounded to the nearest integer >= 1 for an integer family."""
    load_reduction_pct: float | None
    """The frontier's load reduction at the share (interpolated)."""
    note: str | None = None


def frontier_share(pt: dict[str, Any], c: Constraint) -> float:
    """A frontier point's error as the larger of its two mean increases, each over what ``c`` allows it."""
    return worst_share(pt, c)


def match_on_frontier(frontier: Sequence[dict[str, Any]], c: Constraint, share: float,
                      integer: bool = False) -> Match:
    """The parameter at which a family's validation frontier has error share ``share`` (decision record 0035).

    The points are taken in parameter order; between every two neighbours whose shares bracket ``share`` the
    parameter and the load reduction are interpolated linearly in the share. Of several such crossings (a
    frontier whose error does not grow with the parameter) the one with the highest interpolated load reduction
    is kept: the family's best at that error on the validation runs. A share outside the frontier's range gives
    no value and a note."""
    pts = sorted(frontier, key=lambda p: float(p["value"]))
    if not pts:
        return Match(None, None, None, "empty frontier")
    shares = [frontier_share(p, c) for p in pts]
    best: tuple[float, float] | None = None  # (load reduction, value)
    for i, (p, sh) in enumerate(zip(pts, shares, strict=True)):
        if sh == share:
            cand = (float(p["load_reduction_pct"]), float(p["value"]))
            best = cand if best is None or cand[0] > best[0] else best
        if i + 1 == len(pts):
            break
        q, sq = pts[i + 1], shares[i + 1]
        if min(sh, sq) < share < max(sh, sq):
            t = (share - sh) / (sq - sh)
            lp, lq = float(p["load_reduction_pct"]), float(q["load_reduction_pct"])
            cand = (lp + t * (lq - lp), float(p["value"]) + t * (float(q["value"]) - float(p["value"])))
            best = cand if best is None or cand[0] > best[0] else best
    if best is None:
        return Match(None, None, None, f"its validation error shares span {min(shares):.3g} to {max(shares):.3g} "
                                       f"of the allowance; the learned policy's is {share:.3g}")
    load, value = best
    evaluated = float(max(1, int(np.floor(value + 0.5)))) if integer else value
    return Match(value, evaluated, load)


MATCH_TAG = "@matched"
"""A baseline ``<variant>@matched`` in the evaluation is that family at the learned policy's validation error."""


def _matched_nets(tuned: dict[str, Any], validation: dict[str, VariantSummary], cfg: SweepConfig,
                  infeasible: dict[str, str]) -> tuple[Nets, dict[str, list[tuple[str, float, Match]]], str | None]:
    """The matched-error baselines to evaluate on the test runs (``<baseline>@matched`` -> its policy), per
    learned variant its (family, share, match) list, and a note when some or all families have no frontier
    (the tune stage did not record one) or a learned cell is infeasible."""
    with_frontier = [f for f in cfg.baselines if isinstance(tuned.get(f), dict) and "frontier" in tuned[f]]
    without = [f for f in cfg.baselines if f not in with_frontier]
    note = None
    if without:
        note = (f"no matched-error comparison for {', '.join(FAMILIES[f].label for f in without)}: the baseline "
                "tuning recorded no frontier (the family's grid of parameters on the validation runs)")
    nets: Nets = {}
    per: dict[str, list[tuple[str, float, Match]]] = {}
    if not with_frontier:
        return nets, per, note
    for c in cfg.constraints:
        v = variant_name(c)
        s = validation.get(v)
        if s is None or v in infeasible:
            continue
        share = worst_share(s.mean, c)
        for fam in with_frontier:
            m = match_on_frontier(tuned[fam]["frontier"], c, share, FAMILIES[fam].integer)
            per.setdefault(v, []).append((fam, share, m))
            if m.evaluated is not None:
                nets[baseline_name(fam, c) + MATCH_TAG] = (partial(make_baseline, fam, m.evaluated), c)
    return nets, per, note


def _matched_records(per: dict[str, list[tuple[str, float, Match]]], cfg: SweepConfig,
                     summaries: dict[str, VariantSummary],
                     learned: dict[str, VariantSummary] | None = None) -> dict[str, list[MatchedBaseline]]:
    """The store's matched-error records: each match with its test summary (no per-run records) and, given the
    learned policies' summaries with their runs, the learned policy against it on the same runs."""
    by_name = {variant_name(c): c for c in cfg.constraints}
    out: dict[str, list[MatchedBaseline]] = {}
    for v, ms in per.items():
        c = by_name[v]
        out[v] = []
        for fam, share, m in ms:
            x = summaries.get(baseline_name(fam, c) + MATCH_TAG)
            mine = (learned or {}).get(v)
            out[v].append(MatchedBaseline(
                family=fam, learned=v, share=float(share), value=m.evaluated, interpolated_value=m.value,
                validation_load_reduction_pct=m.load_reduction_pct, summary=None if x is None else _slim(x),
                note=m.note, paired=None if x is None or mine is None else paired_difference(
                    mine, x, baseline_name(fam, c) + MATCH_TAG)))
    return out


def best_baselines(tuned: dict[str, Any], constraints: Sequence[Constraint]) -> dict[str, str]:
    """Constraint name -> the baseline variant with the highest load reduction on its tuning (validation) runs
    among the families tuned under it (chosen without the test runs)."""
    out = {}
    for c in constraints:
        cands = [(r[c.name]["training_load_reduction_pct"], fam) for fam, r in tuned.items()
                 if fam != "wall_s" and r[c.name]["value"] is not None]
        if cands:
            out[c.name] = baseline_name(max(cands)[1], c)
    return out


def _with_paired(variants: dict[str, VariantSummary], tuned: dict[str, Any],
                 cfg: SweepConfig) -> dict[str, VariantSummary]:
    best = best_baselines(tuned, cfg.constraints) if tuned else {}
    out = dict(variants)
    for v, s in variants.items():
        ref = best.get(s.constraint.name) if s.constraint is not None else None
        if ref is None or ref == v or ref not in variants:
            continue
        p = paired_difference(s, variants[ref], ref)
        if p is not None:
            out[v] = replace(s, paired=p)
    return out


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
    stored = _stage_json(path, record.from_json, log)
    if stored is not None:
        log(f"{name}: reused ({path.name})")
        return stored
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
    constraints (``variant -> (net, constraint)``; ``<variant>#s<j>`` for training seed j, whose figures are
    then the mean across the seeds with each seed's beside them), on the held-out episodes."""
    ppdqn = ppdqn or {}
    constraints = {v.partition(SEED_TAG)[0]: c for v, (_, c) in ppdqn.items()}
    log(f"[{task}] Pareto study: {', '.join(cfg.baselines) or 'no baselines'}, FS&PPDQN under "
        f"{len(constraints)} constraints ({len(ppdqn)} policies) x {cfg.study_seeds} seeds")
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
                      for v, c in constraints.items()), key=lambda p: p.scale)
    return ParetoStudy(families=families, ppdqn=learned, seeds=cfg.study_seeds, episodes=[f.name for f in eval_files])


def _all_episodes(dataset: Path, task: str) -> list[Path]:
    """Every episode of ``task`` in a dataset (split or not), in seed order."""
    eps = sorted((e for e in load_manifest(dataset)["episodes"] if e["task"] == task), key=lambda e: e["seed"])
    return [dataset / e["file"] for e in eps]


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
    cons = [{"name": c.name, "d": [c.angle_pct, c.velocity_pct, c.relative]} for c in cfg.constraints]
    key = _hash({"task": task, "families": list(cfg.baselines), "constraints": cons,
                 "validation": inputs["validation"],
                 "seeds": cfg.tune_seeds, "margin": cfg.tune_margin, "search": "grid", "frontier": True,
                 "replay": _replay_key(cfg),
                 "max_slots": cfg.max_slots, "v": __version__})
    return out / "stages" / f"tune_{task}_{key}.json"


def _do_tune(task: str, cfg: SweepConfig, path: Path, splits: Splits, log: Log) -> None:
    """Tune every baseline family for every constraint on the validation episodes and seeds; write ``path``."""
    trajs = [load_trajectory(f) for f in splits.validation]
    seeds = list(range(TUNE_SEED_BASE, TUNE_SEED_BASE + cfg.tune_seeds))
    tuned: dict[str, Any] = {}
    t0 = time.perf_counter()
    # every family's grid in the same replays (the same results as one family at a time, faster), with each
    # family's validation frontier for the matched-error comparison
    tuned.update(tune_families(cfg.baselines, trajs, cfg.constraints, seeds, cfg.replay, rounds=cfg.tune_rounds,
                               max_slots=cfg.max_slots, margin=cfg.tune_margin, frontier=True))
    for family in cfg.baselines:
        log(f"[{task}] tuned {FAMILIES[family].label}: " + ", ".join(
            f"{c.name}: {FAMILIES[family].param} = {r['value'] if r['value'] is not None else 'none meets it'}"
            for c in cfg.constraints for r in (tuned[family][c.name],)))
    tuned["wall_s"] = time.perf_counter() - t0
    atomic_write(path, lambda f: f.write(json.dumps(tuned, indent=2) + "\n"), binary=False)


def _tune_stage(task: str, cfg: SweepConfig, out: Path, log: Log, walls: dict[str, float], splits: Splits,
                inputs: dict[str, Any]) -> dict[str, Any]:
    """The tuned parameters of every baseline family (reused when the stage is done): the tune stage's JSON,
    ``family -> constraint name -> {"value", "met_fraction", ...}`` and ``wall_s``."""
    path = _tune_path(task, cfg, out, inputs)
    tuned = _stage_json(path, _tune_checker(cfg), log)
    if tuned is not None:
        log(f"[{task}] baseline tuning reused ({path.name})")
    else:
        _do_tune(task, cfg, path, splits, log)
        tuned = load_json(path, "stage file")
    walls[f"tune baselines {task}"] = tuned["wall_s"]
    return tuned


TRACE_SEED = 0
"""The evaluation channel seed whose per-slot traces the report plots (first held-out episode)."""


def _write_trace(path: Path, eval_file: Path, nets: Nets, cfg: SweepConfig,
                 load: Callable[[Path], Trajectory] | None = None) -> None:
    """Per-slot bytes, errors and phases of every variant on one held-out episode and seed, as ``.npz``
    (``load`` reads the episode, as in :func:`~gsc_replay.study.training.evaluate_policies`)."""
    traj = (load or load_trajectory)(eval_file).head(cfg.max_slots)
    variants = tuple(v for v in ("wired", "wireless", "fs", *nets) if v != "fs" or not traj.missing_for_fs())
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
