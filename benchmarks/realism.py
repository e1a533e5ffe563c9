"""The README's realism table: Wired, Wireless and FS errors on the default dataset (franka sensor profile) beside
the same episodes recorded with the ``ideal`` profile, and the paper's allowances over the Wireless error.

    python -m benchmarks.realism [--episodes N] [--seeds N] [--json FILE]

Takes the first N validation-split episodes of each task in ``datasets/default`` (recording unbundled ones first),
records the same task and seed with ``--sensor-profile ideal`` into a temporary directory, replays both with
Wired, Wireless and FS under channel seeds 0..N-1 (the default twin) and prints a Markdown table and the
provenance line. An allowance ratio is the constraint's allowed increase (``pct / 100``, in rad or rad/s) over the
Wireless mean error: the paper's strict constraint allows about 1 % of its Wireless error.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

import numpy as np

from gsc_replay.logs.dataset import load_manifest
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.provenance import provenance
from gsc_replay.recorders.build import _record_parallel, complete_dataset, default_jobs
from gsc_replay.recorders.sensors import PROFILES
from gsc_replay.replay import replay
from gsc_replay.results import CONSTRAINTS

DATASET = Path("datasets/default")
VARIANTS = ("wired", "wireless", "fs")


def measure(files: list[Path], seeds: int) -> dict[str, tuple[float, float]]:
    acc: dict[str, list[tuple[float, float]]] = {}
    for f in files:
        r = replay(load_trajectory(f), VARIANTS, range(seeds))
        for v in VARIANTS:
            s = r["variants"][v]
            acc.setdefault(v, []).append((s["mean_angle_error"], s["mean_velocity_error"]))
    return {v: (float(np.mean([a for a, _ in x])), float(np.mean([b for _, b in x]))) for v, x in acc.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    complete_dataset(DATASET)
    man = load_manifest(DATASET)
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="gsc-replay-ideal-") as tmp:
        todo = []
        chosen: dict[str, list[dict]] = {}
        for task in ("pick_place", "pick_toss", "push_pull"):
            eps = [e for e in man["episodes"] if e["task"] == task and e.get("split") == "validation"][: args.episodes]
            chosen[task] = eps
            todo += [(task, int(e["seed"])) for e in eps]
        _record_parallel(todo, tmp, max(2, default_jobs(len(todo))), lambda *a: None, PROFILES["ideal"])
        for task, eps in chosen.items():
            rows[task] = {
                "episodes": [e["file"] for e in eps],
                "franka": measure([DATASET / e["file"] for e in eps], args.seeds),
                "ideal": measure([Path(tmp) / e["file"] for e in eps], args.seeds),
            }
    prov = provenance(when=True)
    lines = ["| task | sensors | Wired e_q (rad) | Wireless e_q | FS e_q | Wired e_dq (rad/s) | Wireless e_dq "
             "| FS e_dq | strict / Wireless (angle, velocity) | relaxed / Wireless |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for task, row in rows.items():
        for prof in ("franka", "ideal"):
            m = row[prof]
            wq, wdq = m["wireless"]
            ratios = []
            for c in ("strict", "relaxed"):
                k = CONSTRAINTS[c]
                ratios.append(f"{k.angle_pct / 100 / wq:.3g}x, {k.velocity_pct / 100 / wdq:.3g}x")
                row.setdefault("ratios", {})[f"{prof}_{c}"] = (k.angle_pct / 100 / wq, k.velocity_pct / 100 / wdq)
            lines.append(f"| {task} | {prof} | {m['wired'][0]:.3g} | {wq:.3g} | {m['fs'][0]:.3g} | {m['wired'][1]:.3g} "
                         f"| {wdq:.3g} | {m['fs'][1]:.3g} | {ratios[0]} | {ratios[1]} |")
    cmd = f"python -m benchmarks.realism --episodes {args.episodes} --seeds {args.seeds}"
    lines.append("")
    lines.append(f"*{cmd}; revision {prov['git_revision'][:12]}, {prov['when']}, {platform.machine()} "
                 f"{platform.processor() or platform.platform()}; validation-split episodes "
                 f"{', '.join(e for r in rows.values() for e in r['episodes'])}; channel seeds 0-{args.seeds - 1}.*")
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps({"command": cmd, "provenance": prov, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
