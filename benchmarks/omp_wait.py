"""A replay's wall time under OpenMP's two waiting policies, on one and two threads, with and without other work.

    python -m benchmarks.omp_wait [--busy N] [--repeats 3]

Replays the first 3 000 slots of a default-dataset episode (Wireless and FS, 5 channel seeds) with
``ReplayConfig(threads=1)`` and ``threads=2``, each in a fresh process under ``OMP_WAIT_POLICY=active``
(OpenMP's spinning default) and ``passive`` (idle threads sleep), alternately,
``--repeats`` times. With ``--busy N``, N busy-loop processes run meanwhile, as other work on a shared machine
does. Prints JSON: each setting's median wall seconds (the replay alone, imports excluded) and the ratios.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

EPISODE = Path(__file__).resolve().parent.parent / "datasets" / "default" / "push_pull_seed0.mcap"
CHILD = """
import sys, time
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.replay import ReplayConfig, replay
log = load_trajectory(sys.argv[1]).head(3000)
replay(log, ("wireless", "fs"), range(1), ReplayConfig(threads=int(sys.argv[2])))  # warm-up
t = time.perf_counter()
replay(log, ("wireless", "fs"), range(5), ReplayConfig(threads=int(sys.argv[2])))
print(time.perf_counter() - t)
"""


def _busy() -> None:
    while True:
        pass


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes running meanwhile")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    busy = [multiprocessing.Process(target=_busy, daemon=True) for _ in range(a.busy)]
    for p in busy:
        p.start()
    times: dict[str, list[float]] = {}
    try:
        for _ in range(a.repeats):
            for policy in ("active", "passive"):
                for threads in (1, 2):
                    env = {**os.environ, "OMP_WAIT_POLICY": policy}
                    r = subprocess.run([sys.executable, "-c", CHILD, str(EPISODE), str(threads)], env=env,
                                       capture_output=True, text=True, check=True)
                    times.setdefault(f"{policy}_threads_{threads}", []).append(float(r.stdout.split()[-1]))
    finally:
        for p in busy:
            p.terminate()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(json.dumps({"episode": EPISODE.name, "slots": 3000, "seeds": 5, "busy_processes": a.busy,
                      "cores": os.cpu_count(), "wall_s": times, "median_s": med,
                      "active_over_passive_threads_2": med["active_threads_2"] / med["passive_threads_2"],
                      "passive_threads_2_over_threads_1": med["passive_threads_2"] / med["passive_threads_1"],
                      "measured_at": time.strftime("%Y-%m-%d %H:%M")}, indent=2))


if __name__ == "__main__":
    main()
