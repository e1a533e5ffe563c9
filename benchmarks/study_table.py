"""The README's study tables: the Pareto study and the condition studies of a sweep run with ``--pareto``,
``--distances`` and ``--study``, summarised from its results store.

    python -m benchmarks.study_table RUN_DIR [--json FILE]
    python -m benchmarks.study_table --from FILE

``RUN_DIR``: the run directory (its ``results.json``) of e.g. ``gsc-replay sweep --constraints strict,relaxed
--out DIR --pareto --distances 50,80,110,140,170 --study channels,acks,mismatch``. ``--json`` keeps the studies'
figures with the store's provenance and command (the README's copy is ``reports/sweep-study.json``); ``--from``
prints the tables of such a file (``tests/test_readme.py`` checks that the README holds them verbatim).

Pareto table: for each task and budget (a velocity-error increase of 1, 3 and 10 times the strict constraint's,
the strict, 3x and relaxed cells), FS&PPDQN trained under that constraint (its load reduction, mean velocity
increase and share of runs within its constraint; the mean across the training seeds, each seed's load
reduction and the seeds meeting it beside, in stores since 2026-12-14) beside each baseline family's best point
of its parameter grid whose *mean* velocity increase is within the budget (a grid point is not tuned, so no share
of runs is given).
Conditions table: per task and condition, each relaxed-cell policy's load reduction and share of runs within the
relaxed constraint (the studies replay only the first test episode); FS&PPDQN(RC)'s is the mean across the
training seeds' policies and the share of all their runs (every seed's since 2026-12-14; seed 0's in older
stores).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gsc_replay.fsutil import atomic_write

BUDGETS = (1.0, 3.0, 10.0)
"""Velocity-increase budgets of the Pareto table, in multiples of the strict constraint's (10: relaxed)."""
FAMILIES = ("periodic", "petc", "shadow", "delta")
NAMES = {"periodic": "Periodic", "petc": "PETC", "shadow": "Shadow-twin", "delta": "Send-on-delta"}
RELAXED = ("fs_ppdqn_rc", "fs_petc_rc", "fs_periodic_rc", "fs_shadow_rc", "fs_delta_rc")
RELAXED_NAMES = ("FS&PPDQN(RC)", "FS&PETC(RC)", "FS&Periodic(RC)", "FS&Shadow-twin(RC)", "FS&Send-on-delta(RC)")
STRICT_VELOCITY_PCT = 0.005


def slim(store: dict) -> dict:
    """The studies of a results store, with what made them."""
    tasks = {}
    for task, t in store["tasks"].items():
        if "pareto" not in t or "study" not in t or not t["pareto"] or not t["study"]:
            raise SystemExit(f"error: task {task} of this store has no Pareto or condition study (run the sweep "
                             "with --pareto and --distances/--study)")
        tasks[task] = {"pareto": t["pareto"], "study": t["study"]}
    return {"provenance": store["provenance"], "config": store["config"], "tasks": tasks}


def _cell(load: float, met: float | None = None) -> str:
    return f"{load:.1f}" + ("" if met is None else f" ({100 * met:.0f} %)")


def _seeds_txt(point: dict) -> str:
    """A Pareto point's training seeds (stores since 2026-12-14 train every Pareto cell under every seed): each
    seed's load reduction and how many seeds' policies meet the constraint on >= 95 % of their runs."""
    seeds = point.get("train_seeds") or []
    if len(seeds) < 2:
        return ""
    loads = " / ".join(f"{s['mean']['load_reduction_pct']:.1f}" for s in seeds)
    return f"; seeds {loads}, {sum(bool(s['meets']) for s in seeds)}/{len(seeds)} meet"


def table(doc: dict) -> str:
    """The Markdown tables and provenance line of a ``--json`` document."""
    lines = ["| task | budget (velocity increase) | FS&PPDQN trained under it: load red. %, increase, runs within "
             "| " + " | ".join(f"{NAMES[f]}: best grid point within it" for f in FAMILIES) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in FAMILIES) + " |"]
    for task, t in doc["tasks"].items():
        learned = {round(p["scale"], 6): p for p in t["pareto"]["ppdqn"]}
        for b in BUDGETS:
            cap = b * STRICT_VELOCITY_PCT
            p = learned.get(b)
            pp = ("—" if p is None else f"{p['load_reduction_pct']:.1f} %, {p['velocity_error_increase_pct']:.4f}, "
                  f"{100 * p['constraint_met_fraction']:.0f} %" + _seeds_txt(p))
            cells = []
            for fam in FAMILIES:
                ok = [x for x in t["pareto"]["families"].get(fam, []) if x["velocity_error_increase_pct"] <= cap]
                best = max(ok, key=lambda x: x["load_reduction_pct"], default=None)
                cells.append("none" if best is None else f"{best['load_reduction_pct']:.1f} % ({best['value']:g}; "
                             f"{best['velocity_error_increase_pct']:.4f})")
            lines.append(f"| {task} | {b:g}x strict ({cap:.3f}) | {pp} | " + " | ".join(cells) + " |")
    lines += ["", "| task | condition | " + " | ".join(RELAXED_NAMES) + " |",
              "| --- | --- | " + " | ".join("---" for _ in RELAXED) + " |"]
    for task, t in doc["tasks"].items():
        for c in t["study"]["conditions"]:
            cells = [_cell(c["variants"][v]["load_reduction_pct"], c["variants"][v].get("constraint_met_fraction"))
                     if v in c["variants"] else "—" for v in RELAXED]
            lines.append(f"| {task} | {c['condition']} | " + " | ".join(cells) + " |")
    prov = doc["provenance"]
    first = next(iter(doc["tasks"].values()))
    lines += ["", f"*`{prov.get('command', '?')}`; revision {prov['git_revision'][:12]}"
                  f"{'+dirty' if prov['git_revision'].endswith('+dirty') else ''}, {prov.get('when', '?')}; Pareto: "
                  f"{len(first['pareto']['episodes'])} test episodes x {first['pareto']['seeds']} channel seeds; "
                  f"conditions: {', '.join(t['study']['episode'] for t in doc['tasks'].values())} x "
                  f"{first['study']['seeds']} channel seeds.*"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.study_table", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", type=Path, help="run directory of a sweep with --pareto and --study")
    ap.add_argument("--json", type=Path, default=None, help="write the studies and provenance here")
    ap.add_argument("--from", dest="source", type=Path, default=None, help="print the tables of this file")
    args = ap.parse_args(argv)
    if args.source is not None:
        doc = json.loads(args.source.read_text())
    elif args.run is not None:
        doc = slim(json.loads((args.run / "results.json").read_text()))
    else:
        print("error: give a run directory or --from FILE", file=sys.stderr)
        return 2
    print(table(doc))
    if args.json:
        text = json.dumps(doc, indent=1) + "\n"
        atomic_write(args.json, lambda f: f.write(text), binary=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
