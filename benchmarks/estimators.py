"""Wired / Wireless / FS errors of the twin's estimators on a dataset's validation split (the figures behind the
estimator default; decision record 0005 (docs/decisions/)). Settings are chosen on the validation split, never on the
test split.

    python -m benchmarks.estimators DATASET EST[:key=value...],... N_SEEDS TASKS [EPISODES [SPLIT]]

e.g. ``python -m benchmarks.estimators datasets/default last3,lsq,kalman:kalman_jerk=1e4 3 push_pull 1``.
Prints one line per task and estimator: variant -> (mean angle error, mean velocity error).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from gsc_replay.env import ReplayConfig
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.replay import replay
from gsc_replay.sim.twin import TwinConfig


def main(argv: list[str]) -> None:
    ds, ests, n_seeds, tasks = Path(argv[0]), argv[1].split(","), int(argv[2]), argv[3].split(",")
    n_eps = int(argv[4]) if len(argv) > 4 else 1
    split = argv[5] if len(argv) > 5 else "validation"
    man = json.loads((ds / "manifest.json").read_text())
    for task in tasks:
        files = [ds / e["file"] for e in man["episodes"] if e["task"] == task and e.get("split") == split][:n_eps]
        for est in ests:
            name, *kv = est.split(":")
            kw = {k: float(v) for k, v in (x.split("=") for x in kv)}
            cfg = ReplayConfig(twin=TwinConfig(estimator=name, **kw))
            acc: dict[str, list] = {}
            for f in files:
                r = replay(load_trajectory(f), ("wired", "wireless", "fs"), range(n_seeds), cfg)
                for v, s in r["variants"].items():
                    acc.setdefault(v, []).append((s["mean_angle_error"], s["mean_velocity_error"]))
            print(task, est, {v: tuple(f"{x:.3g}" for x in np.mean(a, axis=0)) for v, a in acc.items()}, flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
