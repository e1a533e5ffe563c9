"""The one table renderer: the paper's Table "Overall performance comparison" as terminal text, Markdown, CSV
and HTML, and the display names of the variants (:data:`LABELS`, :func:`label`).

A table is built once (:class:`Table`: a header and rows of :class:`Cell`) and rendered by
:func:`render_terminal`, :func:`render_markdown`, :func:`render_csv` or :func:`render_html`. This module formats;
it reads and writes no files and computes no statistics.

Names in a table come from a results file (task, variant, constraint names), so the Markdown and CSV renderers
make a cell that a spreadsheet would run as a formula (one starting with ``=``, ``+``, ``-``, ``@``, a tab or a
carriage return) show as text: a leading apostrophe (:func:`inert`); numbers as this module writes them keep
their sign.
"""

from __future__ import annotations

import html
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from gsc_replay.policies.baselines import FAMILIES
from gsc_replay.results import MEET_SHARE, METRICS, Constraint, ResultsStore, TaskResult, VariantSummary, constraint_met
from gsc_replay.study.paper import PAPER_TABLE

COLUMNS = (
    ("cumulative_load_bytes", "Cumulative load (B)", "{:.0f}"),
    ("load_reduction_pct", "Load reduction (%)", "{:.2f}"),
    ("mean_angle_error", "Avg angle error", "{:.3e}"),
    ("angle_error_increase_pct", "Angle err. incr. (%)", "{:.5f}"),
    ("mean_velocity_error", "Avg velocity error", "{:.3e}"),
    ("velocity_error_increase_pct", "Vel. err. incr. (%)", "{:.5f}"),
    ("packets_sent", "Packets sent", "{:.0f}"),
    ("packets_delivered", "Delivered", "{:.0f}"),
)
"""(metric, column title, format) of the comparison table, in the paper's order."""
REPORT_COLUMNS = tuple(c for c in COLUMNS if c[0] not in ("packets_delivered",))
"""The HTML report's columns (no delivered count)."""
LABELS = {"wired": "Wired", "wireless": "Wireless", "fs": "FS", "fs_ppdqn_sc": "FS&PPDQN(SC)",
          "fs_ppdqn_rc": "FS&PPDQN(RC)"}
"""Display names of the fixed variants (the paper's); others are named by :func:`label`."""
SUFFIXES = {"sc": "SC", "rc": "RC", "strict_rel": "SC-rel", "relaxed_rel": "RC-rel"}
BREACH = " ✗"
"""Appended to a cell whose mean breaks its variant's constraint."""


FORMULA_LEADS = ("=", "+", "-", "@", "\t", "\r")
"""First characters that make Excel, LibreOffice Calc or Google Sheets read a cell as a formula."""
_NUM = r"[+-]?(?:\d|\.\d)[\d.eE+-]*"
_NUMBER_TEXT = re.compile(rf"{_NUM}(?:, {_NUM})*(?: ± {_NUM}| \[{_NUM}, {_NUM}\])?(?: %)?(?:{BREACH})?(?: \(.*\))?")
"""A cell as this module writes a number (``-3.21``, ``+0.50 ± 0.10 (FS&Periodic(SC))``, ``12.3, -4.5``,
``-4.2 [-6.0, -2.5]``)."""


def inert(text: str) -> str:
    """``text`` as a spreadsheet shows it instead of running it: an apostrophe before a formula's first character
    (OWASP's advice against CSV injection); anything else unchanged."""
    return "'" + text if text.startswith(FORMULA_LEADS) else text


def md_cell(text: str) -> str:
    """``text`` as one Markdown table cell: :func:`inert` unless it is a number as this module writes it (a sign
    is no formula there, and no name passes for one), ``|`` escaped and line breaks as spaces (a name cannot add
    a column or a row)."""
    if not _NUMBER_TEXT.fullmatch(text):
        text = inert(text)
    return text.replace("|", "\\|").replace("\r", " ").replace("\n", " ")


def esc(x: object) -> str:
    """HTML-escaped text of ``x`` (quotes too)."""
    return html.escape(str(x), quote=True)


