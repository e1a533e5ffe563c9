"""Names from a results file cannot be formulas in a spreadsheet: the Markdown and CSV exports of the comparison
tables (``tables.md``/``tables.csv`` of a report, ``results --markdown``) show a cell starting with ``=``, ``+``,
``-``, ``@``, a tab or a carriage return as text (a leading apostrophe); numbers keep their sign; a ``|`` in a
name stays inside its cell."""

from __future__ import annotations

import csv
import io
import re

from gsc_replay.results import ResultsStore, TaskResult, TraceRef, VariantSummary
from gsc_replay.study.report import markdown_and_csv
from gsc_replay.study.tables import FORMULA_LEADS, headline_table, inert, md_cell, store_tables

HOSTILE = ['=HYPERLINK("http://example.invalid/?"&A1,"open")', "+cmd|' /C calc'!A0", "-2+3+cmd|' /C calc'!A0",
           "@SUM(1+1)*cmd|' /C calc'!A0", "\t=1+1", "\r=1+1"]
NUMBER = re.compile(r"[+-]?(?:\d|\.\d)[\d.eE+-]*")


def _summary(load_reduction: float, **more) -> VariantSummary:
    return VariantSummary.from_json({"cumulative_load_bytes": 1000.0, "load_reduction_pct": load_reduction,
                                     "mean_angle_error": 4.2e-8, "angle_error_increase_pct": -0.5,
                                     "mean_velocity_error": 3.1e-6, "velocity_error_increase_pct": 0.0,
                                     "packets_sent": 100.0, "packets_delivered": 97.0, **more})


def _store() -> ResultsStore:
    variants = {"wired": _summary(0.0), "fs": _summary(-12.5), "a|b": _summary(1.0)}
    variants.update({name: _summary(3.0) for name in HOSTILE})
    variants["fs_ppdqn_sc"] = _summary(86.6, runs=40, constraint_met_fraction=0.25,
                                       constraint={"name": "=1+2", "angle_pct": 0.002, "velocity_pct": 0.005})
    task = TaskResult(variants=variants, training={}, trace=TraceRef("stages/none.npz", "e.mcap", 0), logs=[],
                      train_episodes=[], eval_episodes=[], disjoint_episodes=True)
    return ResultsStore(config={}, provenance={}, wall_s={}, tasks={"@task": task, "push_pull": task})


def _markdown_cells(md: str) -> list[str]:
    """Every cell of every Markdown table row (a ``\\|`` is no separator)."""
    return [c.strip() for line in md.splitlines() if line.startswith("| ") and not re.fullmatch(r"\|( --- \|)+", line)
            for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def _spreadsheet_runs(cell: str) -> bool:
    """Whether a spreadsheet would take a CSV cell for a formula: it starts with one of the leads and is not a
    number."""
    try:
        float(cell)
    except ValueError:
        return cell.startswith(FORMULA_LEADS)
    return False


def test_markdown_tables_show_hostile_names_as_text():
    md, _ = store_tables(_store())
    cells = _markdown_cells(md)
    assert [c for c in cells if c.startswith(FORMULA_LEADS) and not NUMBER.fullmatch(c.split(" ")[0])] == []
    for name in HOSTILE:
        assert md_cell(name) in cells and md_cell(name).startswith("'")
    assert "-12.50" in cells and "a\\|b" in cells  # a negative number as it is; the name's | escaped
    headline = _markdown_cells(headline_table(_store()))
    assert "'@task" in headline and "'=1+2" in headline and "@task" not in headline


def test_csv_tables_show_hostile_names_as_text():
    _, text = markdown_and_csv(_store())
    rows = list(csv.reader(io.StringIO(text)))
    cells = [c for row in rows for c in row]
    assert [c for c in cells if _spreadsheet_runs(c)] == []
    for name in HOSTILE:
        assert inert(name) in cells
    assert "'@task" in cells
    assert "-12.5" in cells  # a number keeps its sign
    _, rows_raw = store_tables(_store())
    assert -12.5 in [x for row in rows_raw for x in row]  # ... and stays a number in the rows


def test_inert_and_md_cell():
    assert inert("=1") == "'=1" and inert("plain") == "plain" and inert("") == ""
    assert md_cell("-3.21") == "-3.21" and md_cell("+0.50 ± 0.10 (FS&Periodic(SC))").startswith("+")
    assert md_cell("-2+3+cmd|x") == "'-2+3+cmd\\|x" and md_cell("line\nbreak") == "line break"
