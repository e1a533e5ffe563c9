"""The README's replay table: Wired, Wireless and FS on seed 0 of each task of the default dataset, with the default
twin and with ``--predictor hold``, as ``gsc-replay replay datasets/default/TASK_seed0.mcap --seeds 0-19`` prints.

    python -m benchmarks.replay_table [--seeds N] [--json FILE] [--from FILE]

Replays each task's seed-0 episode with Wired, Wireless and FS under channel seeds 0..N-1 (one thread; the numbers
do not depend on it), once with the default twin and once with the ``hold`` predictor, and prints the Markdown
table and its provenance line. ``--json`` keeps the figures, the command and the provenance (the README's copy is
``reports/replay-table.json``); ``--from`` prints the table of such a file without replaying
(``tests/test_readme.py`` checks that the README holds it verbatim).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gsc_replay.config import TASKS
from gsc_replay.env import ReplayConfig
from gsc_replay.fsutil import atomic_write
from gsc_replay.logs.trajectory import load_trajectory
from gsc_replay.provenance import provenance
from gsc_replay.replay import replay
from gsc_replay.results import CONSTRAINTS
from gsc_replay.sim.twin import TwinConfig

DATASET = Path(__file__).resolve().parent.parent / "datasets" / "default"
VARIANTS = ("wired", "wireless", "fs")
FIELDS = ("mean_angle_error", "mean_velocity_error", "load_reduction_pct", "angle_error_increase_pct",
          "velocity_error_increase_pct")


def measure(task: str, seeds: int, predictor: str) -> dict:
    """One task's seed-0 replay: each variant's means over the channel seeds, FS's largest increase over them, FS's
    phase accuracy and its anomalies per run."""
    path = DATASET / f"{task}_seed0.mcap"
    cfg = ReplayConfig(twin=TwinConfig(predictor=predictor), threads=1)
    r = replay(load_trajectory(path), VARIANTS, range(seeds), cfg)
    out: dict = {"log": path.name, "variants": {v: {k: r["variants"][v][k] for k in FIELDS} for v in VARIANTS}}
    fs = r["variants"]["fs"]
    out["fs_max_increase_pct"] = [max(p["angle_error_increase_pct"] for p in fs["per_seed"]),
                                  max(p["velocity_error_increase_pct"] for p in fs["per_seed"])]
    out["fs_anomalies_per_run"] = fs["fs_anomalies"]
    out["fs_phase_accuracy"] = r["fs"]["phase_accuracy"]
    return out


def table(doc: dict) -> str:
    """The Markdown table and provenance line of a ``--json`` document."""
    strict = CONSTRAINTS["strict"]
    lines = ["| task | twin | Wired angle / velocity error | Wireless | Wireless over Wired (angle, velocity) "
             "| FS load reduction | FS angle / velocity error increase (%) | FS's largest increase over the seeds "
             "(strict allows " f"{strict.angle_pct:g} / {strict.velocity_pct:g}) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for task, by_twin in doc["rows"].items():
        for twin, m in by_twin.items():
            wd, wl, fs = (m["variants"][v] for v in VARIANTS)
            gap = [100 * (wl[k] / wd[k] - 1) for k in ("mean_angle_error", "mean_velocity_error")]
            lines.append(
                f"| {task} | {twin} | {wd['mean_angle_error']:.3g} / {wd['mean_velocity_error']:.3g} "
                f"| {wl['mean_angle_error']:.3g} / {wl['mean_velocity_error']:.3g} | +{gap[0]:.1f} %, +{gap[1]:.1f} % "
                f"| {fs['load_reduction_pct']:.2f} % | {fs['angle_error_increase_pct']:.5f} / "
                f"{fs['velocity_error_increase_pct']:.5f} | {m['fs_max_increase_pct'][0]:.5f} / "
                f"{m['fs_max_increase_pct'][1]:.5f} |")
    prov = doc["provenance"]
    mach = prov["machine"]
    lines += ["", f"*`{doc['command']}`; revision {prov['git_revision'][:12]}, {prov['when']}, {mach['cpu']} "
                  f"({mach['cores']} cores, {mach['os']}); channel seeds 0-{doc['seeds'] - 1}.*"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.replay_table", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--json", type=Path, default=None, help="write the figures and provenance here")
    ap.add_argument("--from", dest="source", type=Path, default=None, help="print the table of this file")
    args = ap.parse_args(argv)
    if args.source is not None:
        print(table(json.loads(args.source.read_text())))
        return 0
    if args.seeds < 1:
        print("error: --seeds must be >= 1", file=sys.stderr)
        return 2
    rows = {task: {twin: measure(task, args.seeds, predictor)
                   for twin, predictor in (("default", "extrapolate"), ("hold", "hold"))} for task in TASKS}
    doc = {"command": f"python -m benchmarks.replay_table --seeds {args.seeds}", "seeds": args.seeds,
           "provenance": provenance(when=True), "rows": rows}
    print(table(doc))
    if args.json:
        text = json.dumps(doc, indent=1) + "\n"
        atomic_write(args.json, lambda f: f.write(text), binary=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