def label(v: str) -> str:
    """Display name of a variant: ``fs_ppdqn_sc`` -> FS&PPDQN(SC), ``fs_periodic_rc`` -> FS&Periodic(RC)."""
    if v in LABELS:
        return LABELS[v]
    names = {"ppdqn": "FS&PPDQN", **{k: f.label for k, f in FAMILIES.items()}}
    for key, name in names.items():
        prefix = f"fs_{key}_"
        if v.startswith(prefix):
            rest = v[len(prefix):]
            return f"{name}({SUFFIXES.get(rest, rest)})"
    return v


def breaches(summary: VariantSummary) -> set[str]:
    """Metrics of a variant's mean that break its constraint (angle/velocity increase above the allowed one)."""
    c = summary.constraint
    out: set[str] = set()
    if c is None:
        return out
    if c.relative and not all(k in summary.mean for k in ("mean_angle_error", "mean_velocity_error")):
        return out
    a, v = c.allowed(summary.mean) if c.relative else (c.angle_pct, c.velocity_pct)
    if (summary.mean.get("angle_error_increase_pct") or 0) > a:
        out.add("angle_error_increase_pct")
    if (summary.mean.get("velocity_error_increase_pct") or 0) > v:
        out.add("velocity_error_increase_pct")
    return out


def _missing(x: float | None) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def metric_text(mean: float | None, ci: float | None, fmt: str) -> str:
    """``mean ± ci`` in ``fmt``; ``N/A`` for no (or a NaN) mean; the mean alone for no, zero or NaN interval."""
    if _missing(mean):
        return "N/A"
    text = fmt.format(mean)
    return text if _missing(ci) or not ci else f"{text} ± {fmt.format(ci)}"


@dataclass(frozen=True)
class Cell:
    """One table cell."""

    text: str
    """What the cell shows (plain text)."""
    value: Any = None
    """What the CSV holds (the raw number; None: empty)."""
    metric: str | None = None
    """The metric the cell shows (HTML ``data-metric``)."""
    breach: bool = False
    """The mean breaks the variant's constraint (marked ✗, and in HTML class ``breach``)."""
    html: str | None = None
    """Pre-escaped HTML content, where it differs from the escaped ``text``."""


@dataclass(frozen=True)
class Row:
    variant: str
    """Variant key (HTML ``data-variant``); the first cell shows its label."""
    cells: tuple[Cell, ...]


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    """Column titles, the first one naming the row labels."""
    rows: tuple[Row, ...]


def _shown(c: Cell) -> str:
    return c.text + (BREACH if c.breach and c.text != "N/A" else "")


def _line(cells: Sequence[str], widths: Sequence[int]) -> str:
    return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True)))


def render_terminal(t: Table) -> str:
    """Aligned plain text: the label column left-aligned, numbers right-aligned, a rule under the header."""
    rows = [[label(r.variant)] + [_shown(c) for c in r.cells] for r in t.rows]
    widths = [max(len(r[i]) for r in [list(t.header), *rows]) for i in range(len(t.header))]
    head = _line(t.header, widths)
    return "\n".join([head, "-" * len(head)] + [_line(r, widths) for r in rows])


def render_markdown(t: Table) -> str:
    """A GitHub-flavoured Markdown table (no trailing newline); every cell through :func:`md_cell`."""
    out = ["| " + " | ".join(map(md_cell, t.header)) + " |", "|" + " --- |" * len(t.header)]
    out.extend("| " + " | ".join(map(md_cell, [label(r.variant)] + [_shown(c) for c in r.cells])) + " |"
               for r in t.rows)
    return "\n".join(out)


def csv_value(x: Any) -> Any:
    """A CSV cell: a text through :func:`inert`, anything else (a number) as it is."""
    return inert(x) if isinstance(x, str) else x


def render_csv(t: Table, header: Sequence[str], prefix: Sequence[Any] = ()) -> list[list[Any]]:
    """CSV rows (header first) of the raw values: ``prefix`` (e.g. the task), the label, then every cell's value;
    texts through :func:`inert`."""
    return [list(header)] + [[csv_value(x) for x in [*prefix, label(r.variant), *(c.value for c in r.cells)]]
                             for r in t.rows]


