"""``gsc-replay report RUN_DIR``: one self-contained HTML page from a sweep's results store.

The report reads ``results.json``, the per-slot traces (``stages/trace_*.npz``)
and, for the per-episode page, the per-run table; nothing else, and it never replays or trains. Figures are
matplotlib PNGs embedded as data URIs, so ``index.html`` opens from disk with no network and no
server. Every string that comes from a log, a config or a file name is escaped,
and every link is a percent-encoded relative file path (a ``javascript:`` or
other URL in a results file becomes a file name, never a scheme). The trace path
in a results file must lie inside the run directory and be a regular ``.npz``
with the arrays the figures need; anything else is a one-line error naming the
file and the field, before anything is written.
Next to ``index.html`` the tables are written as ``tables.md`` and ``tables.csv``, the rows behind each figure as
one CSV each in ``figure-data/`` (linked under the figure), and a per-episode page ``episodes.html`` (and
``episodes.csv``) from the run's per-run table ``runs.parquet``/``runs.csv``, or saying plainly that it is absent.

What it holds (the paper's Table "Overall performance comparison" and its
Figs. "Comparison of instant communication load", "... angle error",
"... velocity error", "Training performance ... with PID controller"):
a summary; per task first the headline figure (load reduction against error
increase, one point per held-out run of every policy, a marker per training
seed, filled where the run meets its constraint and open where it breaks it, each
constraint's allowed region shaded; error increases in percentage points of the normalised error over the Wireless
twin's, as everywhere in the report), the comparison table with 95 % intervals and constraint marks beside
the paper's published figures, load and errors against time as small multiples
(one panel per policy family, Wired and Wireless in each, a rolling mean and a
linear increase row where the log scale hides the difference), the FS and
ground-truth phase timelines, the training curves per constraint, and links to
the files. No two text labels of a figure overlap (:func:`tidy_labels`, checked by :func:`overlapping_labels`).
"""

from __future__ import annotations

import base64
import csv
import functools
import io
import itertools
import math
import os
import re
import stat
import urllib.parse
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write_all, ensure_dir
from gsc_replay.loaders import load_npz
from gsc_replay.policies.baselines import FAMILIES
from gsc_replay.results import (
    ConditionStudy,
    Constraint,
    FailedTask,
    ParetoStudy,
    ResultsStore,
    RunRecord,
    TaskResult,
    TestStudy,
    TrainingRecord,
    VariantSummary,
    constraint_met,
)
from gsc_replay.sim.features import FS_PHASES
from gsc_replay.study.ablation import ABLATIONS_FILE, ablation_table, load_ablations
from gsc_replay.study.paper import PAPER_COLUMNS, PAPER_TABLE
from gsc_replay.study.tables import (
    SUFFIXES,
    aggregate_table,
    allowance_text,
    breaches,
    comparisons_table,
    esc,
    headline_html,
    headline_table,
    inert,
    label,
    render_html,
    seeds_table,
    store_tables,
    table_html,
)

__all__ = ["breaches", "episodes_page", "label", "load_results", "overlapping_labels", "render", "table_html",
           "tidy_labels", "write_report"]

