"""Where a sweep's time goes, from its own results store (and, with ``--run``, the sweep run first).

    python -m benchmarks.sweep_time RUN_DIR                  # a finished sweep's store
    python -m benchmarks.sweep_time --run RUN_DIR [ARGS...]  # gsc-replay sweep --out RUN_DIR ARGS..., then the same

Prints JSON: the wall time of the last invocation against the 15-minute target, the stage times by kind
(training per policy, tuning per task, evaluation per task: count, median, max, sum in core-seconds), the core
count the store's machine had, and from the measured stage times the ideal wall time of the same sweep on that
many cores (the longest chain or the total over the cores, whichever is larger). Training and tuning stages run
one per core; a task's evaluation follows its own stages.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

TARGET_S = 15 * 60


def summary(run_dir: Path) -> dict:
    store = json.loads((run_dir / "results.json").read_text())
    walls: dict[str, float] = store["wall_s"]
    kinds: dict[str, list[float]] = {"train": [], "tune": [], "evaluate": []}
    for k, v in walls.items():
        for kind, times in kinds.items():
            if k.startswith(kind):
                times.append(float(v))
    cores = (store["provenance"].get("machine") or {}).get("cores") or 2
    stages = {k: {"count": len(v), "median_s": statistics.median(v) if v else None, "max_s": max(v, default=None),
                  "sum_core_s": sum(v)} for k, v in kinds.items()}
    work = sum(s["sum_core_s"] for s in stages.values())
    chain = max(kinds["train"], default=0.0) + max(kinds["evaluate"], default=0.0)
    total = walls.get("total (this invocation)")
    return {"run": str(run_dir), "command": store["provenance"].get("command"),
            "git_revision": store["provenance"].get("git_revision"), "machine": store["provenance"].get("machine"),
            "wall_s": total, "target_s": TARGET_S, "wall_over_target": None if total is None else total / TARGET_S,
            "stages": stages, "work_core_s": work, "ideal_wall_s_on_its_cores": max(work / cores, chain),
            "note": "stage times are measured inside each stage (a re-run that reused stages shows their "
                    "original times; the wall time is the last invocation's)"}


def main(argv: list[str]) -> None:
    if argv and argv[0] == "--run":
        run_dir = Path(argv[1])
        if run_dir.exists():
            raise SystemExit(f"error: {run_dir} exists; give a new directory for a timed run from scratch")
        exe = Path(sys.executable).parent / "gsc-replay"  # the installed command, so the store records its line
        subprocess.run([str(exe), "sweep", "--out", str(run_dir), *argv[2:]], check=True)
    else:
        run_dir = Path(argv[0])
    print(json.dumps(summary(run_dir), indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