def render_html(t: Table, table_id: str, caption: str, css_class: str = "results") -> str:
    """An HTML table; every text escaped, breaking cells in class ``breach``."""
    head = "".join(f"<th>{esc(h)}</th>" for h in t.header)
    rows = []
    for r in t.rows:
        cells = []
        for c in r.cells:
            attrs = (f' data-metric="{esc(c.metric)}"' if c.metric else "") + (' class="breach"' if c.breach else "")
            body = c.html if c.html is not None else esc(c.text) + (BREACH if c.breach else "")
            cells.append(f"<td{attrs}>{body}</td>")
        rows.append(f'<tr data-variant="{esc(r.variant)}"><td>{esc(label(r.variant))}</td>{"".join(cells)}</tr>')
    return (f'<table class="{esc(css_class)}" id="{esc(table_id)}"><caption>{esc(caption)}</caption>\n'
            f"<tr>{head}</tr>\n" + "\n".join(rows) + "\n</table>")


# --- the comparison table ---------------------------------------------------------------------------------------

def _metric_cells(s: VariantSummary, columns: Sequence[tuple[str, str, str]]) -> list[Cell]:
    bad = breaches(s)
    return [Cell(metric_text(s.mean.get(k), s.ci95.get(k), fmt), s.mean.get(k), k, k in bad) for k, _, fmt in columns]


def _met_markdown(s: VariantSummary) -> Cell:
    if s.not_met is not None:
        return Cell(f"not tuned: {s.not_met}", "not tuned")
    if s.constraint_met_fraction is not None:
        return Cell(f"{100 * s.constraint_met_fraction:.0f}", s.constraint_met_fraction)
    return Cell("", "")


def _met_html(s: VariantSummary) -> Cell:
    if s.not_met is not None:
        met = f"not tuned: {esc(s.not_met)}"
    elif s.constraint is not None:
        frac = s.constraint_met_fraction if s.constraint_met_fraction is not None else math.nan
        met = f"{100 * frac:.0f} % of {s.runs if s.runs is not None else '?'} ({esc(s.constraint.name)})"
    else:
        met = "—"
    if s.tuned is not None and s.tuned.value is not None:
        met += f"; {esc(s.tuned.parameter)} = {s.tuned.value:.4g}"
    return Cell(met, s.constraint_met_fraction, "constraint_met_fraction", html=met)


def comparison_table(variants: Mapping[str, VariantSummary], style: Literal["markdown", "html"]) -> Table:
    """One row per variant: every metric's mean ± 95 % interval (✗ where it breaks the constraint), then the share
    of runs within the constraint (Markdown/CSV: percent; HTML: with the run count, constraint and tuned value)."""
    columns = COLUMNS if style == "markdown" else REPORT_COLUMNS
    met = _met_markdown if style == "markdown" else _met_html
    header = ("Method", *(c[1] for c in columns), "Constraint met (%)" if style == "markdown" else "Constraint met")
    return Table(header, tuple(Row(v, (*_metric_cells(s, columns), met(s))) for v, s in variants.items()))


def table_html(task: str, variants: Mapping[str, VariantSummary]) -> str:
    """The report's comparison table of one task (golden-file tested)."""
    return render_html(comparison_table(variants, "html"), f"table-{task}",
                       "gsc-replay, held-out runs: mean ± 95 % interval")


def _times(x: float | None) -> str:
    return "no gap" if x is None else f"{x:.3g}x"


def gap_text(a: Mapping[str, float | None]) -> str:
    """``angle, velocity`` allowance as multiples of the Wired-to-Wireless gap ("no gap" where it is <= 0);
    "—" for a store made before the gap was recorded."""
    if "angle_x_gap" not in a and "velocity_x_gap" not in a:
        return "—"
    return f"{_times(a.get('angle_x_gap'))}, {_times(a.get('velocity_x_gap'))}"


