"""What a larger study costs, on paper, from a finished sweep's measured stage times.

    python -m benchmarks.study_cost RUN_DIR [--seeds 10] [--constraints 5] [--tasks 3] [--cores 64]

Reads RUN_DIR's results store (the stage times :mod:`benchmarks.sweep_time` summarises) and prints JSON: the
stages of a study of TASKS tasks x CONSTRAINTS constraints x SEEDS training seeds, its work in core-hours, and
its wall time on CORES cores, scheduled as the sweep schedules them (one stage per core, training stages
longest first, then tuning, each task's evaluation once that task's own stages are done; the executor's own
overhead aside). The model, stated so that it can be checked:

- a training stage takes as long as the measured ones (they are taken in turn, cycling, so their spread stays);
- a task's tuning stage tunes every family under every constraint: the measured time x constraints ratio;
- a task's evaluation replays every variant on the same runs: the measured time x the ratio of variants
  (Wired, Wireless, FS, one per learned policy, one per family and constraint).
"""

from __future__ import annotations

import argparse
import heapq
import json
import statistics
import sys
from pathlib import Path


def _variants(constraints: int, seeds: int, families: int) -> int:
    return 3 + constraints * seeds + families * constraints


def study_cost(run_dir: Path, seeds: int, constraints: int, tasks: int, cores: int) -> dict:
    store = json.loads((run_dir / "results.json").read_text())
    walls: dict[str, float] = store["wall_s"]
    cfg = store["config"]
    m_constraints, m_seeds, families = len(cfg["constraints"]), int(cfg["train_seeds"]), len(cfg["baselines"])
    train = sorted((v for k, v in walls.items() if k.startswith("train ")), reverse=True)
    tune = [v for k, v in walls.items() if k.startswith("tune ")]
    evaluate = [v for k, v in walls.items() if k.startswith("evaluate ")]
    if not train or not evaluate:
        raise SystemExit(f"error: {run_dir}/results.json has no training or evaluation stage times")
    tune_s = statistics.median(tune) * constraints / m_constraints if tune else 0.0
    eval_s = statistics.median(evaluate) * (_variants(constraints, seeds, families)
                                            / _variants(m_constraints, m_seeds, families))
    n_train = tasks * constraints * seeds
    # list scheduling on `cores` cores: trainings (longest first), tunings, then each task's evaluation
    stages = [(train[i % len(train)], i % tasks) for i in range(n_train)]
    stages += [(tune_s, t) for t in range(tasks)] if tune else []
    free = [0.0] * cores
    heapq.heapify(free)
    task_ready = [0.0] * tasks
    for dur, task in stages:
        start = heapq.heappop(free)
        heapq.heappush(free, start + dur)
        task_ready[task] = max(task_ready[task], start + dur)
    end = 0.0
    for t in sorted(range(tasks), key=lambda t: task_ready[t]):
        start = max(heapq.heappop(free), task_ready[t])
        heapq.heappush(free, start + eval_s)
        end = max(end, start + eval_s)
    end = max([end, *free])
    work = sum(d for d, _ in stages) + tasks * eval_s
    return {
        "measured_on": {"run": str(run_dir), "command": store["provenance"].get("command"),
                        "git_revision": store["provenance"].get("git_revision"),
                        "train_stages": len(train), "train_median_s": statistics.median(train),
                        "train_max_s": max(train), "tune_median_s": statistics.median(tune) if tune else None,
                        "evaluate_median_s": statistics.median(evaluate),
                        "constraints": m_constraints, "train_seeds": m_seeds, "baseline_families": families},
        "study": {"tasks": tasks, "constraints": constraints, "train_seeds": seeds, "train_stages": n_train,
                  "tune_stages": tasks if tune else 0, "evaluate_stages": tasks,
                  "tune_s_each": tune_s, "evaluate_s_each": eval_s},
        "work_core_hours": work / 3600,
        "cores": cores,
        "wall_s": end,
        "wall_h": end / 3600,
        "note": "executor overhead and the in-process write of the store aside; condition studies (--study, "
                "--pareto) add their own stages",
    }


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.study_cost", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--constraints", type=int, default=5)
    p.add_argument("--tasks", type=int, default=3)
    p.add_argument("--cores", type=int, default=64)
    a = p.parse_args(argv)
    print(json.dumps(study_cost(a.run_dir, a.seeds, a.constraints, a.tasks, a.cores), indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
