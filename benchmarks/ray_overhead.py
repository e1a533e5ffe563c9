"""Ray's overhead against the local executor on the same cores, and the speed-up of 1 -> 2 Ray workers.

    python -m benchmarks.ray_overhead [SWEEP ARGS...]   # default: the reduced sweep below
    python -m benchmarks.ray_overhead --runs local_2,ray_2 --constraints strict,relaxed   # default sweep, no 1-CPU run
    python -m benchmarks.ray_overhead [--runs ...] --keep DIR [SWEEP ARGS...]   # and keep DIR/NAME.json of each run

Runs the same sweep from scratch three times in the same session, each into a new temporary run directory:
the local executor (``--jobs 2``), Ray started by the sweep with 2 CPUs (``--executor ray --jobs 2``) and with
1 CPU (``--executor ray --jobs 1``), and prints JSON: each run's wall time (the whole ``gsc-replay`` process,
Ray's start-up and the workers' imports included) and that of its stages' phase (from the first stage
submitted to the last one's progress line: what the executor changes; the rest, the per-task loop reading the
stages back, the store and the report, is the same work in this process whichever executor), the stages' own
times summed, Ray's overhead (ray 2 / local 2 - 1), the speed-up (ray 1 / ray 2), and whether the three
``results.json`` agree on every number (:func:`gsc_replay.study.compare.differences`, ``config.jobs`` aside).

The default is a reduced sweep (one task, one constraint, four training seeds of 10 episodes on the first 2 000
slots, one baseline family), so that the three runs take minutes rather than the default sweep's hour on two
cores; its stages are shorter than the default sweep's, which makes the fixed costs (Ray's start-up, each
worker's imports) weigh more than they would there.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gsc_replay.study.compare import RERUN_KEYS, differences

REDUCED = ["--tasks", "push_pull", "--constraints", "strict", "--train-seeds", "4", "--episodes", "10",
           "--max-slots", "2000", "--baselines", "periodic", "--eval-seeds", "10"]
PROGRESS = re.compile(r"stages: (\d+)/(\d+) done, .*?, (\d+) s")
RUNS = {"local_2": ["--jobs", "2"], "ray_2": ["--executor", "ray", "--jobs", "2"],
        "ray_1": ["--executor", "ray", "--jobs", "1"]}


def main(argv: list[str]) -> None:
    names = list(RUNS)
    if argv[:1] == ["--runs"]:  # a subset of the runs (e.g. the default sweep without its hour-long 1-CPU run)
        names = argv[1].split(",")
        if not names or any(n not in RUNS for n in names) or "local_2" not in names:
            sys.exit(f"--runs takes a comma-separated subset of {', '.join(RUNS)} that holds local_2")
        argv = argv[2:]
    keep = None
    if argv[:1] == ["--keep"]:  # keep each run's results.json as DIR/NAME.json (e.g. to compare with a store)
        keep = Path(argv[1])
        keep.mkdir(parents=True, exist_ok=True)
        argv = argv[2:]
    args = argv or REDUCED
    exe = Path(sys.executable).parent / "gsc-replay"
    out: dict = {"sweep_args": args, "runs": {}}
    stores = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            extra = RUNS[name]
            run = Path(tmp) / name
            t0 = time.perf_counter()
            r = subprocess.run([str(exe), "sweep", *args, *extra, "--out", str(run), "--report-dir",
                                str(Path(tmp) / f"{name}-report")], check=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
            wall = time.perf_counter() - t0
            stores[name] = json.loads((run / "results.json").read_text())
            if keep is not None:
                (keep / f"{name}.json").write_text((run / "results.json").read_text())
            # the stages' phase: from the first submission to the last stage's progress line (whole seconds)
            last = [m for m in PROGRESS.findall(r.stderr) if m[0] == m[1]]
            walls = stores[name]["wall_s"]
            out["runs"][name] = {"flags": extra, "wall_s": wall,
                                 "sweep_total_s": walls["total (this invocation)"],
                                 "stages_phase_s": float(last[-1][2]) if last else None,
                                 "stage_work_s": sum(v for k, v in walls.items() if k.split()[0] in
                                                     ("train", "tune", "evaluate"))}
    r = out["runs"]
    phases = all(x["stages_phase_s"] for x in r.values())  # the part the executor changes
    if "ray_2" in r:
        out["ray_overhead"] = r["ray_2"]["wall_s"] / r["local_2"]["wall_s"] - 1
        if phases:
            out["ray_overhead_stages_phase"] = r["ray_2"]["stages_phase_s"] / r["local_2"]["stages_phase_s"] - 1
    if "ray_1" in r and "ray_2" in r:
        out["ray_speedup_1_to_2"] = r["ray_1"]["wall_s"] / r["ray_2"]["wall_s"]
        if phases:
            out["ray_speedup_1_to_2_stages_phase"] = r["ray_1"]["stages_phase_s"] / r["ray_2"]["stages_phase_s"]
    # config.jobs is the one setting that differs between the runs (it says how many workers)
    out["identical_results"] = all(differences(stores["local_2"], stores[k], RERUN_KEYS | {"jobs"}) == []
                                   for k in names if k != "local_2")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