def allowance_text(t: TaskResult) -> str:
    """One line: every constraint's allowed increases as multiples of the Wireless twin's mean error and of the
    Wired-to-Wireless gap (Wireless's mean error minus Wired's) on these runs."""
    if not t.allowances:
        return ""
    parts = []
    for name, a in t.allowances.items():
        part = f"{name} {_times(a['angle_x_wireless'])} angle, {_times(a['velocity_x_wireless'])} velocity"
        if "angle_x_gap" in a:
            part += f" of Wireless's error, {gap_text(a).replace(', ', ' angle, ')} velocity of the gap"
        parts.append(part)
    return ("Allowed increase as a multiple of Wireless's mean error and of the Wired-to-Wireless gap (Wireless's "
            "mean error minus Wired's) on these runs: " if any("angle_x_gap" in a for a in t.allowances.values())
            else "Allowed increase as a multiple of Wireless's mean error on these runs: ") + "; ".join(parts) + "."


def _pm(mean: float | None, ci: float | None, fmt: str = "{:+.2f}") -> str:
    if _missing(mean):
        return "N/A"
    return fmt.format(mean) + ("" if _missing(ci) or not ci else f" ± {fmt.format(ci).lstrip('+')}")


SEED_HEADER = ("Method", "Interval", "Load red. per training seed (%)", "Met per seed (%)", "Seeds meeting",
               "Δ load vs best baseline (pts)", "Δ angle incr.", "Δ vel. incr.")


def seeds_table(variants: Mapping[str, VariantSummary]) -> Table:
    """Per policy: what its interval is, the training seeds' load reductions and met shares, the share of seeds
    meeting their constraint on >= 95 % of runs, and the paired difference against the best baseline."""
    rows = []
    for v, s in variants.items():
        if s.constraint is None or s.not_met is not None:
            continue
        per = s.train_seeds or ()
        load = ", ".join(f"{x.mean.get('load_reduction_pct', math.nan):.2f}" for x in per) or "—"
        met = ", ".join(f"{100 * x.constraint_met_fraction:.0f}" for x in per) or (
            "—" if s.constraint_met_fraction is None else f"{100 * s.constraint_met_fraction:.0f}")
        meeting = "—" if s.seeds_meeting is None else f"{round(s.seeds_meeting * len(per))}/{len(per)}"
        p = s.paired
        if p is None:
            diff = [Cell("reference" if any(x.paired is not None and x.paired.against == v
                                            for x in variants.values()) else "—")] + [Cell("")] * 2
        else:
            diff = [Cell(f"{_pm(p.mean.get(m), p.ci95.get(m), f)} ({label(p.against)})" if k == 0 else
                         _pm(p.mean.get(m), p.ci95.get(m), f), p.mean.get(m), m)
                    for k, (m, f) in enumerate((("load_reduction_pct", "{:+.2f}"),
                                                ("angle_error_increase_pct", "{:+.5f}"),
                                                ("velocity_error_increase_pct", "{:+.5f}")))]
        rows.append(Row(v, (Cell(s.interval or ""), Cell(load), Cell(met), Cell(meeting, s.seeds_meeting), *diff)))
    return Table(SEED_HEADER, tuple(rows))


PAPER_CELL = {"strict": "FS&PPDQN(SC)", "strict-rel": "FS&PPDQN(SC)", "relaxed": "FS&PPDQN(RC)",
              "relaxed-rel": "FS&PPDQN(RC)"}
"""The paper's variant each constraint preset is compared with (its SC and RC rows)."""


HEADLINE_HEADER = ("Task", "Constraint", "Allowance / gap (angle, velocity)", "Allowance / Wireless error",
                   "FS alone load red. (%)", "FS alone met (%)", "FS&PPDQN load red. (%)", "Per seed",
                   "Seeds meeting", "Final multipliers", "Best baseline load red. (%)", "Met (%)",
                   "FS&PPDQN − baseline (pts)", "Verdict (Holm p)", "Matched-error baselines load red. (%)",
                   "Paper FS&PPDQN (%)")
"""The headline table's columns (one row per task and constraint preset)."""


