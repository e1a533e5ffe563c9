"""``gsc-replay sweep``: every variant of the paper on every task, trained where needed, evaluated on held-out data.

Stages and their files under the run directory (each written atomically, each
keyed by a hash of everything it depends on, so a re-run reuses what is done
and a killed run resumes at the first unfinished stage):

- ``stages/train_<task>_<constraint>_<hash>/``: the policy (``policy.pt`` +
  sidecar), ``curves.json``, ``train.json`` (wall time, lambdas);
- ``stages/eval_<task>_<hash>.json``: the held-out replay of every variant;
- ``results.json`` (format version 1): config, seeds, versions, git revision,
  per task and variant the metrics (means, 95 % intervals, per seed) and the
  share of evaluation runs that meet each learned variant's constraint;
- ``results.md`` and ``results.csv``: the paper's comparison table per task.

``results.json`` is what the report reads; the sweep never reads it back for
computing.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from . import __version__
from .baselines import FAMILIES, tune
from .baselines import make_policy as make_baseline
from .errors import GscError
from .fsutil import atomic_write
from .ppdqn import Constraint, PPDQNConfig, load_checkpoint, save_checkpoint, train
from .provenance import git_revision, package_versions
from .replay import ReplayConfig
from .training import TRAIN_SEED_BASE, evaluate_policies, split_episodes
from .trajectory import load_trajectory

RESULTS_VERSION = 1
VARIANT_NAMES = {"strict": "fs_ppdqn_sc", "relaxed": "fs_ppdqn_rc"}
METRICS = ("cumulative_load_bytes", "load_reduction_pct", "mean_angle_error", "angle_error_increase_pct",
           "mean_velocity_error", "velocity_error_increase_pct", "packets_sent", "packets_delivered")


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
    baselines: tuple[str, ...] = ("periodic", "delta", "shadow")
    """Non-learning policy families tuned per constraint and evaluated beside PPDQN (:mod:`gsc_replay.baselines`)."""
    tune_seeds: int = 3
    """Training channel seeds (from 10 000) per training episode for tuning the baselines."""

    def as_dict(self) -> dict:
        return {
            "tasks": list(self.tasks),
            "constraints": [{"name": c.name, "angle_pct": c.angle_pct, "velocity_pct": c.velocity_pct}
                            for c in self.constraints],
            "dataset": str(self.dataset),
            "eval_seeds": list(range(self.eval_seeds)),
            "train_channel_seeds_from": TRAIN_SEED_BASE,
            "ppdqn": self.ppdqn.as_dict(),
            "replay": self.replay.as_dict(),
            "max_slots": self.max_slots,
            "baselines": list(self.baselines),
            "tune_seeds": self.tune_seeds,
        }


def variant_name(c: Constraint) -> str:
    return VARIANT_NAMES.get(c.name, "fs_ppdqn_" + c.name.replace("(", "_").replace(")", "").replace(",", "_"))


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _files_digest(files) -> list:
    from .logs.dataset import sha256_file  # noqa: PLC0415

    return [(f.name, sha256_file(f)) for f in files]


def run_sweep(cfg: SweepConfig, out: Path, log=print) -> dict:
    """Run (or resume) the sweep into ``out``; returns the results store."""
    import torch  # noqa: PLC0415

    from .logs.dataset import load_manifest  # noqa: PLC0415

    torch.set_num_threads(1)
    load_manifest(cfg.dataset)  # a missing or broken dataset stops the sweep before any stage
    out = Path(out)
    (out / "stages").mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    tasks_out = {}
    failed = {}
    for task in cfg.tasks:
        try:
            tasks_out[task] = _run_task(task, cfg, out, log, walls)
        except GscError as exc:
            # A failed task is recorded and the others go on; the report says what is missing.
            log(f"[{task}] FAILED: {exc}")
            tasks_out[task] = {"error": str(exc)}
            failed[task] = str(exc)
    results = {
        "format_version": RESULTS_VERSION,
        "config": cfg.as_dict(),
        "provenance": {"gsc_replay": __version__, "git_revision": git_revision(), "packages": package_versions(),
                       "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        "wall_s": {**walls, "total (this invocation)": time.perf_counter() - t_start},
        "tasks": tasks_out,
        "failed": failed,
    }
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=2, default=float) + "\n"), binary=False)
    md, rows = tables(results)
    atomic_write(out / "results.md", lambda f: f.write(md), binary=False)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerows(rows)
    atomic_write(out / "results.csv", lambda f: f.write(buf.getvalue()), binary=False)
    return results


def _run_task(task: str, cfg: SweepConfig, out: Path, log, walls: dict) -> dict:
    """Train (or reuse) the policies of one task, evaluate every variant, write the report's trace."""
    train_files, eval_files = split_episodes(cfg.dataset, task)
    inputs = {"train": _files_digest(train_files), "eval": _files_digest(eval_files)}
    nets = {}
    training = {}
    for c in cfg.constraints:
        key = _hash({"task": task, "constraint": c.name, "d": [c.angle_pct, c.velocity_pct], "ppdqn": cfg.ppdqn.as_dict(),
                     "replay": cfg.replay.as_dict(), "inputs": inputs["train"], "max_slots": cfg.max_slots,
                     "v": __version__})
        stage = out / "stages" / f"train_{task}_{variant_name(c)}_{key}"
        done = stage / "train.json"
        if done.exists():
            net, _ = load_checkpoint(stage / "policy.pt", task=task)
            info = json.loads(done.read_text())
            log(f"[{task}] {c.name}: trained policy reused ({stage.name})")
        else:
            log(f"[{task}] {c.name}: training {cfg.ppdqn.episodes} episodes x {cfg.ppdqn.parallel} twins")
            trajs = [load_trajectory(f).head(cfg.max_slots) for f in train_files]
            t0 = time.perf_counter()

            def show(rec, task=task, c=c):
                log(f"[{task}] {c.name}: episode {rec['episode'] + 1}/{cfg.ppdqn.episodes} lambda "
                    f"{rec['lambda1']:.3g}/{rec['lambda2']:.3g} load -{rec['load_reduction_pct']:.1f}% "
                    f"increase {rec['angle_increase_pct']:.5f}/{rec['velocity_increase_pct']:.5f} %")

            res = train(trajs, c, cfg.ppdqn, cfg.replay, channel_seeds=range(TRAIN_SEED_BASE, 10**9), progress=show)
            wall = time.perf_counter() - t0
            stage.mkdir(parents=True, exist_ok=True)
            save_checkpoint(stage / "policy.pt", res.net, {"task": task, "constraint": c.name,
                                                            "config": cfg.ppdqn.as_dict()})
            atomic_write(stage / "curves.json", lambda f, r=res: f.write(json.dumps(r.curves, indent=2) + "\n"),
                         binary=False)
            info = {"wall_s": wall, "final_lambdas": [float(x) for x in res.lambdas],
                    "train_episodes": [f.name for f in train_files], "selection": res.selection}
            atomic_write(done, lambda f, i=info: f.write(json.dumps(i, indent=2) + "\n"), binary=False)
            net = res.net
        nets[variant_name(c)] = (net, c)
        curves = json.loads((stage / "curves.json").read_text())
        training[variant_name(c)] = {"constraint": c.name, "stage": stage.name, "curves": curves, **info}
        walls[f"train {task} {c.name}"] = info["wall_s"]

    tuned = _tune_stage(task, cfg, out, log, walls, train_files, inputs) if cfg.baselines else {}
    unmet = {}
    for family, per_c in tuned.items():
        if family == "wall_s":
            continue
        for c in cfg.constraints:
            r = per_c[c.name]
            vname = baseline_name(family, c)
            if r["value"] is None:
                unmet[vname] = {"constraint": {"name": c.name, "angle_pct": c.angle_pct, "velocity_pct": c.velocity_pct},
                                "tuned": {**r, "family": family},
                                "not_met": f"no {FAMILIES[family].param} in [{FAMILIES[family].lo:g}, "
                                           f"{FAMILIES[family].hi:g}] met the constraint on the training runs"}
            else:
                nets[vname] = (partial(make_baseline, family, r["value"]), c)

    ekey = _hash({"task": task, "nets": [training[v]["stage"] for v in training],
                  "baselines": {v: [x[0].args, x[1].name] for v, x in nets.items() if v not in training},
                  "eval": inputs["eval"],
                  "seeds": cfg.eval_seeds, "replay": cfg.replay.as_dict(), "max_slots": cfg.max_slots,
                  "v": __version__})
    epath = out / "stages" / f"eval_{task}_{ekey}.json"
    if epath.exists():
        evaluation = json.loads(epath.read_text())
        log(f"[{task}] evaluation reused ({epath.name})")
    else:
        log(f"[{task}] evaluating on {', '.join(f.name for f in eval_files)} x {cfg.eval_seeds} channel seeds")
        t0 = time.perf_counter()
        evaluation = _evaluate(eval_files, nets, cfg)
        evaluation["wall_s"] = time.perf_counter() - t0
        atomic_write(epath, lambda f: f.write(json.dumps(evaluation, indent=2, default=float) + "\n"), binary=False)
    walls[f"evaluate {task}"] = evaluation["wall_s"]
    for family, per_c in tuned.items():
        if family == "wall_s":
            continue
        for c in cfg.constraints:
            vname = baseline_name(family, c)
            if vname in evaluation["variants"]:
                evaluation["variants"][vname]["tuned"] = {**per_c[c.name], "family": family,
                                                          "parameter": FAMILIES[family].param}
    evaluation["variants"].update(unmet)
    tpath = out / "stages" / f"trace_{task}_{ekey}.npz"
    if not tpath.exists():
        _write_trace(tpath, eval_files[0], nets, cfg)
    trace = {"file": f"stages/{tpath.name}", "episode": eval_files[0].name, "seed": TRACE_SEED}
    return {
        "trace": trace,
        "logs": [str(f) for f in train_files + eval_files],
        "variants": evaluation["variants"],
        "train_episodes": [f.name for f in train_files],
        "eval_episodes": [f.name for f in eval_files],
        "disjoint_episodes": set(train_files).isdisjoint(eval_files),
        "training": training,
    }


