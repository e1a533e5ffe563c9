"""The ablation table: a learned sender with one setting changed against the same sender as configured.

Each ablation is a sweep store made with the base store's settings but one (``--lagrangian integral``,
``--state paper``, ...), on the same dataset and split, with the same training seeds and evaluation channel
seeds: a run (training seed j, episode, channel seed) of the ablated policy and of the base policy then differ in
that one setting only, and their paired difference per metric is summarised with the two-way interval over
training seeds x episodes (:func:`gsc_replay.study.stats.two_way`), its p-value adjusted by Holm across the rows
of the table, and a verdict on load reduction (``better`` means the ablated sender saves more).

    python -m gsc_replay.study.ablation BASE_RUN NAME=RUN [NAME=RUN ...] [--json FILE] [--markdown FILE]

The project's own ablations are data (:data:`ABLATIONS`): each one's sweep command is :func:`sweep_command`,
run once without ``--final`` (validation) and once with it (the test read, in the ledger).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.loaders import json_text, load_json
from gsc_replay.logs.dataset import sha256_file
from gsc_replay.results import ResultsStore, TaskResult, constraint_met
from gsc_replay.study.stats import cell_matrix, holm, two_way, verdict
from gsc_replay.study.tables import Cell, Row, Table, render_markdown
from gsc_replay.study.training import cell_means


@dataclass(frozen=True)
class Ablation:
    """One setting changed against the sweep's defaults."""

    label: str
    """What the ablated sender does differently, as the table says it."""
    flags: tuple[str, ...]
    """The ``gsc-replay sweep`` options that change it."""


ABLATIONS = {
    "no-fs": Ablation("without FS: drop or send the full message",
                      ("--config", "examples/ablations/no-fs.toml")),
    "integral": Ablation("integral multiplier update instead of PID", ("--lagrangian", "integral")),
    "paper-state": Ablation("the paper's 15-input state (no staleness input)", ("--state", "paper")),
    "weight-average-off": Ablation("no running average of the weights",
                                   ("--config", "examples/ablations/weight-average-off.toml")),
    "select-last": Ablation("the last episode's network, not the best feasible snapshot",
                            ("--config", "examples/ablations/select-last.toml")),
}
"""The ablations of the learned sender (the issue's list: FS, the multiplier update, the state, weight
averaging, the snapshot selection), each one setting of the base sweep changed."""

COMMON_FLAGS = ("--constraints", "relaxed", "--tasks", "pick_place,push_pull", "--baselines", "none",
                "--train-seeds", "10", "--eval-seeds", "4")
"""The cells and seeds every ablation sweep shares with its base store (the base's own runs of those cells)."""


def sweep_command(name: str, final: bool = False) -> list[str]:
    """The ``gsc-replay sweep`` command line of ablation ``name`` (``--final``: its test read)."""
    return ["gsc-replay", "sweep", *COMMON_FLAGS, *ABLATIONS[name].flags, *(["--final"] if final else []),
            "--out", f"runs/ablation-{name}"]


METRICS = ("load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct")