def _load(s: VariantSummary | None) -> str:
    """A sender's test load reduction, ``mean ± 95 % interval`` in percent, one decimal."""
    if s is None:
        return "—"
    return _pm(s.mean.get("load_reduction_pct"), s.ci95.get("load_reduction_pct"), "{:.1f}")


def fallback_text(t: TaskResult, s: VariantSummary) -> str:
    """``infeasible → FS alone 31.7 ± 0.5 (fallback)``: an infeasible sender's cell, its fallback's test figure."""
    fb = s.infeasible
    assert fb is not None
    name = "FS alone" if fb.sender == "fs" else "Wireless"
    return f"infeasible → {name} {_load(t.variants.get(fb.sender))} (fallback)"


def multipliers_text(t: TaskResult, variant: str) -> str:
    """Whether each constraint bound: per multiplier, in how many training seeds its final value is positive
    (and the largest), e.g. ``λ1 > 0 in 2 of 3 seeds (max 0.12); λ2 > 0 in 3 of 3 (max 0.5)``."""
    recs = [r for k, r in t.training.items() if (r.variant or k) == variant]
    lams = [r.final_lambdas for r in recs if r.final_lambdas]
    if not lams:
        return "—"
    parts = []
    for i in range(max(len(x) for x in lams)):
        vals = [float(x[i]) for x in lams if len(x) > i]
        pos = [v for v in vals if v > 0]
        parts.append(f"λ{i + 1} > 0 in {len(pos)} of {len(vals)}" + (" seeds" if i == 0 else "")
                     + (f" (max {max(pos):.3g})" if pos else ""))
    return "; ".join(parts)


def _param(family: str, value: float) -> str:
    fam = FAMILIES.get(family)
    name = fam.param.split(" ")[0] if fam is not None else "value"
    return f"{name} = {value:.4g}"


def comparison_of(store: ResultsStore | None, table: str, task: str, policy: str,
                  against: str) -> Mapping[str, Any] | None:
    """The store's comparison row (:func:`gsc_replay.study.comparisons.store_comparisons`) of ``policy`` against
    ``against`` in ``table`` on ``task``; None where the store has none."""
    for r in (store.comparisons or ()) if store is not None else ():
        if (r.get("table"), r.get("task"), r.get("policy"), r.get("against")) == (table, task, policy, against):
            return r
    return None


def interval_text(r: Mapping[str, Any], fmt: str = "{:+.1f}") -> str:
    """A comparison's mean difference and its two-way 95 % interval: ``-4.2 [-6.0, -2.5]``."""
    return f"{fmt.format(r['mean'])} [{fmt.format(r['lo'])}, {fmt.format(r['hi'])}]"


def verdict_text(r: Mapping[str, Any] | None) -> str:
    """``better (p 0.003)`` / ``level (p 0.41)`` / ``worse (p <0.001)``: the verdict and the Holm-adjusted p."""
    if r is None:
        return "—"
    p = float(r["p_holm"])
    return f"{r['verdict']} (p {'<0.001' if p < 0.001 else f'{p:.3f}'})"


def matched_text(t: TaskResult, variant: str, store: ResultsStore | None = None, task: str = "") -> str:
    """Every baseline family's test load reduction at the learned policy's validation error, with its
    parameter, and (given the store) the learned policy's paired difference against it with its two-way
    interval and verdict; "—" and the reason where there is none."""
    ms = (t.matched or {}).get(variant)
    if not ms:
        return "—"
    parts = []
    for m in ms:
        name = FAMILIES[m.family].label.removeprefix("FS&") if m.family in FAMILIES else m.family
        if m.value is None or m.summary is None:
            parts.append(f"{name} none (outside its frontier)")
        else:
            r = None if m.paired is None else comparison_of(store, "matched error", task, variant, m.paired.against)
            vs = "" if r is None else f"; Δ {interval_text(r)}, {verdict_text(r)}"
            parts.append(f"{name} {_load(m.summary)} ({_param(m.family, m.value)}{vs})")
    return "; ".join(parts)