def baseline_name(family: str, c: Constraint) -> str:
    return "fs_" + family + variant_name(c)[len("fs_ppdqn"):]


def _tune_stage(task, cfg: SweepConfig, out: Path, log, walls: dict, train_files, inputs) -> dict:
    """Tune every baseline family's parameter for every constraint on the training episodes and seeds."""
    cons = [{"name": c.name, "d": [c.angle_pct, c.velocity_pct]} for c in cfg.constraints]
    key = _hash({"task": task, "families": list(cfg.baselines), "constraints": cons, "inputs": inputs["train"],
                 "seeds": cfg.tune_seeds, "replay": cfg.replay.as_dict(), "max_slots": cfg.max_slots, "v": __version__})
    path = out / "stages" / f"tune_{task}_{key}.json"
    if path.exists():
        log(f"[{task}] baseline tuning reused ({path.name})")
        tuned = json.loads(path.read_text())
    else:
        trajs = [load_trajectory(f) for f in train_files]
        seeds = list(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + cfg.tune_seeds))
        tuned = {}
        t0 = time.perf_counter()
        for family in cfg.baselines:
            tuned[family] = tune(family, trajs, cfg.constraints, seeds, cfg.replay, max_slots=cfg.max_slots)
            log(f"[{task}] tuned {FAMILIES[family].label}: " + ", ".join(
                f"{c}: {FAMILIES[family].param} = {r['value'] if r['value'] is not None else 'none meets it'}"
                for c, r in tuned[family].items()))
        tuned["wall_s"] = time.perf_counter() - t0
        atomic_write(path, lambda f: f.write(json.dumps(tuned, indent=2) + "\n"), binary=False)
    walls[f"tune baselines {task}"] = tuned["wall_s"]
    return tuned