def _settings_diff(a: Mapping[str, Any], b: Mapping[str, Any], path: str = "") -> list[str]:
    """The config keys (dotted) whose values differ between two stores' configs."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _settings_diff(x, y, f"{path}{k}.")
        elif x != y:
            out.append(f"{path}{k}")
    return out


IGNORED = {"jobs", "notes", "eval_seeds", "study", "study_seeds", "distances", "pareto", "pareto_scales",
           "test_dataset", "replay.threads", "tasks", "constraints", "baselines", "tune_seeds", "tune_rounds",
           "tune_margin"}
"""Config keys that may differ without making two stores' runs incomparable: they change no evaluated run,
or they choose which cells a store has (its tasks, presets and baselines) and the rows pair runs cell by cell."""


def ablation_rows(base: ResultsStore, ablations: Mapping[str, ResultsStore]) -> list[dict[str, Any]]:
    """Per ablation, task and learned variant present in both stores: the ablated - base paired difference per
    metric (two-way interval and p), Holm-adjusted p and verdict on load reduction, the seeds meeting.

    Raises:
        GscError: an ablation evaluated on other episodes or channel seeds than the base.
    """
    rows: list[dict[str, Any]] = []
    split = (base.protocol or {}).get("evaluated_split")
    for name, ab in ablations.items():
        if (ab.protocol or {}).get("evaluated_split") != split:
            raise GscError(f"ablation {name!r} was evaluated on the {(ab.protocol or {}).get('evaluated_split')} "
                           f"split, the base store on the {split} split")
        changed = [k for k in _settings_diff(base.config, ab.config) if k not in IGNORED]
        for task, bt in base.tasks.items():
            at = ab.tasks.get(task)
            if not isinstance(bt, TaskResult) or not isinstance(at, TaskResult):
                continue
            if sorted(bt.eval_episodes) != sorted(at.eval_episodes):
                raise GscError(f"ablation {name!r} evaluated {task} on other episodes than the base store")
            for v, bs in bt.variants.items():
                s = at.variants.get(v)
                if s is None or bs.train_seeds is None or s.train_seeds is None or bs.constraint is None:
                    continue
                mine = {(x.train_seed, x.episode, x.seed): x for x in s.per_seed or ()}
                pairs = [(x, mine[k]) for x in bs.per_seed or () if (k := (x.train_seed, x.episode, x.seed)) in mine]
                if not pairs:
                    raise GscError(f"ablation {name!r} shares no run with the base store on {task} {v}")
                row: dict[str, Any] = {"ablation": name, "changed": changed, "task": task, "variant": v,
                                       "constraint": bs.constraint.name, "runs": len(pairs)}
                for m in METRICS:
                    iv = two_way(_matrix([(y, y[m] - x[m]) for x, y in pairs if m in x and m in y]))
                    row[m] = iv.to_json()
                row["base_load_reduction_pct"] = bs.mean.get("load_reduction_pct")
                row["ablated_load_reduction_pct"] = s.mean.get("load_reduction_pct")
                row["base_seeds_meeting"] = bs.seeds_meeting
                row["ablated_seeds_meeting"] = s.seeds_meeting
                row["ablated_met_share"] = sum(constraint_met(y, bs.constraint) for _, y in pairs) / len(pairs)
                rows.append(row)
    adj = holm([r["load_reduction_pct"]["p"] for r in rows])
    for r, a in zip(rows, adj, strict=True):
        r["p_holm"] = a
        r["verdict"] = verdict(r["load_reduction_pct"]["mean"], a)
    return rows


def _matrix(pairs: Sequence[tuple[Any, float]]) -> Any:
    x, _, _ = cell_matrix(cell_means(pairs))
    return x


ABLATION_HEADER = ("Sender", "Ablation", "Task", "Base load red. (%)", "Ablated (%)", "Δ load red. (pts) [95 %]",
                   "p (Holm)", "Verdict", "Δ angle incr. (pp)", "Δ vel. incr. (pp)",
                   "Seeds meeting (base → ablated)")


def ablation_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    """The table: one row per ablation, task and learned variant (the ablation's label where it is one of
    :data:`ABLATIONS`)."""
    out = []
    for r in rows:
        lr = r["load_reduction_pct"]
        meet = " → ".join("—" if x is None else f"{100 * x:.0f} %" for x in (r["base_seeds_meeting"],
                                                                            r["ablated_seeds_meeting"]))
        name = ABLATIONS[r["ablation"]].label if r["ablation"] in ABLATIONS else r["ablation"]
        out.append(Row(r["variant"], (
            Cell(name), Cell(r["task"]), Cell(f"{r['base_load_reduction_pct']:.1f}"),
            Cell(f"{r['ablated_load_reduction_pct']:.1f}"),
            Cell(f"{lr['mean']:+.1f} [{lr['lo']:+.1f}, {lr['hi']:+.1f}]", lr["mean"], "load_reduction_pct"),
            Cell(f"{r['p_holm']:.3f}", r["p_holm"]), Cell(r["verdict"]),
            Cell(f"{r['angle_error_increase_pct']['mean']:+.5f}", r["angle_error_increase_pct"]["mean"]),
            Cell(f"{r['velocity_error_increase_pct']['mean']:+.5f}", r["velocity_error_increase_pct"]["mean"]),
            Cell(meet))))
    return Table(ABLATION_HEADER, tuple(out))


def ablation_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The table as Markdown."""
    return render_markdown(ablation_table(rows)) + "\n"


ABLATIONS_FILE = "ablations.json"
"""The ablation table of a store, in its run directory (``--json``): the report shows it."""


def load_ablations(run_dir: Path) -> dict[str, Any] | None:
    """``run_dir``'s ablation table (:data:`ABLATIONS_FILE`), or None when it has none.

    Raises:
        GscError: the file is not an ablation table, or it was made from another ``results.json`` than the
            run directory's.
    """
    path = Path(run_dir) / ABLATIONS_FILE
    if not path.is_file():
        return None
    doc = load_json(path, "ablation table", error=GscError)
    if not isinstance(doc, dict) or not isinstance(doc.get("rows"), list) or not isinstance(doc.get("base"), dict):
        raise GscError(f"{path} is not an ablation table (an object with 'base' and 'rows')")
    if doc["base"].get("results_sha256") != sha256_file(Path(run_dir) / "results.json"):
        raise GscError(f"{path} was made from another results.json than {run_dir}'s; make it again with "
                       "python -m gsc_replay.study.ablation")
    return doc


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gsc_replay.study.ablation", description=__doc__.split("\n\n")[0])
    ap.add_argument("base", type=Path, help="run directory of the base sweep")
    ap.add_argument("ablations", nargs="+", help="NAME=RUN_DIR of each ablated sweep")
    ap.add_argument("--json", type=Path, default=None, help="write the rows with each store's provenance")
    ap.add_argument("--markdown", type=Path, default=None, help="write the table to this file too")
    args = ap.parse_args(argv)
    try:
        base = ResultsStore.load(args.base / "results.json")
        abl, runs = {}, []
        for a in args.ablations:
            name, sep, d = a.partition("=")
            if not sep or not name:
                raise GscError(f"ablation {a!r} is not NAME=RUN_DIR")
            abl[name] = ResultsStore.load(Path(d) / "results.json")
            runs.append(d)
        rows = ablation_rows(base, abl)
    except GscError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    text = ablation_markdown(rows)
    print(text, end="")
    if args.markdown is not None:
        atomic_write(args.markdown, lambda f: f.write(text), binary=False)
    if args.json is not None:
        doc = {"base": {"run": str(args.base), "provenance": base.provenance,
                        "evaluated_split": (base.protocol or {}).get("evaluated_split"),
                        "results_sha256": sha256_file(args.base / "results.json")},
               "ablations": {k: {"run": d, "provenance": v.provenance,
                                 "results_sha256": sha256_file(Path(d) / "results.json")}
                             for (k, v), d in zip(abl.items(), runs, strict=True)},
               "rows": rows}
        atomic_write(args.json, lambda f: f.write(json_text(doc) + "\n"), binary=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