def _best_baseline(t: TaskResult, s: VariantSummary, c: Constraint) -> tuple[str, str, VariantSummary | None]:
    """(cell text, met text, summary) of the best baseline under ``c``: the paired comparison's reference, or
    "infeasible → fallback" where every family tuned under ``c`` has no parameter that met it on validation."""
    ref = t.variants.get(s.paired.against) if s.paired is not None else None
    if ref is not None and s.paired is not None:
        met = "—" if ref.constraint_met_fraction is None else f"{100 * ref.constraint_met_fraction:.0f}"
        return f"{label(s.paired.against)} {_load(ref)}", met, ref
    fams = [b for v, b in t.variants.items() if b.tuned is not None and b.constraint is not None
            and b.constraint.name == c.name]
    if fams and all(b.not_met is not None for b in fams):
        fb = next((b for b in fams if b.infeasible is not None), None)
        if fb is not None:
            return "all families " + fallback_text(t, fb), "—", None
        return "no family met it on validation", "—", None
    return "—", "—", None


def headline(store: ResultsStore) -> tuple[Table, list[str]]:
    """The headline table (one row per task and constraint preset; :data:`HEADLINE_HEADER`) and its notes.

    Per row: the allowance as multiples of the Wired-to-Wireless gap and of the Wireless error, FS alone's test
    load reduction and its share of test runs within the constraint, FS&PPDQN's load reduction (mean ± across-seed
    interval, each training seed's, seeds meeting) or, for an infeasible cell, "infeasible → fallback" and the
    fallback's test figure, the final multipliers, the best baseline (chosen on validation runs) and the paired
    difference, every baseline family at the learned policy's validation error, the paper's analogous figure."""
    rows: list[Row] = []
    notes: list[str] = []
    for task, t in store.tasks.items():
        if not isinstance(t, TaskResult):
            continue
        for v, s in t.variants.items():
            if not v.startswith("fs_ppdqn_") or s.constraint is None:
                continue
            c = s.constraint
            al = (t.allowances or {}).get(c.name)
            allow = "—" if al is None else f"{_times(al['angle_x_wireless'])}, {_times(al['velocity_x_wireless'])}"
            n_seeds = len(s.train_seeds or ())
            meeting = "—" if s.seeds_meeting is None else f"{round(s.seeds_meeting * n_seeds)}/{n_seeds}"
            per = ", ".join(f"{x.mean.get('load_reduction_pct', math.nan):.1f}" for x in s.train_seeds or ())
            base, met, _ = _best_baseline(t, s, c)
            fs_met = _fs_met_share(t.variants.get("fs"), c)
            paper = PAPER_TABLE.get(task, {}).get(PAPER_CELL.get(c.name, ""))
            cmp = None if s.paired is None else comparison_of(store, "best baseline", task, v, s.paired.against)
            if s.infeasible is not None:
                learned = fallback_text(t, s)
                diff = "— (infeasible)"
                cmp = None
                matched = "— (learned infeasible)"
                own = _load(s) + (f", met {100 * s.constraint_met_fraction:.0f} %"
                                  if s.constraint_met_fraction is not None else "")
                notes.append(f"- {task}, {c.name}: infeasible: {s.infeasible.reason}; {s.infeasible.basis}, so the "
                             f"row shows {'FS alone' if s.infeasible.sender == 'fs' else 'Wireless'}'s test figures "
                             f"as the fallback (the learned networks' own: load red. {own}).")
            else:
                learned = _load(s) + (f" (met {100 * s.constraint_met_fraction:.0f} %)"
                                      if s.constraint_met_fraction is not None else "")
                diff = ("—" if s.paired is None else interval_text(cmp) if cmp is not None else
                        _pm(s.paired.mean.get("load_reduction_pct"), s.paired.ci95.get("load_reduction_pct"),
                            "{:+.1f}"))
                matched = matched_text(t, v, store, task)
            rows.append(Row(task, tuple(Cell(x) for x in (
                c.name + (" (relative)" if c.relative else ""), "—" if al is None else gap_text(al), allow,
                _load(t.variants.get("fs")), "—" if fs_met is None else f"{100 * fs_met:.0f}", learned,
                per or "—", meeting, multipliers_text(t, v), base, met, diff, verdict_text(cmp), matched,
                "—" if paper is None else f"{paper[1]:.1f}"))))
            if s.infeasible is None and s.seeds_meeting is not None and n_seeds \
                    and round(s.seeds_meeting * n_seeds) < n_seeds and fs_met is not None:
                short = n_seeds - round(s.seeds_meeting * n_seeds)
                why = (f"FS alone meets it on only {100 * fs_met:.0f} % of the runs, below the "
                       f"{100 * MEET_SHARE:.0f} % a seed needs, so a policy that only removes FS's messages starts "
                       "from a constraint already broken" if fs_met < MEET_SHARE else
                       f"FS alone meets it on {100 * fs_met:.0f} % of the runs, so the shortfall is the learned "
                       "policies' own (they send too little on these episodes)" + _selection_text(t, s))
                notes.append(f"- {task}, {c.name}: {short} of {n_seeds} seeds below {100 * MEET_SHARE:.0f} % of "
                             f"runs meeting the constraint; {why}.")
            for m in (t.matched or {}).get(v, ()):
                if m.value is None and m.note:
                    fam = FAMILIES[m.family].label if m.family in FAMILIES else m.family
                    notes.append(f"- {task}, {c.name}: no matched-error {fam}: {m.note}.")
        if t.matched_note:
            notes.append(f"- {task}: {t.matched_note}.")
    return Table(HEADLINE_HEADER, tuple(rows)), notes


