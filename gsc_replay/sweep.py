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
from pathlib import Path

from . import __version__
from .fsutil import atomic_write
from .ppdqn import Constraint, PPDQNConfig, load_checkpoint, save_checkpoint, train
from .provenance import git_revision, package_versions
from .replay import ReplayConfig
from .training import TRAIN_SEED_BASE, evaluate_policies, split_episodes
from .trajectory import load_trajectory

RESULTS_VERSION = 1
VARIANT_NAMES = {"strict": "fs_ppdqn_sc", "relaxed": "fs_ppdqn_rc"}
LABELS = {"wired": "Wired", "wireless": "Wireless", "fs": "FS", "fs_ppdqn_sc": "FS&PPDQN(SC)",
          "fs_ppdqn_rc": "FS&PPDQN(RC)"}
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

    torch.set_num_threads(1)
    out = Path(out)
    (out / "stages").mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    tasks_out = {}
    for task in cfg.tasks:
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
                        "train_episodes": [f.name for f in train_files]}
                atomic_write(done, lambda f, i=info: f.write(json.dumps(i, indent=2) + "\n"), binary=False)
                net = res.net
            nets[variant_name(c)] = (net, c)
            curves = json.loads((stage / "curves.json").read_text())
            training[variant_name(c)] = {"constraint": c.name, "stage": stage.name, "curves": curves, **info}
            walls[f"train {task} {c.name}"] = info["wall_s"]

        ekey = _hash({"task": task, "nets": [training[v]["stage"] for v in nets], "eval": inputs["eval"],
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
        tasks_out[task] = {
            "variants": evaluation["variants"],
            "train_episodes": [f.name for f in train_files],
            "eval_episodes": [f.name for f in eval_files],
            "disjoint_episodes": set(train_files).isdisjoint(eval_files),
            "training": training,
        }
    results = {
        "format_version": RESULTS_VERSION,
        "config": cfg.as_dict(),
        "provenance": {"gsc_replay": __version__, "git_revision": git_revision(), "packages": package_versions(),
                       "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        "wall_s": {**walls, "total (this invocation)": time.perf_counter() - t_start},
        "tasks": tasks_out,
    }
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=2, default=float) + "\n"), binary=False)
    md, rows = tables(results)
    atomic_write(out / "results.md", lambda f: f.write(md), binary=False)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerows(rows)
    atomic_write(out / "results.csv", lambda f: f.write(buf.getvalue()), binary=False)
    return results


def _evaluate(eval_files, nets: dict, cfg: SweepConfig) -> dict:
    return {"variants": evaluate_policies(eval_files, nets, range(cfg.eval_seeds), cfg.replay, cfg.max_slots)}


def tables(results: dict) -> tuple[str, list[list]]:
    """Markdown (one table per task) and CSV rows of the comparison table, from a results store."""
    from .tables import COLUMNS  # noqa: PLC0415

    cols = [c for c in COLUMNS if c[0] in METRICS]
    header = ["task", "method"] + [c[1] for c in cols] + ["constraint met (%)"]
    rows = [header]
    md = []
    for task, t in results["tasks"].items():
        md.append(f"### {task}\n")
        md.append("| Method | " + " | ".join(c[1] for c in cols) + " | Constraint met (%) |")
        md.append("|" + " --- |" * (len(cols) + 2))
        for v, s in t["variants"].items():
            cells = []
            for key, _, fmt in cols:
                val, ci = s.get(key), s.get(f"{key}_ci95")
                cells.append("N/A" if val is None else (fmt.format(val) + (f" ± {fmt.format(ci)}" if ci else "")))
            met = f"{100 * s['constraint_met_fraction']:.0f}" if "constraint_met_fraction" in s else ""
            md.append(f"| {LABELS.get(v, v)} | " + " | ".join(cells) + f" | {met} |")
            rows.append([task, LABELS.get(v, v)] + [s.get(k) for k, _, _ in cols] + [s.get("constraint_met_fraction", "")])
        md.append("")
    return "\n".join(md) + "\n", rows
