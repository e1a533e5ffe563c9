"""FS&PPDQN under other settings: train and evaluate every task and constraint, print held-out figures.

    python -m benchmarks.ppdqn_settings '{"p_smoothing": 1.0, "target_margin": 1.0, "select_margin": 0.9}' runs/p1

The JSON object overrides fields of :class:`gsc_replay.policies.ppdqn.PPDQNConfig`, read by
:func:`gsc_replay.configio.from_dict` as ``--config`` reads a config file's ``ppdqn`` table (unknown keys and
wrong types are one-line errors naming the key); the sweep runs without baselines on 10 held-out channel
seeds (the comparisons behind the multiplier settings' docstrings). The same sweep from the command line:
``gsc-replay sweep --config FILE --baselines none --eval-seeds 10 --out OUT`` with the overrides in FILE's
``[ppdqn]`` table.

Its figures are the sweep's, on the test split: what a setting gives, not a way to choose one. Settings are
compared on the validation split with :mod:`benchmarks.ppdqn_validation` (docs/decisions/index.md, the protocol).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from gsc_replay.configio import from_dict
from gsc_replay.errors import GscError
from gsc_replay.policies.ppdqn import PPDQNConfig
from gsc_replay.results import CONSTRAINTS
from gsc_replay.study.sweep import SweepConfig, run_sweep

DATASET = Path(__file__).resolve().parent.parent / "datasets" / "default"


def main(argv: list[str]) -> None:
    if len(argv) != 2:
        sys.exit("usage: python -m benchmarks.ppdqn_settings 'JSON OVERRIDES' OUT_DIR")
    over, out = json.loads(argv[0]), Path(argv[1])
    try:
        ppdqn = from_dict(PPDQNConfig, over, where="ppdqn")
    except GscError as exc:
        sys.exit(f"error: {exc}")
    cfg = SweepConfig(("pick_place", "pick_toss", "push_pull"), (CONSTRAINTS["strict"], CONSTRAINTS["relaxed"]),
                      DATASET, eval_seeds=10, ppdqn=ppdqn, baselines=())
    t0 = time.perf_counter()
    res = run_sweep(cfg, out, log=lambda m: None)
    figures = {task: {v: {"load_reduction_pct": t["variants"][v]["load_reduction_pct"],
                          "constraint_met_fraction": t["variants"][v]["constraint_met_fraction"],
                          "velocity_error_increase_pct": t["variants"][v]["velocity_error_increase_pct"]}
                      for v in ("fs_ppdqn_sc", "fs_ppdqn_rc")}
               for task, t in res["tasks"].items()}
    print(json.dumps({"overrides": over, "wall_s": time.perf_counter() - t0, "held_out": figures}, indent=2))


if __name__ == "__main__":  # the sweep's worker processes import this module again
    main(sys.argv[1:])