def headline_table(store: ResultsStore) -> str:
    """The headline table as Markdown, then its notes: every infeasible cell and its fallback, every cell where
    some seed does not meet its constraint (saying whether FS alone does: a policy that only removes FS's
    messages starts from FS's errors), and why a matched-error comparison is missing."""
    table, notes = headline(store)
    return render_markdown(table) + "\n" + ("\n" + "\n".join(notes) + "\n" if notes else "")


def headline_html(store: ResultsStore) -> str:
    """The headline table as HTML (the report's summary), its notes as a list under it."""
    table, notes = headline(store)
    if not table.rows:
        return ""
    split = (store.protocol or {}).get("evaluated_split", "test")
    out = render_html(table, "headline-table", f"Per task and constraint: {split} runs, mean ± 95 % interval (a "
                      "learned policy's over training seeds x episodes); percentages of the load or of runs",
                      "results headline")
    if notes:
        out += '<ul class="notes">' + "".join(f"<li>{esc(n.removeprefix('- '))}</li>" for n in notes) + "</ul>"
    return out


def _selection_text(t: TaskResult, s: VariantSummary) -> str:
    """What each short seed's snapshot selection saw on the validation runs (its training record's
    ``selection``): whether any snapshot passed the selection's margin on every run, and how close the kept
    one came to the allowance there."""
    by_stage = {r.stage: r for r in t.training.values()}
    parts = []
    for sd in s.train_seeds or ():
        sel = getattr(by_stage.get(sd.stage), "selection", None)
        if sd.meets or not sel or "any_feasible" not in sel:
            continue
        kept = next((c for c in sel.get("candidates", ()) if c.get("episode") == sel.get("kept_episode")), None)
        worst = "" if kept is None else \
            f", its worst validation run at {kept['worst_increase_over_allowed']:.2f} of the allowance"
        parts.append(f"seed {sd.train_seed} (met on {100 * sd.constraint_met_fraction:.0f} % of test runs): "
                     + ("a snapshot passed the selection margin on every validation run, so these test "
                        "episodes ask more than validation did" if sel["any_feasible"] else
                        "no snapshot passed the selection margin on every validation run, so the least-breaking "
                        "one was kept") + worst)
    return "; " + "; ".join(parts) if parts else ""


def _fs_met_share(fs: VariantSummary | None, c: Constraint) -> float | None:
    """Share of FS alone's runs (its per-run records in the store) that meet ``c``; None without records."""
    if fs is None or not fs.per_seed:
        return None
    return sum(constraint_met(r, c) for r in fs.per_seed) / len(fs.per_seed)