COLOURS = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c")

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:1.5rem auto;max-width:1200px;
padding:0 1rem;color:#222;line-height:1.4}
h1{font-size:1.6rem;margin-bottom:.2rem}h2{border-bottom:2px solid #ccc;padding-bottom:.2rem;margin-top:2.5rem}
table{border-collapse:collapse;margin:.6rem 0;font-size:.85rem}
th,td{border:1px solid #ccc;padding:.25rem .5rem;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
td.breach{background:#fde2e1;color:#a00;font-weight:600}
table.paper{color:#555}table.paper caption,table.results caption{caption-side:top;text-align:left;font-weight:600;
padding:.2rem 0}
.missing{background:#fff4d6;border-left:4px solid #e0a800;padding:.4rem .7rem}
figure{margin:1rem 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.85rem;color:#555}p.download{font-size:.85rem;margin:.2rem 0}
dl.summary{display:grid;grid-template-columns:max-content auto;gap:.15rem 1rem;font-size:.9rem}
dl.summary dt{font-weight:600}dl.summary dd{margin:0}
code{font-size:.85em}
"""


def load_results(run_dir: Path) -> ResultsStore:
    """The results store of a sweep's run directory.

    Raises:
        GscError: no ``results.json``, not JSON, or not a store of format version 1 (naming the file and field).
    """
    path = Path(run_dir) / "results.json"
    if not path.exists():
        raise GscError(f"{run_dir} has no results.json; give the directory of a `gsc-replay sweep` run")
    return ResultsStore.load(path)


def _fmt(val: float | None, fmt: str) -> str:
    if val is None or (isinstance(val, float) and math.isnan(val)):
        return "N/A"
    return fmt.format(val)


def paper_table_html(task: str) -> str:
    rows = PAPER_TABLE.get(task)
    if not rows:
        return '<p class="missing">The paper has no figures for this task.</p>'
    fmts = ("{:.0f}", "{:.1f}", "{:.3e}", "{:.4f}", "{:.3e}", "{:.4f}")
    head = "".join(f"<th>{esc(c)}</th>" for c in PAPER_COLUMNS)
    body = "\n".join(f"<tr><td>{esc(m)}</td>"
                     + "".join(f"<td>{esc(_fmt(v, f))}</td>" for v, f in zip(vals, fmts, strict=True))
                     + "</tr>" for m, vals in rows.items())
    return (f'<table class="paper" id="paper-{esc(task)}"><caption>The paper\'s published figures (simulations), '
            f'for reference</caption>\n<tr><th>Method</th>{head}</tr>\n{body}\n</table>')


def _png(fig: Any) -> str:
    """``fig`` as an inline PNG (a data URI), its labels made readable first (:func:`tidy_labels`)."""
    tidy_labels(fig)
    return _png_uri(fig)


def _png_uri(fig: Any) -> str:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


FIG_DPI = 90
"""Resolution of the report's PNGs."""


def _figure(uri: str, alt: str, caption: str, fig_id: str | None = None, panels: str | None = None,
            data: str | None = None, data_what: str = "the runs behind this figure") -> str:
    """``<figure>`` of an inline PNG; ``fig_id`` its id, ``panels`` (a data-panels attribute) its panels' titles,
    ``data`` the link to the CSV of the rows it draws (under the caption)."""
    attrs = (f' id="{esc(fig_id)}"' if fig_id else "") + (f' data-panels="{esc(panels)}"' if panels else "")
    return (f'<figure{attrs}><img src="{uri}" alt="{esc(alt)}"><figcaption>{esc(caption)}</figcaption>'
            f"{_download(data, data_what)}</figure>")


def _plt() -> Any:
    """matplotlib's pyplot on the Agg backend (imported here, not at module level: heavy, and only for figures)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


# --- labels that do not overlap ----------------------------------------------------------------------------------

Placement = tuple[tuple[float, float], tuple[float, float], str, str]
"""Where a movable label may go: its anchor ``xy`` (in the label's own ``xycoords``), its offset from it in points,
and its horizontal and vertical alignment."""


def drawn_texts(fig: Any) -> list[Any]:
    """Every text artist that a draw of ``fig`` renders (visible, not blank), in drawing order: tick labels of ticks
    in view, axis labels, titles, legend entries, annotations whose point is inside their axes.

    The draw is watched rather than the artists listed, because matplotlib keeps tick labels of ticks out of view
    and annotations it skips: only what reaches the renderer counts.
    """
    from matplotlib.text import Text  # noqa: PLC0415 - heavy (matplotlib); only the figures need it

    seen: list[Any] = []
    original = Text.draw

    @functools.wraps(original)
    def watched(self: Any, renderer: Any) -> Any:
        seen.append(self)
        return original(self, renderer)

    Text.draw = watched  # type: ignore[method-assign]
    try:
        fig.canvas.draw()
    finally:
        Text.draw = original  # type: ignore[method-assign]
    return [t for t in dict.fromkeys(seen) if t.get_visible() and t.get_text().strip()]


def _overlap(a: Any, b: Any, tol: float = 0.5) -> bool:
    """Whether two pixel boxes share more than ``tol`` pixels in both directions (touching is not overlapping)."""
    return (min(a.x1, b.x1) - max(a.x0, b.x0) > tol) and (min(a.y1, b.y1) - max(a.y0, b.y0) > tol)


def text_box(t: Any, renderer: Any) -> Any:
    """The pixel box of a text artist's text alone (an annotation's leader line left out)."""
    from matplotlib.text import Annotation, Text  # noqa: PLC0415 - heavy (matplotlib); only the figures need it

    if isinstance(t, Annotation):
        t.update_positions(renderer)
        return Text.get_window_extent(t, renderer)
    return t.get_window_extent(renderer)


def overlapping_labels(fig: Any) -> list[tuple[str, str]]:
    """Every pair of drawn text labels of ``fig`` whose extents overlap (pixels, after a draw), as their texts;
    [] for a figure in which every label can be read."""
    texts = drawn_texts(fig)
    renderer = fig.canvas.get_renderer()
    boxes = [text_box(t, renderer) for t in texts]
    return [(texts[i].get_text(), texts[j].get_text()) for i, j in itertools.combinations(range(len(texts)), 2)
            if _overlap(boxes[i], boxes[j])]


def _thin_ticks(fig: Any, texts: list[Any]) -> list[Any]:
    """Drop every other major tick (keeping 0) of any axis whose drawn tick labels overlap, until none do;
    ``texts`` are the drawn texts of the last draw, and the drawn texts after thinning are returned."""
    for _ in range(5):
        drawn = set(map(id, texts))
        renderer = fig.canvas.get_renderer()
        changed = False
        for ax in fig.axes:
            for axis in (ax.xaxis, ax.yaxis):
                boxes = [text_box(t, renderer) for t in axis.get_majorticklabels() if id(t) in drawn]
                if not any(_overlap(a, b) for a, b in itertools.combinations(boxes, 2)):
                    continue
                lo, hi = sorted(axis.get_view_interval())
                locs = [float(x) for x in axis.get_majorticklocs() if lo <= x <= hi]
                zero = locs.index(0.0) if 0.0 in locs else 0
                axis.set_ticks([x for i, x in enumerate(locs) if (i - zero) % 2 == 0])
                changed = True
        if not changed:
            break
        texts = drawn_texts(fig)
    return texts


def _marks(ax: Any) -> np.ndarray:
    """Pixel positions of the data marks of ``ax``: scatter points and line markers."""
    pts = [c.get_offset_transform().transform(c.get_offsets()) for c in ax.collections
           if len(c.get_offsets()) and c.get_offset_transform() is not None]
    pts += [ln.get_transform().transform(ln.get_xydata()) for ln in ax.get_lines()
            if ln.get_marker() not in (None, "", "None", " ") and len(ln.get_xydata())]
    pts = [p for p in pts if p.ndim == 2 and p.shape[1] == 2]
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def tidy_labels(fig: Any, movable: Sequence[tuple[Any, Sequence[Placement]]] = ()) -> list[str]:
    """Make every label of ``fig`` readable: draw it and freeze its layout, thin tick labels that collide, then put
    each movable annotation (in the order given: the first ones get the best places) at the first of its
    placements that stays inside its axes and overlaps no other label, preferring one that covers the fewest data
    marks; an annotation with no such place is hidden. Returns the hidden annotations' texts."""
    texts = drawn_texts(fig)  # a draw: the layout is done
    if fig.get_layout_engine() is not None:
        fig.set_layout_engine("none")  # the layout of this draw is the one saved: no label moves after the check
    texts = _thin_ticks(fig, texts)
    renderer = fig.canvas.get_renderer()
    mine = {id(a) for a, _ in movable}
    shown = set(map(id, texts))
    taken = [text_box(t, renderer) for t in texts if id(t) not in mine]
    marks = {id(ax): _marks(ax) for ax in fig.axes}
    hidden = []
    for ann, places in movable:
        if id(ann) not in shown:  # its point lies outside its axes: matplotlib does not draw it
            continue
        frame = ann.axes.bbox
        best: tuple[int, int, Any] | None = None
        for k, place in enumerate(places):
            _place(ann, place)
            box = text_box(ann, renderer)
            inside = (box.x0 >= frame.x0 - 1 and box.x1 <= frame.x1 + 1 and box.y0 >= frame.y0 - 1
                      and box.y1 <= frame.y1 + 1)
            if not inside or any(_overlap(box, b, tol=-3.0) for b in taken):
                continue
            pts = marks[id(ann.axes)]
            covered = int(((pts[:, 0] > box.x0 - 2) & (pts[:, 0] < box.x1 + 2) & (pts[:, 1] > box.y0 - 2)
                           & (pts[:, 1] < box.y1 + 2)).sum())
            if best is None or covered < best[0]:
                best = (covered, k, box)
            if covered == 0:
                break
        if best is None:
            ann.set_visible(False)
            hidden.append(ann.get_text().replace("\n", " "))
            continue
        _place(ann, places[best[1]])
        taken.append(best[2])
    return hidden


LEADER_PT = 20.0
"""A label placed further than this from its point (points) is joined to it by a thin leader line."""


LEADER = {"arrowstyle": "-", "lw": 0.6, "color": "#777", "shrinkA": 0, "shrinkB": 7}
"""The leader line of a label made with ``arrowprops=LEADER`` (shown only when the label is placed far)."""


def _place(ann: Any, place: Placement) -> None:
    """Put an annotation at ``place``; its leader line (if it has one) shown only when it is far from its point."""
    xy, offset, ha, va = place
    ann.xy, ann.xyann = xy, offset
    ann.set_horizontalalignment(ha)
    ann.set_verticalalignment(va)
    if ann.arrow_patch is not None:
        ann.arrow_patch.set_visible(math.hypot(*offset) > LEADER_PT)


def around(xy: tuple[float, float], gap: float = 8.0) -> list[Placement]:
    """Placements of a point's label: beside it (right, left), above and below; then further out in eight
    directions, with a leader line (:data:`LEADER_PT`)."""
    out: list[Placement] = []
    for d in (gap, 2 * gap):
        out += [(xy, (d, d / 2), "left", "bottom"), (xy, (d, -d / 2), "left", "top"),
                (xy, (-d, d / 2), "right", "bottom"), (xy, (-d, -d / 2), "right", "top"),
                (xy, (0, d), "center", "bottom"), (xy, (0, -d), "center", "top"),
                (xy, (1.5 * d, 0), "left", "center_baseline"), (xy, (-1.5 * d, 0), "right", "center_baseline")]
    for d in (30.0, 50.0, 75.0):
        for k in range(8):
            c, s = math.cos(k * math.pi / 4), math.sin(k * math.pi / 4)
            ha = "left" if c > 0.3 else "right" if c < -0.3 else "center"
            va = "bottom" if s > 0.3 else "top" if s < -0.3 else "center_baseline"
            out.append((xy, (d * c, d * s), ha, va))
    return out


def wrap_names(names: Sequence[str], width: int = 32) -> str:
    """Names joined by commas, broken into lines of about ``width`` characters."""
    lines: list[str] = []
    for n in names:
        if lines and len(lines[-1]) + 2 + len(n) <= width:
            lines[-1] += ", " + n
        else:
            lines.append(n)
    return ",\n".join(lines)


def along_line(x: float) -> list[Placement]:
    """Placements of a vertical line's name (its x in data coordinates; the text rotated): at the top, left or
    right of the line, then at the bottom."""
    return [((x, 1.0), (-2, -3), "right", "top"), ((x, 1.0), (2, -3), "left", "top"),
            ((x, 0.0), (-2, 3), "right", "bottom"), ((x, 0.0), (2, 3), "left", "bottom"),
            ((x, 0.5), (-2, 0), "right", "center"), ((x, 0.5), (2, 0), "left", "center")]


# --- downloads of the rows behind each figure --------------------------------------------------------------------

DATA_DIR = "figure-data"
"""The folder beside ``index.html`` that holds one CSV per figure: the rows the figure draws."""


class Downloads:
    """The CSV files behind the report's figures (file name -> text), written into :data:`DATA_DIR`."""

    def __init__(self) -> None:
        self.files: dict[str, str] = {}

    def add(self, stem: str, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
        """Keep a CSV of ``rows`` under a file name made of ``stem`` (only letters, digits, ``_.-``; unique);
        returns its relative, percent-encoded link. Text cells pass :func:`inert` (no formula in a spreadsheet)."""
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("._") or "figure"
        name, k = f"{base}.csv", 2
        while name in self.files:
            name, k = f"{base}-{k}.csv", k + 1
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow([inert(str(h)) for h in header])
        w.writerows([inert(x) if isinstance(x, str) else "" if x is None else x for x in r] for r in rows)
        self.files[name] = buf.getvalue()
        return urllib.parse.quote(f"{DATA_DIR}/{name}")


def _download(href: str | None, what: str = "the runs behind this figure") -> str:
    return "" if href is None else f'<p class="download"><a href="{href}" download>{esc(what)} (CSV)</a></p>'


REFERENCES: dict[str, dict[str, Any]] = {"wired": {"color": "k", "ls": ":", "lw": 1.0},
                                         "wireless": {"color": "#8c8c8c", "ls": "-", "lw": 1.0}}
"""The two references drawn in every panel of the small multiples: Wired (no loss) and Wireless (every slot sent)."""
FAMILY_LABELS = {"ppdqn": "FS&PPDQN", **{k: f.label for k, f in FAMILIES.items()}, "fs": "FS (feature selection alone)"}
"""Panel titles of the small multiples, in panel order: the learned policy, each baseline family, FS."""
SEED_MARKERS = ("^", "s", "D", "v", "P", "X", "<", ">")
"""Marker of training seed j's runs in the headline figure (a non-learning policy's runs: circles)."""
ROLL_S = 0.1
"""Window of the rolling means in the time plots (s)."""


def family_of(v: str) -> str | None:
    """The panel of a variant in the small multiples: ``ppdqn``, a baseline family, ``fs``, the variant itself for
    an unknown one, or None for the references (Wired, Wireless)."""
    if v in REFERENCES:
        return None
    if v == "fs":
        return "fs"
    for key in ("ppdqn", *FAMILIES):
        if v.startswith(f"fs_{key}_"):
            return key
    return v


def family_panels(names: Sequence[str]) -> dict[str, list[str]]:
    """Family -> its variants (in ``names`` order), families in :data:`FAMILY_LABELS` order, unknown ones last."""
    fams: dict[str, list[str]] = {}
    for v in names:
        f = family_of(v)
        if f is not None:
            fams.setdefault(f, []).append(v)
    order = list(FAMILY_LABELS)
    return dict(sorted(fams.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))


def _suffix(v: str) -> str:
    """What tells a family's variants apart: the constraint suffix (``sc``, ``rc``, ...), or the variant itself."""
    f = family_of(v)
    return v[len(f"fs_{f}_"):] if f is not None and v.startswith(f"fs_{f}_") else v


HUES = (("#1f77b4", "#aec7e8"), ("#ff7f0e", "#ffbb78"), ("#2ca02c", "#98df8a"), ("#d62728", "#ff9896"),
        ("#9467bd", "#c5b0d5"), ("#8c564b", "#c49c94"), ("#e377c2", "#f7b6d2"), ("#bcbd22", "#dbdb8d"),
        ("#17becf", "#9edae5"))
"""matplotlib's tab20 without its greys (Wireless's): a hue per policy family, dark and light shades."""


def policy_colours(names: Sequence[str]) -> dict[str, str]:
    """A colour per variant, the same in every figure: Wired and Wireless their reference colours; a policy its
    family's hue (:data:`FAMILY_LABELS` order), dark under the first constraint suffix present, light under the
    next (SC dark, RC light)."""
    order = list(FAMILY_LABELS)
    sufs = list(dict.fromkeys(_suffix(v) for v in names if family_of(v) not in (None, "fs")))
    unknown: list[str] = []
    out = {}
    for v in names:
        f = family_of(v)
        if f is None:
            out[v] = REFERENCES[v]["color"]
            continue
        if f not in order and f not in unknown:
            unknown.append(f)
        hue = order.index(f) if f in order else len(order) + unknown.index(f)
        shade = sufs.index(_suffix(v)) % 2 if _suffix(v) in sufs else 0
        out[v] = HUES[hue % len(HUES)][shade]
    return out


def _rolling(x: np.ndarray, w: int) -> np.ndarray:
    """Centred rolling mean over ``w`` slots (shorter windows at the ends)."""
    k = np.ones(w)
    return np.convolve(x, k, "same") / np.convolve(np.ones(len(x)), k, "same")


def _window(t: np.ndarray) -> int:
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    return int(max(1, min(max(1, len(t) // 5), round(ROLL_S / dt))))


def allowance_pp(c: Constraint, which: str, wl_error: float | None) -> float | None:
    """A constraint's allowed angle (``which="angle"``) or velocity increase in percentage points of the normalised
    error, the unit of the stores, tables and figures: its own for an absolute one; for a relative one its percent
    of ``wl_error`` (the Wireless twin's mean error; None without it)."""
    a = c.angle_pct if which == "angle" else c.velocity_pct
    if not c.relative:
        return a
    return a * wl_error if wl_error else None


INCREASES = ("angle_error_increase_pct", "velocity_error_increase_pct")
"""The stores' error increases (percentage points, despite the ``_pct`` of their names)."""
UNIT = "pp"
"""The unit of every error increase in the report: percentage points of the normalised error (the stores' own)."""
INC_AXIS = "error increase over Wireless (percentage points)"
"""The axis label of an error increase, after ``angle`` or ``velocity``."""


def _grid(fig: Any, n: int, ratios: Sequence[float], share_y: Sequence[bool]) -> tuple[list[list[Any]], int]:
    """``n`` panels on a grid of at most 3 columns, each panel ``len(ratios)`` axes high (x shared by all; row j's
    y by all panels where ``share_y[j]``)."""
    rows_per = len(ratios)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    gs = fig.add_gridspec(rows * rows_per, cols, height_ratios=list(ratios) * rows)
    panels: list[list[Any]] = []
    first: list[Any] = [None] * rows_per
    for i in range(n):
        r, c = divmod(i, cols)
        axs = []
        for j in range(rows_per):
            ax = fig.add_subplot(gs[r * rows_per + j, c], sharex=first[0], sharey=first[j] if share_y[j] else None)
            first[j] = first[j] or ax
            axs.append(ax)
        panels.append(axs)
    return panels, cols


def _shared_legend(fig: Any, names: Sequence[str], colours: Mapping[str, str], extra: Sequence[Any]) -> None:
    """One legend for all panels, below them (outside the data): the references, every variant, ``extra``."""
    plt = _plt()
    handles = [plt.Line2D([], [], label=label(v), **REFERENCES[v]) for v in REFERENCES if v in names]
    handles += [plt.Line2D([], [], color=colours[v], lw=1.5, label=label(v)) for v in names if v not in REFERENCES]
    handles += extra
    fig.legend(handles=handles, loc="outside lower center", ncol=min(5, len(handles)), fontsize=8, frameon=False)


def load_panels_fig(trace: Mapping[str, np.ndarray]) -> Any:
    """Instantaneous load against time, one panel per policy family, Wired and Wireless as references in each:
    a dot per packet sent (its bytes) and the rolling mean over :data:`ROLL_S` (bytes per slot, zeros counted)."""
    plt = _plt()
    t = trace["t_s"]
    names = [str(v) for v in trace["variants"]]
    fams = family_panels(names)
    colours = policy_colours(names)
    w = _window(t)
    fig = plt.figure(figsize=(11, 2.3 * math.ceil(len(fams) / 3) + 0.9), layout="constrained")
    panels, cols = _grid(fig, len(fams), (1.0,), (True,))
    ymax = max(48, int(trace["bytes"].max()) + 4)
    for i, ((fam, vs), (ax,)) in enumerate(zip(fams.items(), panels, strict=True)):
        for ref, st in REFERENCES.items():
            if ref in names:
                ax.plot(t, _rolling(trace["bytes"][names.index(ref)].astype(float), w), **st)
        notes = []
        for v in vs:
            b = trace["bytes"][names.index(v)]
            sent = b > 0
            col = colours[v]
            ax.plot(t[sent], b[sent], ".", ms=1.5, alpha=0.5, color=col)
            ax.plot(t, _rolling(b.astype(float), w), color=col, lw=1.5)
            notes.append(f"{SUFFIXES.get(_suffix(v), _suffix(v)) if fam != 'fs' else 'FS'}: {int(sent.sum())} "
                         f"packets, {int(b.sum())} B")
        ax.set_title(FAMILY_LABELS.get(fam, label(fam)) + "\n" + "; ".join(notes), fontsize=8, loc="left")
        ax.set_ylim(0, ymax)
        if i % cols == 0:
            ax.set_ylabel("B per slot", fontsize=8)
        if i >= len(fams) - cols:
            ax.set_xlabel("time (s)", fontsize=8)
        ax.tick_params(labelsize=7)
    _shared_legend(fig, names, colours, [plt.Line2D([], [], color="k", marker=".", ls="", label="a packet's bytes"),
                                  plt.Line2D([], [], color="k", lw=1.5, label=f"rolling mean over {ROLL_S:g} s")])
    return fig


def error_panels_fig(trace: Mapping[str, np.ndarray], key: str,
                     variants: Mapping[str, VariantSummary] | None = None) -> Any:
    """A normalised error (``key``: ``e_q`` or ``e_dq``) against time, one panel per policy family, Wired and
    Wireless as references in each: above, the error per slot (log scale); below, on a linear scale, the rolling
    mean of the increase over Wireless's error in the same slot in percentage points of the normalised error (the
    unit of the stores and tables), with each variant's constraint dashed in its colour (a relative one converted
    with Wireless's mean error over the run)."""
    plt = _plt()
    t = trace["t_s"]
    names = [str(v) for v in trace["variants"]]
    fams = family_panels(names)
    colours = policy_colours(names)
    w = _window(t)
    has_wl = "wireless" in names
    e_wl = trace[key][names.index("wireless")] if has_wl else None
    wl_mean = float(e_wl.mean()) if e_wl is not None else None
    rows_per = 2 if has_wl else 1
    fig = plt.figure(figsize=(11, (3.4 if has_wl else 2.2) * math.ceil(len(fams) / 3) + 0.9), layout="constrained")
    panels, cols = _grid(fig, len(fams), (2.0, 1.3)[:rows_per], (True, False))
    which = "angle" if key == "e_q" else "velocity"
    for i, ((fam, vs), axs) in enumerate(zip(fams.items(), panels, strict=True)):
        top = axs[0]
        for ref, st in REFERENCES.items():
            if ref in names:
                top.plot(t, np.maximum(trace[key][names.index(ref)], 1e-16), **{**st, "lw": 0.8})
        for v in vs:
            top.plot(t, np.maximum(trace[key][names.index(v)], 1e-16), color=colours[v], lw=0.8)
        top.set_yscale("log")
        top.set_title(FAMILY_LABELS.get(fam, label(fam)), fontsize=9, loc="left")
        top.tick_params(labelsize=7, labelbottom=not has_wl and i >= len(fams) - cols)
        if i % cols == 0:
            top.set_ylabel("error (log)", fontsize=8)
        if e_wl is not None and wl_mean:
            low = axs[1]
            low.axhline(0.0, **REFERENCES["wireless"])
            for v in ([r for r in ("wired",) if r in names] + vs):
                inc = 100.0 * _rolling(trace[key][names.index(v)] - e_wl, w)
                st = REFERENCES[v] if v in REFERENCES else {"color": colours[v], "lw": 1.2}
                low.plot(t, inc, **st)
                s = (variants or {}).get(v)
                c = s.constraint if s is not None else None
                x = allowance_pp(c, which, wl_mean) if c is not None else None
                if x is not None:
                    low.axhline(x, color=st["color"], ls="--", lw=0.9)
            low.tick_params(labelsize=7)
            if i % cols == 0:
                low.set_ylabel(f"increase\n({UNIT})", fontsize=8)
        if i >= len(fams) - cols:
            axs[-1].set_xlabel("time (s)", fontsize=8)
    extra = [plt.Line2D([], [], color="k", ls="--", lw=0.9, label="its constraint (bounds the run's average)")]
    _shared_legend(fig, names, colours, extra if has_wl else [])
    return fig


def trace_rows(trace: Mapping[str, np.ndarray]) -> tuple[list[str], list[list[Any]]]:
    """The per-slot run behind the time plots, one row per slot: the time, each variant's bytes and both
    normalised errors, and the phases (FS's and the log's) where the trace has them."""
    names = [str(v) for v in trace["variants"]]
    header = ["t_s"] + [f"{v}:{k}" for v in names for k in ("bytes", "e_q", "e_dq")]
    cols: list[Sequence[Any]] = [trace["t_s"].tolist()]
    for i in range(len(names)):
        cols += [trace["bytes"][i].tolist(), trace["e_q"][i].tolist(), trace["e_dq"][i].tolist()]
    if "fs" in names and "fs_phase" in trace:
        header.append("fs_phase")
        cols.append([FS_PHASES[int(k)] for k in trace["fs_phase"][names.index("fs")]])
    if "log_phase" in trace:
        header.append("log_phase")
        cols.append([str(x) for x in trace["log_phase"]])
    return header, [list(r) for r in zip(*cols, strict=True)]


def trace_figures(task: str, trace: Mapping[str, np.ndarray],
                  variants: Mapping[str, VariantSummary] | None = None,
                  downloads: Downloads | None = None) -> list[str]:
    """Load against time and both errors against time (small multiples: one panel per policy family), and the
    phase timelines; each with a download of the per-slot run they draw (one file for all four)."""
    plt = _plt()
    t = trace["t_s"]
    names = [str(v) for v in trace["variants"]]
    panels = " | ".join(FAMILY_LABELS.get(f, label(f)) for f in family_panels(names))
    href = downloads.add(f"trace-{task}", *trace_rows(trace)) if downloads is not None else None
    per_slot = "the per-slot run behind this figure"
    out = [_figure(_png(load_panels_fig(trace)), f"instantaneous load, {task}",
                   f"Instantaneous communication load per slot, one panel per policy family (Wired and Wireless, "
                   f"every slot's full message, in each): a dot per packet sent, the line its rolling mean over "
                   f"{ROLL_S:g} s (slots sending nothing count as 0 B).", f"load-{task}", panels, href,
                   per_slot)]
    for key, what in (("e_q", "angle"), ("e_dq", "velocity")):
        out.append(_figure(
            _png(error_panels_fig(trace, key, variants)), f"{what} error, {task}",
            f"Normalised joint {what} error against time, one panel per policy family with Wired and Wireless as "
            f"references: above, per slot on a log scale; below, on a linear scale, the increase over the "
            f"Wireless twin's error in the same slot (rolling mean over {ROLL_S:g} s) in percentage points, with "
            "each policy's constraint dashed (relative constraints converted with the Wireless twin's mean error over "
            "this run).", f"{what}-error-{task}", panels, href, per_slot))
    if "fs" in names and "fs_phase" in trace:
        rows = [("FS", [FS_PHASES[i] for i in trace["fs_phase"][names.index("fs")]])]
        if "log_phase" in trace:
            rows.append(("log (ground truth)", [str(x) for x in trace["log_phase"]]))
        cats = sorted({p for _, seq in rows for p in seq})
        fig, ax = plt.subplots(figsize=(11, 0.7 * len(rows) + 1.2))
        for y, (_, seq) in enumerate(rows):
            idx = np.array([cats.index(p) for p in seq])
            starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
            ends = np.r_[starts[1:], len(idx)]
            for s0, s1 in zip(starts, ends, strict=True):
                ax.broken_barh([(t[s0], t[min(s1, len(t) - 1)] - t[s0] + 1e-3)], (y - 0.4, 0.8),
                               color=COLOURS[idx[s0] % len(COLOURS)])
        ax.set_yticks(range(len(rows)), [r[0] for r in rows])
        ax.set_xlabel("time (s)")
        handles = [plt.Rectangle((0, 0), 1, 1, color=COLOURS[i % len(COLOURS)]) for i in range(len(cats))]
        ax.legend(handles, cats, fontsize=7, ncol=min(6, len(cats)), loc="upper center", bbox_to_anchor=(0.5, -0.45))
        fig.tight_layout()
        out.append(_figure(_png(fig), f"phase timeline, {task}",
                           "Task phase in every slot: FS's segmentation (Alg. 1-3) and the log's own labels.",
                           data=href, data_what=per_slot))
    return out


TRAINING_COLUMNS = ("episode", "lambda1", "lambda2", "cumulative_load_bytes", "angle_increase_pct",
                    "velocity_increase_pct")
"""The columns of a training figure's download (the increases in percentage points)."""


def training_figure(task: str, variant: str, tr: TrainingRecord, constraint_pct: tuple[float, float] | None,
                    downloads: Downloads | None = None) -> str:
    """Multipliers, load and both error increases (percentage points) per training episode, with a download of
    the curves."""
    plt = _plt()
    curves = tr.curves
    ep = [c["episode"] + 1 for c in curves]
    fig, axes = plt.subplots(1, 4, figsize=(12, 2.8))
    axes[0].plot(ep, [c["lambda1"] for c in curves], label="λ1 (angle)")
    axes[0].plot(ep, [c["lambda2"] for c in curves], label="λ2 (velocity)")
    axes[0].set_title("multipliers", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[1].plot(ep, [c["cumulative_load_bytes"] for c in curves], color=COLOURS[2])
    axes[1].set_title("cumulative load (B)", fontsize=9)
    for ax, key, name, ci in ((axes[2], "angle_increase_pct", f"angle error increase ({UNIT})", 0),
                              (axes[3], "velocity_increase_pct", f"velocity error increase ({UNIT})", 1)):
        ax.plot(ep, [c[key] for c in curves], color=COLOURS[3])
        if constraint_pct:
            ax.axhline(constraint_pct[ci], color="k", ls="--", lw=1, label="constraint")
            ax.legend(fontsize=7)
        ax.set_yscale("symlog", linthresh=1e-4)
        ax.set_title(name, fontsize=9)
    for ax in axes:
        ax.set_xlabel("episode", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    name = label(variant.partition("#s")[0]) + (f" (training seed {tr.train_seed})" if tr.variant else "")
    href = None if downloads is None else downloads.add(
        f"training-{task}-{variant}", ("task", "variant", "train_seed", *TRAINING_COLUMNS),
        [[task, variant, tr.train_seed, *(c.get(k) for k in TRAINING_COLUMNS)] for c in curves])
    return _figure(_png(fig), f"training curves, {task}, {variant}",
                   f"Training of {name} on {task}: multipliers, load and average error increase over the Wireless "
                   f"twin ({UNIT}) per episode (dashed: the constraint).", data=href)


def _linthresh(allowances: Iterable[float], xs: Iterable[float]) -> float:
    """The linear range of the symmetric log x axis: a tenth of the smallest allowance drawn, or without one a
    tenth of the median nonzero |increase| (1e-4 pp without either)."""
    a = [x for x in allowances if x > 0]
    if a:
        return 0.1 * min(a)
    nz = [abs(x) for x in xs if x and math.isfinite(x)]
    return 0.1 * float(np.median(nz)) if nz else 1e-4


ALLOWED = "#55a868"
"""Colour of a constraint's allowed region (shaded) in the headline figure."""


def _met(r: RunRecord, c: Constraint | None) -> bool | None:
    """Whether a run meets ``c`` (None without a constraint, or without the errors a relative one needs)."""
    if c is None:
        return None
    try:
        return bool(constraint_met(r, c))
    except KeyError:
        return None


def headline_fig(variants: Mapping[str, VariantSummary]) -> Any | None:
    """Load reduction against angle (left) and velocity (right) error increase in percentage points, one point per
    held-out run of every variant (colour: the policy; marker: its training seed; filled: the run meets its
    policy's constraint, open: it breaks it, a small dot: no constraint of its own), a ring at each policy's mean,
    each constraint's allowed region shaded and its bound dashed. Labels are placed by :func:`tidy_labels`, so no
    two overlap. None when no variant has per-run records."""
    plt = _plt()
    keyed = {v: [r for r in s.per_seed or () if all(k in r for k in (*INCREASES, "load_reduction_pct"))]
             for v, s in variants.items()}
    keyed = {v: recs for v, recs in keyed.items() if recs}
    if not keyed:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), layout="constrained")
    colour = policy_colours(list(keyed))
    seeds = sorted({r.train_seed for recs in keyed.values() for r in recs if r.train_seed is not None})
    marker = {sd: SEED_MARKERS[j % len(SEED_MARKERS)] for j, sd in enumerate(seeds)}
    wl = variants.get("wireless")
    wls = {"angle": wl.mean.get("mean_angle_error") if wl else None,
           "velocity": wl.mean.get("mean_velocity_error") if wl else None}
    cons = {s.constraint.name: s.constraint for v, s in variants.items() if v in keyed and s.constraint is not None}
    movable: list[tuple[Any, Sequence[Placement]]] = []
    mean_labels: list[tuple[Any, float, float, str]] = []
    for ax, key, which in ((axes[0], INCREASES[0], "angle"), (axes[1], INCREASES[1], "velocity")):
        bounds = [(x, name) for name, c in cons.items() if (x := allowance_pp(c, which, wls[which])) is not None]
        for v, recs in keyed.items():
            _headline_run_points(ax, key, recs, variants[v].constraint, colour[v], marker)
            s = variants[v]
            if key in s.mean and "load_reduction_pct" in s.mean:
                x, y = s.mean[key], s.mean["load_reduction_pct"]
                ax.scatter([x], [y], s=170, facecolors="none", edgecolors=colour[v], linewidths=1.8, zorder=4)
                mean_labels.append((ax, x, y, label(v)))
        movable += _finish_headline_panel(ax, key, which, bounds, keyed)
    handles = _headline_handles(plt, keyed, colour, seeds, marker)
    fig.set_figheight(max(4.2, 0.19 * len(handles) + 0.4))  # room for a one-column legend beside the panels
    fig.legend(handles=handles, loc="outside right upper", fontsize=8, frameon=False)
    fig.canvas.draw()  # the layout, so that means on the same spot (in pixels) can share one label
    for ax in axes:
        movable += _headline_mean_labels(ax, mean_labels)
    tidy_labels(fig, movable)
    return fig


def _headline_run_points(ax: Any, key: str, recs: Sequence[RunRecord], c: Constraint | None, colour: str,
                         marker: Mapping[Any, str]) -> list[Any]:
    """The scatters of one variant's runs on ``ax``, seed by seed: dots without a verdict, filled met, open broken."""
    drawn: list[Any] = []
    for sd in dict.fromkeys(r.train_seed for r in recs):
        mine = [r for r in recs if r.train_seed == sd]
        style = {"marker": "o" if sd is None else marker[sd], "zorder": 3}
        dots = [r for r in mine if _met(r, c) is None]
        if dots:
            drawn.append(ax.scatter([r[key] for r in dots], [r["load_reduction_pct"] for r in dots], s=9,
                                    color=colour, alpha=0.8, linewidths=0, **style))
        for met in (True, False):
            part = [r for r in mine if _met(r, c) is met]
            if not part:
                continue
            face = colour if met else "white"
            drawn.append(ax.scatter([r[key] for r in part], [r["load_reduction_pct"] for r in part],
                                    s=24 if met else 26, facecolors=face, edgecolors=colour,
                                    linewidths=0 if met else 1.1, alpha=0.85 if met else 1.0,
                                    gid="met" if met else "broken", **style))
    return drawn


def _finish_headline_panel(ax: Any, key: str, which: str, bounds: Sequence[tuple[float, str]],
                           keyed: Mapping[str, Sequence[RunRecord]]) -> list[tuple[Any, Sequence[Placement]]]:
    """The movable labels of the constraint bounds drawn on a panel, after its axes, scale and titles are set."""
    movable: list[tuple[Any, Sequence[Placement]]] = []
    for x, _ in bounds:
        ax.plot([x], [0.0], alpha=0)  # inside the autoscaled limits
    xs = [r[key] for recs in keyed.values() for r in recs]
    ax.set_xscale("symlog", linthresh=_linthresh([x for x, _ in bounds], xs))
    ax.set_xlabel(f"{which} {INC_AXIS}", fontsize=9)
    ax.set_ylabel("load reduction (% of Wired's load)", fontsize=9)
    ax.set_title(f"{which}: up and to the left is better", fontsize=9, loc="left")
    ax.autoscale_view()
    lo, hi = ax.get_xlim()
    for x, name in sorted(bounds, reverse=True):
        ax.axvspan(lo, x, color=ALLOWED, alpha=0.12, lw=0, zorder=1)
        ax.axvline(x, color="#2d6a3e", ls="--", lw=1.0, zorder=2)
        places = along_line(x)
        ann = ax.annotate(name, places[0][0], xycoords=ax.get_xaxis_transform(), xytext=places[0][1],
                          textcoords="offset points", rotation=90, ha=places[0][2], va=places[0][3], fontsize=7,
                          color="#2d6a3e", gid="label")
        ann.set_in_layout(False)
        movable.append((ann, places))
    ax.set_xlim(lo, hi)
    ax.grid(alpha=0.3, lw=0.5)
    ax.tick_params(labelsize=8)
    return movable


def _headline_handles(plt: Any, keyed: Mapping[str, Sequence[RunRecord]], colour: Mapping[str, str],
                      seeds: Sequence[Any], marker: Mapping[Any, str]) -> list[Any]:
    """The headline figure's legend entries: the policies, the training seeds, then what the marks mean."""
    handles = [plt.Line2D([], [], ls="", marker="o", color=colour[v], label=label(v)) for v in keyed]
    handles += [plt.Line2D([], [], ls="", marker=marker[sd], color="#555", label=f"training seed {sd}")
                for sd in seeds]
    if seeds:
        handles.append(plt.Line2D([], [], ls="", marker="o", color="#555", label="a run of a non-learning policy"))
    handles += [plt.Line2D([], [], ls="", marker="o", color="#555",
                           label="filled (any shape): the run meets its constraint"),
                plt.Line2D([], [], ls="", marker="o", mfc="white", mec="#555", mew=1.1,
                           label="open (any shape): the run breaks it"),
                plt.Line2D([], [], ls="", marker="o", ms=3.5, color="#555",
                           label="dot: no constraint of its own"),
                plt.Line2D([], [], ls="", marker="o", ms=11, mfc="none", mec="#555", mew=1.8,
                           label="mean of its runs"),
                plt.Rectangle((0, 0), 1, 1, color=ALLOWED, alpha=0.25, label="allowed by a constraint"),
                plt.Line2D([], [], color="#2d6a3e", ls="--", lw=1.0, label="its bound")]
    return handles


def _headline_mean_labels(ax: Any, mean_labels: Sequence[tuple[Any, float, float, str]]
                          ) -> list[tuple[Any, Sequence[Placement]]]:
    """The movable labels of a panel's means (on a drawn figure), one per group of means within 12 pixels."""
    groups: list[tuple[np.ndarray, float, float, list[str]]] = []
    for a, x, y, name in mean_labels:
        if a is not ax:
            continue
        px = ax.transData.transform((x, y))
        for gpx, _, _, names in groups:
            if abs(px[0] - gpx[0]) < 12 and abs(px[1] - gpx[1]) < 12:
                names.append(name)
                break
        else:
            groups.append((px, x, y, [name]))
    movable: list[tuple[Any, Sequence[Placement]]] = []
    for _, x, y, names in groups:
        places = around((x, y), 9.0)
        ann = ax.annotate(wrap_names(names), places[0][0], xytext=places[0][1], textcoords="offset points",
                          ha=places[0][2], va=places[0][3], fontsize=7, color="#333", zorder=5, gid="label",
                          arrowprops=dict(LEADER))
        _place(ann, places[0])
        ann.set_in_layout(False)
        movable.append((ann, places))
    return movable


def hidden_labels(fig: Any) -> list[str]:
    """The labels :func:`tidy_labels` hid in ``fig`` for want of a free place."""
    from matplotlib.text import Text  # noqa: PLC0415 - heavy (matplotlib); only the figures need it

    return [t.get_text().replace("\n", " ") for t in fig.findobj(Text)
            if t.get_gid() == "label" and not t.get_visible()]


def headline_rows(task: str, variants: Mapping[str, VariantSummary]) -> tuple[list[str], list[list[Any]]]:
    """The runs the headline figure draws: one row per held-out run of every variant, with its verdict."""
    header = ["task", "variant", "label", "constraint", "train_seed", "episode", "channel_seed",
              "load_reduction_pct", *INCREASES, "met"]
    rows = []
    for v, s in variants.items():
        c = s.constraint
        for r in s.per_seed or ():
            if not all(k in r for k in (*INCREASES, "load_reduction_pct")):
                continue
            rows.append([task, v, label(v), c.name if c else None, r.train_seed, r.episode, r.seed,
                         r["load_reduction_pct"], r[INCREASES[0]], r[INCREASES[1]],
                         _met(r, c)])
    return header, rows


def headline_figure(task: str, variants: Mapping[str, VariantSummary], downloads: Downloads | None = None) -> str:
    """The headline of a task section: :func:`headline_fig` as a figure (or a note that there are no runs), with
    a download of its runs."""
    fig = headline_fig(variants)
    if fig is None:
        return '<p class="missing">No per-run records in this results store: the load-error figure is missing.</p>'
    hidden = hidden_labels(fig)
    href = downloads.add(f"headline-{task}", *headline_rows(task, variants)) if downloads is not None else None
    return _figure(_png(fig), f"load against error, {task}",
                   "Who wins where: load reduction against error increase over the Wireless twin on the same run "
                   "(percentage points of the normalised error, symmetric log scale), one point per held-out run "
                   "of every policy (colour: the policy; marker: its training seed; filled: the run meets its "
                   "policy's constraint, open: it breaks it, on either error; a small dot: Wired, Wireless and FS, "
                   "which have none; ring: the mean of its runs); shaded: what each constraint allows, its bound "
                   "dashed (a relative constraint converted with the Wireless twin's mean error, while each run is "
                   "judged with its own)."
                   + (f" Labels left off for want of room (the legend names the colours): {'; '.join(hidden)}."
                      if hidden else ""), f"headline-{task}", data=href)


def pareto_figure(task: str, pareto: ParetoStudy, variants: Mapping[str, VariantSummary],
                  downloads: Downloads | None = None) -> str:
    """Load reduction against error increase (percentage points) along each baseline's parameter grid, PPDQN's
    points beside, with a download of the points drawn."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    movable: list[tuple[Any, Sequence[Placement]]] = []
    rows: list[list[Any]] = []

    def curve(ax: Any, key: str, pts: Sequence[VariantSummary], **style: Any) -> None:
        ax.errorbar([p.mean[key] for p in pts], [p.mean["load_reduction_pct"] for p in pts],
                    xerr=[p.ci95.get(key) or 0 for p in pts],
                    yerr=[p.ci95.get("load_reduction_pct") or 0 for p in pts], capsize=2, **style)

    def point(ax: Any, text: str, s: VariantSummary, key: str) -> None:
        places = around((s.mean[key], s.mean["load_reduction_pct"]), 5.0)
        ann = ax.annotate(text, places[0][0], xytext=places[0][1], textcoords="offset points", fontsize=7,
                          ha=places[0][2], va=places[0][3], gid="label", arrowprops=dict(LEADER))
        _place(ann, places[0])
        movable.append((ann, places))

    def row(what: str, value: Any, s: VariantSummary) -> list[Any]:
        return [task, what, value, *(s.mean.get(k) for k in PARETO_METRICS), *(s.ci95.get(k) for k in PARETO_METRICS)]

    for k, (fam, fam_pts) in enumerate(pareto.families.items()):
        pts = sorted(fam_pts, key=lambda p: p.value)
        rows += [row(fam, p.value, p.summary) for p in pts]
        for ax, key in zip(axes, INCREASES, strict=True):
            curve(ax, key, [p.summary for p in pts], marker="o", ms=3, lw=1, color=COLOURS[(k + 3) % len(COLOURS)],
                  label=FAMILIES[fam].label if fam in FAMILIES else fam)
    cons = {}
    learned = pareto.ppdqn
    if learned:
        rows += [row("ppdqn", p.scale, p.summary) for p in learned]
        # FS&PPDQN trained under each constraint of the study, evaluated like the baselines' grids
        for ax, key in zip(axes, INCREASES, strict=True):
            curve(ax, key, [p.summary for p in learned], marker="*", ms=9, lw=1.2, color="k",
                  label="FS&PPDQN (one policy per constraint)")
            for p in learned:
                point(ax, f"{p.scale:g}x", p.summary, key)
    for v, s in variants.items():
        if v.startswith("fs_ppdqn") and "load_reduction_pct" in s.mean and not learned:
            rows.append(row(v, None, s))
            for ax, key in zip(axes, INCREASES, strict=True):
                ax.plot([s.mean[key]], [s.mean["load_reduction_pct"]], "*", ms=10, color="k")
                point(ax, label(v), s, key)
        if s.constraint is not None:
            cons[s.constraint.name] = s.constraint
    wl = variants.get("wireless")
    wls = (wl.mean.get("mean_angle_error"), wl.mean.get("mean_velocity_error")) if wl is not None else (None, None)
    for ax, which, w in ((axes[0], "angle", wls[0]), (axes[1], "velocity", wls[1])):
        bounds = [x for c in cons.values() if (x := allowance_pp(c, which, w)) is not None]
        for x in bounds:
            ax.axvline(x, color="k", ls="--", lw=0.8)
        ax.set_xscale("symlog", linthresh=_linthresh(bounds, [x for ln in ax.get_lines() for x in ln.get_xdata()]))
        ax.set_xlabel(f"{which} {INC_AXIS}", fontsize=9)
        ax.set_ylabel("load reduction (%)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    tidy_labels(fig, movable)
    header = ["task", "family", "value", *PARETO_METRICS, *(f"{k}_ci95" for k in PARETO_METRICS)]
    href = downloads.add(f"pareto-{task}", header, rows) if downloads is not None else None
    return _figure(_png(fig), f"Pareto curves, {task}",
                   f"Load reduction against error increase over the Wireless twin on the same runs (percentage "
                   f"points), along each baseline's parameter ({pareto.seeds} seeds per test episode, 95 % intervals) "
                   "and of FS&PPDQN trained under each constraint (stars, labelled with the constraint as a multiple "
                   "of the strict one, the mean across its training seeds with the interval across them; without a "
                   "Pareto run of it, its test points); dashed: the constraints, the relative ones converted with "
                   "the Wireless twin's mean error.", data=href)


PARETO_METRICS = ("load_reduction_pct", *INCREASES, "cumulative_load_bytes")
"""The columns of a Pareto figure's download (each with its interval): the increases in percentage points."""


def _load_txt(x: float) -> str:
    return f"−{x:.2f} %" if x > 0 else f"{-x + 0.0:+.2f} %".replace("-", "−")  # + 0.0: no "-0.00"


def _inc_txt(x: float) -> str:
    """An error increase in percentage points, signed: ``+0.00430 pp``."""
    return f"{x + 0.0:+.5f} {UNIT}".replace("-", "−")


def allowance_txt(c: Mapping[str, Any] | Constraint) -> str:
    """What a constraint allows: ``angle +0.002 pp, velocity +0.005 pp`` (absolute: percentage points) or ``angle
    +1 %, velocity +1 % of the Wireless twin's error`` (relative)."""
    a, v, rel = ((c.angle_pct, c.velocity_pct, c.relative) if isinstance(c, Constraint)
                 else (c.get("angle_pct"), c.get("velocity_pct"), bool(c.get("relative"))))
    if rel:
        return f"angle +{a:g} %, velocity +{v:g} % of the Wireless twin's error"
    return f"angle +{a:g} {UNIT}, velocity +{v:g} {UNIT}"


def test_html(task: str, test: TestStudy) -> str:
    """Every variant on the test dataset's episodes: load reduction, error increases, constraint met."""
    rows = []
    for v, s in test.variants.items():
        if "load_reduction_pct" not in s.mean:
            continue
        met = s.constraint_met_fraction
        pe = s.per_episode or {}
        worst = ""
        if pe:
            ep, w = max(pe.items(), key=lambda kv: kv[1]["velocity_error_increase_pct"])
            wm = w.get("constraint_met_fraction")  # a per-episode mapping: only policies have a constraint
            worst = (f"{ep}: {_inc_txt(w['velocity_error_increase_pct'])}"
                     + ("" if wm is None else f", {100 * wm:.0f} % met"))
        rows.append(f'<tr data-variant="{esc(v)}"><td>{esc(label(v))}</td>'
                    f'<td>{_load_txt(s.mean["load_reduction_pct"])}</td>'
                    f"<td>{_inc_txt(s.mean['angle_error_increase_pct'])}</td>"
                    f"<td>{_inc_txt(s.mean['velocity_error_increase_pct'])}</td>"
                    f"<td>{'' if met is None else f'{100 * met:.0f} %'}</td><td>{'' if s.runs is None else s.runs}</td>"
                    f"<td>{esc(worst)}</td></tr>")
    eps = ", ".join(test.episodes)
    return (f'<table class="results" id="test-{esc(task)}"><caption>Every policy, as trained and tuned above, on '
            f"{esc(eps)} of {esc(test.dataset)} x {esc(test.seeds)} channel seeds: episodes no "
            "training, tuning or choice of setting has seen</caption>\n<tr><th>Method</th><th>Load reduction</th>"
            "<th>Angle incr.</th><th>Velocity incr.</th><th>Constraint met</th><th>Runs</th>"
            "<th>Episode with the largest velocity increase</th></tr>\n"
            + "\n".join(rows) + "\n</table>")


def pareto_ppdqn_html(task: str, pareto: ParetoStudy) -> str:
    """FS&PPDQN's points of the Pareto study: one row per constraint it was trained under (with several training
    seeds: the mean across them, each seed's load reduction and the share of seeds meeting it)."""
    if not pareto.ppdqn:
        return ""
    rows = []
    nan = float("nan")
    for p in pareto.ppdqn:
        c, m = p.summary.constraint, p.summary.mean
        frac = p.summary.constraint_met_fraction
        seeds = p.summary.train_seeds or ()
        per_seed = ", ".join(f"{s.mean['load_reduction_pct']:.1f}" for s in seeds)
        meeting = "" if not seeds else f"{sum(s.meets for s in seeds)}/{len(seeds)}"
        rows.append(f"<tr><td>{p.scale:g} x strict ({esc(allowance_txt(c)) if c else 'N/A'})</td>"
                    f"<td>{_load_txt(m['load_reduction_pct'])}</td>"
                    f"<td>{_inc_txt(m['angle_error_increase_pct'])}</td><td>{_inc_txt(m['velocity_error_increase_pct'])}</td>"
                    f"<td>{100 * (nan if frac is None else frac):.0f} %</td><td>{esc(per_seed)}</td>"
                    f"<td>{meeting}</td></tr>")
    return (f'<table class="results" id="pareto-ppdqn-{esc(task)}"><caption>FS&amp;PPDQN trained under each '
            f"constraint of the Pareto study, evaluated on the held-out episodes x {esc(pareto.seeds)} "
            "seeds: load reduction against Wireless, error increases (the mean across the training seeds), "
            "share of all runs within the constraint it was trained for, each training seed's load reduction (%) "
            "and the seeds whose policy meets it on at least 95 % of its runs</caption>\n<tr><th>Constraint "
            f"(allowed increases)</th><th>Load</th><th>Angle ({UNIT})</th><th>Velocity ({UNIT})</th><th>Met</th>"
            "<th>Per seed</th>"
            "<th>Seeds meeting</th></tr>\n" + "\n".join(rows) + "\n</table>")


def study_html(task: str, study: ConditionStudy) -> str:
    """One row per condition, one cell per variant: load reduction, velocity increase, constraint met."""
    conds = study.conditions
    if not conds:
        return ""
    names = list(conds[0].variants)
    head = "".join(f"<th>{esc(label(v))}</th>" for v in names)
    rows = []
    for c in conds:
        cells = []
        for v in names:
            s = c.variants.get(v, VariantSummary())
            if "load_reduction_pct" not in s.mean:
                cells.append("<td>N/A</td>")
                continue
            txt = (f"−{s.mean['load_reduction_pct']:.1f} % / "
                   f"{_inc_txt(s.mean.get('velocity_error_increase_pct', float('nan')))}")
            bad = bool(breaches(s))
            if s.constraint_met_fraction is not None:
                txt += f" ({100 * s.constraint_met_fraction:.0f} % met)"
            cls = ' class="breach"' if bad else ""
            cells.append(f"<td{cls}>{esc(txt)}</td>")
        rows.append(f"<tr><td>{esc(c.condition)}</td>{''.join(cells)}</tr>")
    return (f'<table class="results" id="study-{esc(task)}"><caption>Every policy as trained or tuned for the '
            f"sweep's own channel, replayed under other conditions on {esc(study.episode)} x "
            f"{esc(study.seeds)} seeds: load reduction / velocity error increase (constraint met)</caption>\n"
            f"<tr><th>Condition</th>{head}</tr>\n" + "\n".join(rows) + "\n</table>")


def distance_figure(task: str, study: ConditionStudy, downloads: Downloads | None = None) -> str | None:
    """Load reduction and velocity error increase (percentage points) against distance, with a download."""
    conds = [c for c in study.conditions if c.kind == "distance"]
    if len(conds) < 2:
        return None
    plt = _plt()
    d = [c.replay["channel"]["distance_m"] for c in conds]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
    for k, v in enumerate(conds[0].variants):
        ys = [c.variants[v].mean.get("load_reduction_pct") for c in conds]
        es = [c.variants[v].mean.get("velocity_error_increase_pct") for c in conds]
        axes[0].plot(d, ys, "o-", ms=3, color=COLOURS[k % len(COLOURS)], label=label(v))
        if v != "wired":
            axes[1].plot(d, es, "o-", ms=3, color=COLOURS[k % len(COLOURS)], label=label(v))
    axes[0].set_ylabel("load reduction (%)")
    axes[1].set_ylabel(f"velocity error increase ({UNIT})")
    axes[1].set_yscale("symlog", linthresh=1e-4)
    for ax in axes:
        ax.set_xlabel("distance d (m)")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    href = None if downloads is None else downloads.add(
        f"distance-{task}", ("task", "distance_m", "variant", "label", *PARETO_METRICS),
        [[task, dm, v, label(v), *(s.mean.get(k) for k in PARETO_METRICS)]
         for c, dm in zip(conds, d, strict=True) for v, s in c.variants.items()])
    return _figure(_png(fig), f"distance sweep, {task}",
                   f"Load reduction and velocity error increase over the Wireless twin ({UNIT}) against the "
                   "robot-server distance, every policy as trained or tuned at the sweep's own distance.", data=href)


def _rel(path: str | Path, base: Path) -> str:
    """An href for ``path``: relative to ``base`` and percent-encoded, so that no scheme (``javascript:``) survives
    (a colon is encoded; a relative reference without one cannot start a URL scheme)."""
    try:
        rel = os.path.relpath(Path(path).resolve(), base.resolve())
    except ValueError:
        rel = str(Path(path).resolve())
    return urllib.parse.quote(rel, safe="/")


TRACE_ARRAYS = ("t_s", "variants", "bytes", "e_q", "e_dq")
"""The arrays a trace file must hold (with ``fs_phase`` and ``log_phase`` optional)."""


def trace_path(run_dir: Path, file: str, where: str) -> Path:
    """The trace file a results store names, confined to the run directory.

    Raises:
        GscError: the path leaves the run directory (``..``, an absolute path, a symlink out), or names a
            FIFO, a device or a directory (which would hang or fail the reader).
    """
    root = Path(run_dir).resolve()
    path = (root / file).resolve()
    if root not in path.parents:
        raise GscError(f"{where}: trace.file {file!r} lies outside the run directory {run_dir}; a results store "
                       "names its traces relative to it (stages/trace_TASK.npz)")
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return path  # missing: the report says the plots are missing
    if not stat.S_ISREG(mode):
        raise GscError(f"{where}: trace.file {file!r} is not a regular file")
    return path


def load_trace(path: Path) -> dict[str, np.ndarray]:
    """A trace ``.npz`` with its arrays checked: names, shapes (variants x slots) and numeric types.

    The file is read by the guarded loader (:func:`gsc_replay.loaders.load_npz`): every array's header is checked
    against the bytes its member holds before anything is allocated.

    Raises:
        GscError: not an npz (or a damaged one), an array header that declares more than the file holds, an array
            missing or of the wrong shape, naming the file and array.
    """
    trace = load_npz(path, "trace", error=GscError, where=str(path))
    missing = [k for k in TRACE_ARRAYS if k not in trace]
    if missing:
        raise GscError(f"{path}: the trace has no array {missing[0]!r}")
    t, names = trace["t_s"], trace["variants"]
    if t.ndim != 1 or t.dtype.kind not in "fiu" or names.ndim != 1 or names.dtype.kind != "U":
        raise GscError(f"{path}: array 't_s' must be a vector of numbers and 'variants' a vector of names")
    for k in ("bytes", "e_q", "e_dq", "fs_phase"):
        if k in trace and (trace[k].shape != (len(names), len(t)) or trace[k].dtype.kind not in "fiub"):
            raise GscError(f"{path}: array {k!r} has shape {trace[k].shape} ({trace[k].dtype}); expected "
                           f"{(len(names), len(t))} numbers (variants x slots)")
    if "fs_phase" in trace and trace["fs_phase"].size and not (
            int(trace["fs_phase"].min()) >= 0 and int(trace["fs_phase"].max()) < len(FS_PHASES)):
        raise GscError(f"{path}: array 'fs_phase' holds phase numbers outside 0-{len(FS_PHASES) - 1}")
    if "log_phase" in trace and trace["log_phase"].shape != t.shape:
        raise GscError(f"{path}: array 'log_phase' has shape {trace['log_phase'].shape}; expected {t.shape}")
    return trace


def _summary(res: ResultsStore, run_dir: Path) -> str:
    # the config and provenance are the sweep's own mappings; older stores may lack some of their keys
    cfg, prov = res.config, res.provenance
    items = [
        ("run", str(run_dir)),
        ("tasks", ", ".join(cfg.get("tasks", res.tasks.keys()))),
        ("constraints", "; ".join(f"{c['name']} ({allowance_txt(c)})" for c in cfg.get("constraints", []))),
        ("units", "load reduction: percent of Wired's load; error increases: percentage points (pp) of the "
                  "normalised error over the Wireless twin's on the same run, in every table, figure and download "
                  "(the comparison tables' \"(%)\" columns of error increase, and the *_increase_pct columns of "
                  "the CSV files, hold these points)"),
        ("evaluation channel seeds", _seed_text(cfg.get("eval_seeds", []))),
        ("training channel seeds", f"from {cfg.get('train_channel_seeds_from', '?')} up (disjoint from evaluation)"),
        ("dataset", cfg.get("dataset", "?")),
        ("when", prov.get("when", "?")),
        ("git revision", prov.get("git_revision", "?")),
        ("gsc-replay", prov.get("gsc_replay", "?")),
        ("packages", ", ".join(f"{k} {v}" for k, v in sorted(prov.get("packages", {}).items()))),
        ("policy state", cfg.get("ppdqn", {}).get("state", "?")),
        ("packet accounting", _accounting(cfg.get("replay", {}))),
        ("channel", _channel_text(cfg.get("replay", {}).get("channel", {}))),
        ("twin", _twin_text(cfg.get("replay", {}).get("twin", {}))),
        ("baselines", ", ".join(cfg.get("baselines", [])) or "none"),
        ("episode length", "whole episodes" if cfg.get("max_slots") is None else f"first {cfg['max_slots']} slots"),
        ("test dataset", cfg.get("test_dataset") or "none"),
    ]
    dl = "".join(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in items)
    walls = "".join(f"<tr><td>{esc(k)}</td><td>{v:.1f}</td></tr>" for k, v in res.wall_s.items())
    out = f'<section id="summary"><h2>Summary</h2><dl class="summary">{dl}</dl>'
    out += (f'<details><summary>Wall time per stage ({res.wall_s.get("total (this invocation)", 0):.0f} s '
            f'in this invocation)</summary><table id="walls"><tr><th>Stage</th><th>Wall time (s)</th></tr>{walls}'
            '</table></details>')
    for task, why in res.failed.items():
        out += f'<p class="missing">Task {esc(task)} failed: {esc(why)}</p>'
    return out + "</section>"


def _accounting(rcfg: Mapping[str, Any]) -> str:
    h = rcfg.get("header_bytes", 0)
    if not h:
        return "payload only (the paper's: 44 B full message, FS's feature bytes)"
    return f"payload + {h} B header per packet sent"


def _channel_text(ch: Mapping[str, Any]) -> str:
    model = ch.get("model", "nakagami")
    if model == "gilbert_elliott":
        txt = f"Gilbert-Elliott, mean loss {ch.get('ge_loss')}, mean burst {ch.get('ge_burst')} slots"
    elif model == "jakes":
        txt = (f"Jakes-correlated Rayleigh fading, {ch.get('speed_mps')} m/s at {ch.get('carrier_ghz')} GHz, "
               f"d = {ch.get('distance_m')} m")
    else:
        txt = f"Nakagami-m = {ch.get('nakagami_m')}, d = {ch.get('distance_m')} m (the paper's)"
    if ch.get("ack_loss"):
        txt += f"; {ch['ack_loss']:.0%} of ACKs lost"
    return txt


def _twin_text(tw: Mapping[str, Any]) -> str:
    mm = [f"{k} {tw[k]}" for k in ("mass_error", "viscous_friction", "coulomb_friction") if tw.get(k)]
    win = tw.get("fit_window_s")
    return f"predictor {tw.get('predictor', '?')}, omega_n {tw.get('omega_n', '?')} rad/s" + (
        f", estimate window {1000 * win:g} ms" if win is not None else "") + (
        "; model mismatch: " + ", ".join(mm) if mm else "; no model mismatch")


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return "?"
    if list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}–{seeds[-1]} ({len(seeds)} per held-out episode)"
    return ", ".join(map(str, seeds))


def _task_section(task: str, t: TaskResult | FailedTask, res: ResultsStore, run_dir: Path, out_dir: Path,
                  downloads: Downloads) -> str:
    parts = [f'<section id="task-{esc(task)}"><h2>{esc(task)}</h2>']
    if isinstance(t, FailedTask):
        parts.append(f'<p class="missing">This task did not run: {esc(t.error)}</p></section>')
        return "".join(parts)
    variants = t.variants
    parts.append(f"<p>Trained on {esc(', '.join(t.train_episodes))}; evaluated on "
                 f"{esc(', '.join(t.eval_episodes))}"
                 + (" (disjoint episodes)" if t.disjoint_episodes else
                    " (the validation episodes, which also selected the snapshots and tuned the baselines: not a "
                    "final run on the test split)" if set(t.eval_episodes) <= set(t.validation_episodes or ())
                    else " (the same episodes: only one in the dataset)")
                 + "."
                 " Cells marked ✗ break their constraint on the mean.</p>")
    parts.append("<h3>Who wins where</h3>")
    parts.append(headline_figure(task, variants, downloads))
    parts.append(table_html(task, variants))
    if t.allowances:
        parts.append(f'<p class="allowances">{esc(allowance_text(t))}</p>')
    if any(s.train_seeds or s.paired for s in variants.values()):
        parts.append(render_html(seeds_table(variants), f"seeds-{task}",
                                 "Training seeds and the paired comparison with the best baseline (chosen on its "
                                 "validation runs): mean paired difference on the same test runs ± 95 % interval",
                                 "results seeds"))
    wanted = [c["name"] for c in res.config.get("constraints", [])]
    have = {s.constraint.name for s in variants.values() if s.constraint is not None}
    for name in wanted:
        if name not in have:
            parts.append(f'<p class="missing">No evaluated policy for constraint {esc(name)} in this run.</p>')
    parts.append(paper_table_html(task))
    path = trace_path(run_dir, t.trace.file, f"{run_dir / 'results.json'}: tasks.{task}")
    trace = load_trace(path) if path.exists() else None
    if trace is not None:
        parts.append(f"<h3>Per-slot traces</h3><p>Held-out episode {esc(t.trace.episode)}, channel seed "
                     f"{esc(t.trace.seed)}.</p>")
        parts.extend(trace_figures(task, trace, variants, downloads))
    else:
        parts.append('<p class="missing">No per-slot trace in this results store: the time plots are missing.</p>')
    parts.append("<h3>Training</h3>")
    if not t.training:
        parts.append('<p class="missing">No training curves in this run.</p>')
    for key, info in t.training.items():
        v = info.variant or key
        c = variants[v].constraint if v in variants else None
        sel = info.selection
        where = ("the validation episodes " + ", ".join(info.validation_episodes) if info.validation_episodes
                 else "the training episodes")
        kept = ""
        if sel:
            kept = (f" Kept the network of episode {sel['kept_episode'] + 1} (least load among the last "
                    f"{len(sel['candidates'])} episodes' networks "
                    + ("meeting the constraint on every selection run" if sel["any_feasible"]
                       else "- none met the constraint on every selection run, so the least violating one")
                    + f", replayed on {where} under channel seeds {sel['channel_seeds'][0]}-"
                      f"{sel['channel_seeds'][-1]}).")
        name = label(v) + (f" (training seed {info.train_seed})" if info.variant is not None else "")
        parts.append(f"<p>{esc(name)}: {len(info.curves)} episodes, {info.wall_s:.1f} s, "
                     f"final λ = {esc(', '.join(f'{x:.3g}' for x in info.final_lambdas))}.{esc(kept)}</p>")
        if info.curves:
            parts.append(training_figure(task, key, info, (c.angle_pct, c.velocity_pct) if c and not c.relative
                                         else None, downloads))
    if t.test is not None:
        parts.append("<h3>Test episodes</h3>")
        parts.append(test_html(task, t.test))
    if t.pareto is not None:
        parts.append("<h3>Pareto curves</h3>")
        parts.append(pareto_figure(task, t.pareto, variants, downloads))
        parts.append(pareto_ppdqn_html(task, t.pareto))
    if t.study is not None:
        parts.append("<h3>Other conditions</h3>")
        parts.append(study_html(task, t.study))
        fig = distance_figure(task, t.study, downloads)
        if fig:
            parts.append(fig)
    if t.logs:
        links = "".join(f'<li><a href="{esc(_rel(p, out_dir))}">{esc(Path(p).name)}</a></li>' for p in t.logs)
        parts.append(f"<h3>Logs</h3><ul>{links}</ul>")
    parts.append("</section>")
    return "".join(parts)


def markdown_from_store(res: ResultsStore, run_dir: Path) -> str:
    """The store's tables as Markdown for a README: a line naming the command, revision, machine and time that
    made the store, the headline table, then every task's comparison and training-seed tables."""
    prov = res.provenance
    m = prov.get("machine") or {}
    machine = ", ".join(str(x) for x in (m.get("cpu"), f"{m.get('cores')} cores" if m.get("cores") else None,
                                         f"{m.get('memory_gib')} GiB" if m.get("memory_gib") else None,
                                         m.get("os")) if x) or "not recorded"
    total = res.wall_s.get("total (this invocation)")
    head = (f"<!-- generated by `gsc-replay report {run_dir} --markdown`; do not edit by hand -->\n"
            f"From the results store `{run_dir / 'results.json'}`, made by `{prov.get('command', 'not recorded')}` "
            f"at revision `{prov.get('git_revision', '?')}` on {machine}, {prov.get('when', '?')}"
            + (f" ({total:.0f} s in its last invocation)" if total is not None else "") + ".\n\n")
    md, _ = store_tables(res)
    return head + headline_table(res) + "\n" + md.replace("### ", "#### ")


def markdown_and_csv(res: ResultsStore) -> tuple[str, str]:
    """The store's comparison tables as Markdown and CSV text (the same as the sweep's results.md/.csv)."""
    md, rows = store_tables(res)
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return md, buf.getvalue()


def profile_fig(agg: Mapping[str, Any], cname: str) -> Any:
    """Performance profiles of one constraint's senders: the share of runs (each task weighted equally) whose
    load reduction exceeds each threshold (Agarwal et al. 2021)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    names = list(agg["senders"])
    colours = policy_colours(names)
    for v in names:
        ax.step(agg["taus"], agg["senders"][v]["profile"], where="post", label=label(v), color=colours.get(v),
                lw=1.4)
    ax.set_xlabel("load reduction τ (%)")
    ax.set_ylabel("share of runs with load red. > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{cname}: performance profiles over {agg['tasks']} tasks")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    return fig


def profile_rows(res: ResultsStore, agg: Mapping[str, Any], cname: str) -> tuple[list[str], list[list[Any]]]:
    """The runs behind a performance profile: every run of each of its senders on every task, with its verdict
    under the profile's constraint (a sender without one of its own, FS, judged by it)."""
    header = ["constraint", "task", "sender", "label", "train_seed", "episode", "channel_seed",
              "load_reduction_pct", *INCREASES, "met"]
    rows = []
    for task, t in res.tasks.items():
        if not isinstance(t, TaskResult):
            continue
        c = next((s.constraint for s in t.variants.values() if s.constraint and s.constraint.name == cname), None)
        for v in agg["senders"]:
            for r in (t.variants[v].per_seed or ()) if v in t.variants else ():
                rows.append([cname, task, v, label(v), r.train_seed, r.episode, r.seed, r.metrics.get(
                    "load_reduction_pct"), *(r.metrics.get(k) for k in INCREASES),
                    _met(r, c)])
    return header, rows


def aggregates_html(res: ResultsStore, downloads: Downloads | None = None) -> str:
    """The across-task section: every sender's IQM with its interval, the comparisons with their two-way
    intervals, Holm-adjusted p-values and verdicts, and a performance profile per constraint."""
    if not res.aggregates and not res.comparisons:
        return ""
    parts = ['<section id="aggregates"><h2>Across tasks</h2>']
    if res.comparisons:
        parts.append(render_html(comparisons_table(res), "comparisons-table",
                                 "Learned policy − baseline, load reduction (points): 95 % two-way bootstrap over "
                                 "training seeds x test episodes; p-values Holm-adjusted within each table",
                                 "results comparisons"))
    if res.aggregates:
        parts.append(render_html(aggregate_table(res), "aggregate-table",
                                 "Interquartile mean of load reduction over every (training seed, episode) run of "
                                 "every task, 95 % stratified-bootstrap interval (Agarwal et al. 2021)",
                                 "results aggregates"))
        for cname, agg in res.aggregates.items():
            href = None if downloads is None else downloads.add(f"profile-{cname}", *profile_rows(res, agg, cname))
            parts.append(_figure(_png(profile_fig(agg, cname)), f"performance profiles under {cname}",
                                 f"{cname}: share of runs above each load reduction (each task weighted equally)",
                                 fig_id=f"profile-{cname}", data=href))
    parts.append("</section>")
    return "".join(parts)


# --- the per-episode page ----------------------------------------------------------------------------------------

RUNS_FILES = ("runs.parquet", "runs.csv")
"""The run's per-run table (:mod:`gsc_replay.study.runs_table`), in the order the per-episode page reads them."""
RUNS_NEEDED = ("task", "variant", "episode", "channel_seed", "load_reduction_pct", *INCREASES)
"""The columns of the per-run table the per-episode page needs (``train_seed``, ``constraint`` and ``met`` are
used where present)."""
EPISODE_COLUMNS = ("task", "episode", "variant", "label", "constraint", "runs", "train_seeds", "channel_seeds",
                   "load_reduction_pct", *INCREASES, "met_share")
"""The columns of ``episodes.csv``: one row per task x episode x variant (increases in percentage points)."""


def read_runs(run_dir: Path) -> tuple[Any | None, str]:
    """The run's per-run table (``runs.parquet``, else ``runs.csv``) as a DataFrame and the file's name; or None and
    why not (``absent``, unreadable, or a column missing)."""
    import pandas as pd  # noqa: PLC0415 - heavy (pandas); only the per-episode page needs it

    for name in RUNS_FILES:
        path = Path(run_dir) / name
        if not path.is_file():
            continue
        try:
            df = pd.read_parquet(path) if name.endswith(".parquet") else pd.read_csv(
                path, dtype={"task": str, "variant": str, "episode": str, "constraint": str})
        except Exception as e:  # noqa: BLE001 - a damaged table leaves the page saying so and the report whole
            return None, f"{name} could not be read ({type(e).__name__}: {str(e)[:200]})"
        missing = [c for c in RUNS_NEEDED if c not in df.columns]
        if missing:
            return None, f"{name} has no column {missing[0]!r}"
        return df, name
    return None, "absent"


def _num(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _text(x: Any) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) or str(x) in ("<NA>", "nan") else str(x)


def _truth(x: Any) -> float:
    """A ``met`` cell as 1.0 / 0.0, NaN when empty (parquet booleans, CSV ``True``/``False``)."""
    if isinstance(x, bool | np.bool_):
        return float(x)
    t = _text(x).lower()
    return 1.0 if t == "true" else 0.0 if t == "false" else math.nan


def _mean(xs: Sequence[float]) -> float:
    ok = [x for x in xs if not math.isnan(x)]
    return sum(ok) / len(ok) if ok else math.nan


def episode_rows(df: Any, res: ResultsStore) -> list[dict[str, Any]]:
    """One row per task x episode x variant of a per-run table: its runs, training and channel seeds, the mean
    load reduction and error increases over those runs and the share of them within its constraint (NaN without
    one). Tasks and variants in the store's order, episodes in the table's."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for rec in df.to_dict("records"):
        groups.setdefault((_text(rec["task"]), _text(rec["episode"]), _text(rec["variant"])), []).append(rec)
    tasks = list(res.tasks)
    first_ep: dict[tuple[str, str], int] = {}
    for k, (task, ep, _) in enumerate(groups):
        first_ep.setdefault((task, ep), k)

    def order(key: tuple[str, str, str]) -> tuple[int, int, int]:
        task, ep, v = key
        t = res.tasks.get(task)
        names = list(t.variants) if isinstance(t, TaskResult) else []
        return (tasks.index(task) if task in tasks else len(tasks), first_ep[(task, ep)],
                names.index(v) if v in names else len(names))

    rows = []
    for key in sorted(groups, key=order):
        recs = groups[key]
        seeds = {_text(r.get("train_seed")) for r in recs} - {""}
        rows.append({"task": key[0], "episode": key[1], "variant": key[2], "label": label(key[2]),
                     "constraint": next((c for r in recs if (c := _text(r.get("constraint")))), ""),
                     "runs": len(recs), "train_seeds": len(seeds),
                     "channel_seeds": len({_text(r["channel_seed"]) for r in recs}),
                     **{k: _mean([_num(r[k]) for r in recs]) for k in ("load_reduction_pct", *INCREASES)},
                     "met_share": _mean([_truth(r.get("met")) for r in recs])})
    return rows


def _page(title: str, body: str) -> str:
    return ("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>\n{body}\n</body></html>\n")


def episodes_page(res: ResultsStore, run_dir: Path) -> tuple[str, str | None, str]:
    """``episodes.html``: one row per task x evaluated episode x variant from the run's per-run table, or a page
    that says plainly that the table is absent (or unreadable). Returns the page, the rows as CSV text (None
    without a table) and where the rows came from (the table's file name, or why there are none)."""
    run_dir = Path(run_dir)
    df, source = read_runs(run_dir)
    head = (f"<h1>Per episode: {esc(run_dir.name)}</h1><p><a href=\"index.html\">Back to the report</a>. "
            "Load reduction in percent of Wired's load; error increases in percentage points (pp) of the normalised "
            "error over the Wireless twin's on the same run.</p>")
    if df is None:
        why = ("This run directory has no per-run table (neither runs.parquet nor runs.csv beside results.json), "
               "so there is no per-episode breakdown: a results store written before every sweep wrote that table. "
               "Running the sweep again writes it." if source == "absent" else
               f"The per-run table could not be used: {source}. There is no per-episode breakdown.")
        note = f'<p class="missing" id="no-runs">{esc(why)}</p>'
        return _page(f"gsc-replay per episode: {run_dir.name}", head + note), None, source
    rows = episode_rows(df, res)
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(EPISODE_COLUMNS)
    w.writerows([inert(r[k]) if isinstance(r[k], str) else "" if isinstance(r[k], float) and math.isnan(r[k])
                 else r[k] for k in EPISODE_COLUMNS] for r in rows)  # an empty cell where there is no value
    cells = []
    for r in rows:
        met = "" if math.isnan(r["met_share"]) else f"{100 * r['met_share']:.0f} %"
        cells.append(
            f'<tr data-task="{esc(r["task"])}" data-episode="{esc(r["episode"])}" data-variant="{esc(r["variant"])}">'
            f"<td>{esc(r['task'])}</td><td>{esc(r['episode'])}</td><td>{esc(r['label'])}</td>"
            f"<td>{esc(r['constraint'])}</td><td data-metric=\"runs\">{r['runs']}</td>"
            f"<td data-metric=\"train_seeds\">{r['train_seeds'] or ''}</td>"
            f"<td data-metric=\"channel_seeds\">{r['channel_seeds']}</td>"
            f"<td data-metric=\"load_reduction_pct\">{_fmt(r['load_reduction_pct'], '{:.2f} %')}</td>"
            + "".join(f"<td data-metric=\"{k}\">{'N/A' if math.isnan(r[k]) else _inc_txt(r[k])}</td>"
                      for k in INCREASES)
            + f"<td data-metric=\"met_share\">{met}</td></tr>")
    table = (f'<table class="results" id="episodes"><caption>One row per task x evaluated episode x variant, from '
             f"{esc(source)} ({len(df)} runs): the mean over its runs (its channel seeds, and a learned policy's "
             "training seeds) of the load reduction and both error increases, and the share of those runs within "
             "its constraint</caption>\n<tr><th>Task</th><th>Episode</th><th>Method</th><th>Constraint</th>"
             "<th>Runs</th><th>Training seeds</th><th>Channel seeds</th><th>Load reduction</th>"
             f"<th>Angle incr. ({UNIT})</th><th>Velocity incr. ({UNIT})</th><th>Constraint met</th></tr>\n"
             + "\n".join(cells) + "\n</table>")
    body = head + table + '<p class="download"><a href="episodes.csv" download>these rows (CSV)</a></p>'
    return _page(f"gsc-replay per episode: {run_dir.name}", body), out.getvalue(), source


def render(res: ResultsStore, run_dir: Path, out_dir: Path, downloads: Downloads | None = None,
           runs_source: str | None = None) -> str:
    """The report page; ``downloads`` collects the CSV of every figure's rows, ``runs_source`` says where the
    per-episode page's rows came from (a file name, or why there are none; None: no per-episode page)."""
    tasks = res.tasks
    downloads = downloads if downloads is not None else Downloads()
    nav = " · ".join(f'<a href="#task-{esc(k)}">{esc(k)}</a>' for k in tasks)
    body = [f"<h1>gsc-replay sweep report: {esc(Path(run_dir).name)}</h1>",
            f"<p>Generated from <code>{esc(run_dir / 'results.json')}</code> alone. Tasks: {nav}</p>"]
    if runs_source is not None:
        body.append('<p id="episodes-link">Per episode (every task x evaluated episode x variant): '
                    '<a href="episodes.html">episodes.html</a>'
                    + (f" (from {esc(runs_source)})" if runs_source in RUNS_FILES else
                       " (no per-run table in this run: the page says so)" if runs_source == "absent" else
                       f" ({esc(runs_source)})") + ".</p>")
    body.append(_summary(res, run_dir))
    head = headline_html(res)
    if head:
        body.append(f'<section id="headline"><h2>Headline</h2>{head}</section>')
    body.append(aggregates_html(res, downloads))
    body.append(ablations_html(Path(run_dir)))
    for task, t in tasks.items():
        body.append(_task_section(task, t, res, run_dir, out_dir, downloads))
    runs = [(n, p) for n, p in (("runs.parquet (every run behind the tables and figures, one row each)",
                                 run_dir / "runs.parquet"), ("runs.csv (the same rows)", run_dir / "runs.csv"))
            if p.is_file()]  # a store written before the sweeps wrote the per-run table has none: no dead link
    files = [("results.json", run_dir / "results.json"), ("results.md", run_dir / "results.md"),
             ("results.csv", run_dir / "results.csv"), *runs,
             *[(f"{n} (the ablation table)", run_dir / n) for n in ("ablations.json", "ablations.md")
               if (run_dir / n).is_file()],
             ("tables.md (this report's tables)", out_dir / "tables.md"),
             ("tables.csv", out_dir / "tables.csv")]
    if runs_source is not None:
        files.append(("episodes.html (per task x episode x variant)", out_dir / "episodes.html"))
    links = "".join(f'<li><a href="{esc(_rel(p, out_dir))}">{esc(n)}</a></li>' for n, p in files)
    if downloads.files:
        links += (f"<li>{esc(DATA_DIR)}/: the rows behind each figure, one CSV each (linked under the figure; "
                  "error increases in percentage points)</li>")
    body.append(f'<section id="files"><h2>Files</h2><ul>{links}</ul></section>')
    return _page(f"gsc-replay report: {Path(run_dir).name}", "\n".join(body))


def ablations_html(run_dir: Path) -> str:
    """The ablation section, from the run directory's ablation table (:func:`~gsc_replay.study.ablation.
    load_ablations`; none: nothing)."""
    doc = load_ablations(run_dir)
    if doc is None:
        return ""
    split = doc["base"].get("evaluated_split") or "?"
    caption = (f"The learned sender with one setting changed, paired run by run with this store's ({split} "
               "split): ablated − base, 95 % two-way bootstrap over training seeds x episodes, p-values "
               f"Holm-adjusted across the rows; from {ABLATIONS_FILE}")
    return (f'<section id="ablations"><h2>Ablations</h2>'
            f"{render_html(ablation_table(doc['rows']), 'ablation-table', caption)}</section>")


def write_report(run_dir: Path, out_dir: Path | None = None) -> Path:
    """Render ``run_dir``'s results store into ``out_dir`` (default ``reports/<run-name>/``): ``index.html``, the
    per-episode page ``episodes.html`` (and ``episodes.csv``), the tables as ``tables.md``/``tables.csv`` and the
    rows behind each figure in ``figure-data/``; returns index.html."""
    run_dir = Path(run_dir)
    res = load_results(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else Path("reports") / run_dir.resolve().name
    ensure_dir(out_dir)
    md, csv_text = markdown_and_csv(res)
    downloads = Downloads()
    episodes, episodes_csv, source = episodes_page(res, run_dir)
    # first: a store that fails here leaves no tables without their page
    page = render(res, run_dir, out_dir, downloads, source)
    files: list[tuple[str | os.PathLike[str], Any, bool]] = []
    if downloads.files:
        ensure_dir(out_dir / DATA_DIR)
        files += [(out_dir / DATA_DIR / name, functools.partial(_write, text=text), False)
                  for name, text in downloads.files.items()]
    if episodes_csv is not None:
        files.append((out_dir / "episodes.csv", functools.partial(_write, text=episodes_csv), False))
    # written as one: on a full disk the old report stays whole (or there is none), never tables without a page
    atomic_write_all([*files, (out_dir / "episodes.html", functools.partial(_write, text=episodes), False),
                      (out_dir / "tables.md", functools.partial(_write, text=md), False),
                      (out_dir / "tables.csv", functools.partial(_write, text=csv_text), False),
                      (out_dir / "index.html", functools.partial(_write, text=page), False)])
    return out_dir / "index.html"


def _write(f: Any, text: str) -> None:
    f.write(text)
