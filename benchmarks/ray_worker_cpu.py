"""The CPU time one stage's own thread takes in a local-pool worker and in a Ray worker, one at a time.

    python -m benchmarks.ray_worker_cpu [--repeats 5] [--slots 3000]

Runs a short PPDQN training (2 episodes on the first ``--slots`` slots of two training episodes of push_pull,
the sweep's settings otherwise) in one spawned process of a local pool and in one Ray worker (a local Ray
instance of 1 CPU started here, in its own temporary directory), alternately, ``--repeats`` times each after a
warm-up, one at a time so that neither competes with the other. Each measures the CPU time of its own thread
(``time.thread_time``: time the thread was scheduled, not the wall), so that a machine shared with other work
inflates it far less than the wall. Prints JSON: both medians and their ratio (ray / local), with each run's
figure. The default sweep's stages took about 10 % more core-seconds under Ray than in the local pool
(README, "The default sweep through Ray"): this says whether the stage's own computation is slower in a Ray
worker, apart from any competition for the cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

DATASET = Path(__file__).resolve().parent.parent / "datasets" / "default"


def train_thread_cpu(slots: int) -> float:
    """CPU seconds of this thread for a short training (the work of a sweep's training stage, shortened)."""
    import torch

    from gsc_replay import env as E
    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.policies import ppdqn as P
    from gsc_replay.results import CONSTRAINTS
    from gsc_replay.study.training import TRAIN_SEED_BASE, dataset_splits

    torch.set_num_threads(1)
    files = dataset_splits(DATASET, "push_pull").train[:2]
    trajs = [load_trajectory(f).head(slots) for f in files]
    cfg = P.PPDQNConfig(episodes=2)
    t = time.thread_time()
    P.train(trajs, CONSTRAINTS["relaxed"], cfg, E.ReplayConfig(threads=1),
            channel_seeds=range(TRAIN_SEED_BASE, 10**9))
    return time.thread_time() - t


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--slots", type=int, default=3000)
    a = ap.parse_args(argv)
    try:
        import ray
    except ModuleNotFoundError:
        sys.exit("this benchmark needs Ray: pip install 'gsc-replay[cluster]'")
    local: list[float] = []
    on_ray: list[float] = []
    with tempfile.TemporaryDirectory(prefix="gsc-ray-cpu-") as tmp, \
            ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        ray.init(address="local", num_cpus=1, include_dashboard=False, _temp_dir=tmp)
        try:
            remote = ray.remote(num_cpus=1)(train_thread_cpu)
            pool.submit(train_thread_cpu, 200).result()  # warm-up: imports, first allocations
            ray.get(remote.remote(200))
            for _ in range(a.repeats):
                local.append(pool.submit(train_thread_cpu, a.slots).result())
                on_ray.append(ray.get(remote.remote(a.slots)))
        finally:
            ray.shutdown()
    m_local, m_ray = statistics.median(local), statistics.median(on_ray)
    print(json.dumps({"slots": a.slots, "repeats": a.repeats, "local_pool_thread_cpu_s": local,
                      "ray_worker_thread_cpu_s": on_ray, "median_local_s": m_local, "median_ray_s": m_ray,
                      "ratio_ray_over_local": m_ray / m_local}, indent=2))


if __name__ == "__main__":
    main()