AGGREGATE_HEADER = ("Constraint", "Sender", "IQM load red. (%)", "95 % interval", "Runs", "Runs met (%)")
"""The aggregate table's columns: per constraint and sender, the IQM across tasks and runs."""


def aggregate_table(store: ResultsStore) -> Table:
    """Per constraint, every sender's interquartile mean of load reduction over every (training seed, episode)
    run of every task, its stratified-bootstrap interval, and the share of its runs within the constraint."""
    rows = []
    for cname, agg in (store.aggregates or {}).items():
        for v, a in agg["senders"].items():
            rows.append(Row(cname, (Cell(label(v)), Cell(f"{a['iqm']:.1f}", a["iqm"]),
                                    Cell(f"[{a['lo']:.1f}, {a['hi']:.1f}]"), Cell(str(a["runs"])),
                                    Cell(f"{100 * a['met_share']:.0f}", a["met_share"]))))
    return Table(AGGREGATE_HEADER, tuple(rows))


COMPARISON_HEADER = ("Table", "Task", "Constraint", "Policy", "Against", "Δ load red. (pts) [95 %]", "p",
                     "p (Holm)", "Verdict", "Seeds x episodes")
"""Every learned-vs-baseline comparison with its two-way interval and Holm-adjusted p-value."""


def comparisons_table(store: ResultsStore) -> Table:
    rows = tuple(Row(r["table"], (Cell(r["task"]), Cell(r["constraint"]), Cell(label(r["policy"])),
                                  Cell(label(r["against"].removesuffix("@matched"))), Cell(interval_text(r, "{:+.2f}")),
                                  Cell(f"{r['p']:.4f}"), Cell(f"{r['p_holm']:.4f}"), Cell(r["verdict"]),
                                  Cell(f"{r['seeds']} x {r['episodes']}")))
                 for r in store.comparisons or ())
    return Table(COMPARISON_HEADER, rows)


def store_tables(store: ResultsStore | Mapping[str, Any]) -> tuple[str, list[list[Any]]]:
    """Markdown (one table per task) and CSV rows of the comparison table, from a results store."""
    if not isinstance(store, ResultsStore):
        store = ResultsStore.from_json(store)
    cols = [c for c in COLUMNS if c[0] in METRICS]
    csv_rows: list[list[Any]] = [["task", "method"] + [c[1] for c in cols] + ["constraint met (%)"]]
    md = []
    for task, t in store.tasks.items():
        md.append(f"### {task}\n")
        if not isinstance(t, TaskResult):
            md.append(f"Not run: {t.error}\n")
            continue
        table = comparison_table(t.variants, "markdown")
        md.append(render_markdown(table))
        md.append("")
        if t.allowances:
            md.append(allowance_text(t) + "\n")
        seeds = seeds_table(t.variants)
        if any(s.train_seeds or s.paired for s in t.variants.values()):
            md.append(render_markdown(seeds))
            md.append("")
        csv_rows.extend(render_csv(table, [], [task])[1:])
    if store.comparisons:
        md.append("### Comparisons (two-way intervals, Holm-adjusted within each table)\n")
        md.append(render_markdown(comparisons_table(store)))
        md.append("")
    if store.aggregates:
        md.append("### Across tasks: interquartile mean (stratified bootstrap)\n")
        md.append(render_markdown(aggregate_table(store)))
        md.append("")
    return "\n".join(md) + "\n", csv_rows


def replay_table(variants: Mapping[str, Mapping[str, Any]]) -> str:
    """The replay command's terminal table: one row per variant of a replay's summary (``replay()["variants"]``),
    each cell the mean over seeds ± the 95 % interval half-width."""
    rows = tuple(Row(v, tuple(Cell(metric_text(s.get(k), s.get(f"{k}_ci95"), fmt), s.get(k), k)
                              for k, _, fmt in COLUMNS))
                 for v, s in variants.items())
    return render_terminal(Table(("Method", *(c[1] for c in COLUMNS)), rows))