def _evaluate(eval_files, nets: dict, cfg: SweepConfig) -> dict:
    return {"variants": evaluate_policies(eval_files, nets, range(cfg.eval_seeds), cfg.replay, cfg.max_slots)}


TRACE_SEED = 0
"""The evaluation channel seed whose per-slot traces the report plots (first held-out episode)."""


def _write_trace(path: Path, eval_file: Path, nets: dict, cfg: SweepConfig) -> None:
    """Per-slot bytes, errors and phases of every variant on one held-out episode and seed, as ``.npz``."""
    import numpy as np  # noqa: PLC0415

    from .replay import replay  # noqa: PLC0415
    from .training import make_policy  # noqa: PLC0415

    traj = load_trajectory(eval_file).head(cfg.max_slots)
    variants = ("wired", "wireless", "fs") + tuple(nets)
    r = replay(traj, variants, [TRACE_SEED], cfg.replay, trace=True,
               policies={v: make_policy(x) for v, (x, _) in nets.items()})
    tr = r["trace"]
    arrays = {"t_s": tr["t_s"].astype(np.float64), "variants": np.array(tr["rows"]["variant"])}
    for k in ("bytes", "e_q", "e_dq", "fs_phase", "delivered"):
        arrays[k] = tr[k]
    if tr["log_phase"] is not None:
        arrays["log_phase"] = np.asarray(tr["log_phase"]).astype(str)

    def write(f):
        np.savez_compressed(f, **arrays)

    atomic_write(path, write)


def tables(results: dict) -> tuple[str, list[list]]:
    """Markdown (one table per task) and CSV rows of the comparison table, from a results store."""
    from .report import breaches, label  # noqa: PLC0415
    from .tables import COLUMNS  # noqa: PLC0415

    cols = [c for c in COLUMNS if c[0] in METRICS]
    header = ["task", "method"] + [c[1] for c in cols] + ["constraint met (%)"]
    rows = [header]
    md = []
    for task, t in results["tasks"].items():
        md.append(f"### {task}\n")
        if "error" in t:
            md.append(f"Not run: {t['error']}\n")
            continue
        md.append("| Method | " + " | ".join(c[1] for c in cols) + " | Constraint met (%) |")
        md.append("|" + " --- |" * (len(cols) + 2))
        for v, s in t["variants"].items():
            cells = []
            bad = breaches(s)
            for key, _, fmt in cols:
                val, ci = s.get(key), s.get(f"{key}_ci95")
                cells.append("N/A" if val is None else (fmt.format(val) + (f" ± {fmt.format(ci)}" if ci else "")
                                                        + (" ✗" if key in bad else "")))
            met = f"{100 * s['constraint_met_fraction']:.0f}" if "constraint_met_fraction" in s else ""
            if "not_met" in s:
                met = f"not tuned: {s['not_met']}"
            md.append(f"| {label(v)} | " + " | ".join(cells) + f" | {met} |")
            rows.append([task, label(v)] + [s.get(k) for k, _, _ in cols]
                        + [s.get("constraint_met_fraction", "") if "not_met" not in s else "not tuned"])
        md.append("")
    return "\n".join(md) + "\n", rows
