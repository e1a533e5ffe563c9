"""``gsc-replay report RUN_DIR``: one self-contained HTML page from a sweep's results store.

The report reads ``results.json``, the per-slot traces (``stages/trace_*.npz``)
and nothing else; it never replays or trains. Figures are matplotlib PNGs
embedded as data URIs, so ``index.html`` opens from disk with no network and no
server. Every string that comes from a log, a config or a file name is escaped,
and every link is a percent-encoded relative file path (a ``javascript:`` or
other URL in a results file becomes a file name, never a scheme). The trace path
in a results file must lie inside the run directory and be a regular ``.npz``
with the arrays the figures need; anything else is a one-line error naming the
file and the field, before anything is written.
Next to ``index.html`` the tables are written as ``tables.md`` and ``tables.csv``.

What it holds (the paper's Table "Overall performance comparison" and its
Figs. "Comparison of instant communication load", "... angle error",
"... velocity error", "Training performance ... with PID controller"):
a summary; per task first the headline figure (load reduction against error
increase, one point per held-out run of every policy, a marker per training
seed, the constraints drawn; increases in percent of the Wireless twin's own
error), the comparison table with 95 % intervals and constraint marks beside
the paper's published figures, load and errors against time as small multiples
(one panel per policy family, Wired and Wireless in each, a rolling mean and a
linear increase row where the log scale hides the difference), the FS and
ground-truth phase timelines, the training curves per constraint, and links to
the files.
"""

from __future__ import annotations

import base64
import csv
import io
import math
import os
import stat
import urllib.parse
from collections.abc import Mapping, Sequence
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
)
from gsc_replay.sim.features import FS_PHASES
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
    label,
    render_html,
    seeds_table,
    store_tables,
    table_html,
)

__all__ = ["breaches", "label", "load_results", "render", "table_html", "write_report"]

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
figcaption{font-size:.85rem;color:#555}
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
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _figure(uri: str, alt: str, caption: str, fig_id: str | None = None, panels: str | None = None) -> str:
    """``<figure>`` of an inline PNG; ``fig_id`` its id, ``panels`` (a data-panels attribute) its panels' titles."""
    attrs = (f' id="{esc(fig_id)}"' if fig_id else "") + (f' data-panels="{esc(panels)}"' if panels else "")
    return f'<figure{attrs}><img src="{uri}" alt="{esc(alt)}"><figcaption>{esc(caption)}</figcaption></figure>'


def _plt() -> Any:
    """matplotlib's pyplot on the Agg backend (imported here, not at module level: heavy, and only for figures)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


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


def _constraint_rel(c: Constraint, which: str, wl_error: float | None) -> float | None:
    """A constraint's allowed angle (``which="angle"``) or velocity increase in percent of the Wireless twin's
    error: its own for a relative one; an absolute one (percentage points) divided by ``wl_error``."""
    a = c.angle_pct if which == "angle" else c.velocity_pct
    if c.relative:
        return a
    return a / wl_error if wl_error else None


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
    mean of the increase over Wireless's error in the same slot, in percent of Wireless's mean error over the run
    (the unit of the relative constraints), with each variant's constraint dashed in its colour."""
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
                inc = 100.0 * _rolling(trace[key][names.index(v)] - e_wl, w) / wl_mean
                st = REFERENCES[v] if v in REFERENCES else {"color": colours[v], "lw": 1.2}
                low.plot(t, inc, **st)
                s = (variants or {}).get(v)
                c = s.constraint if s is not None else None
                x = _constraint_rel(c, which, wl_mean) if c is not None else None
                if x is not None:
                    low.axhline(x, color=st["color"], ls="--", lw=0.9)
            low.tick_params(labelsize=7)
            if i % cols == 0:
                low.set_ylabel("increase\n(% of Wireless)", fontsize=8)
        if i >= len(fams) - cols:
            axs[-1].set_xlabel("time (s)", fontsize=8)
    extra = [plt.Line2D([], [], color="k", ls="--", lw=0.9, label="its constraint (bounds the run's average)")]
    _shared_legend(fig, names, colours, extra if has_wl else [])
    return fig


def trace_figures(task: str, trace: Mapping[str, np.ndarray],
                  variants: Mapping[str, VariantSummary] | None = None) -> list[str]:
    """Load against time and both errors against time (small multiples: one panel per policy family), and the
    phase timelines."""
    plt = _plt()
    t = trace["t_s"]
    names = [str(v) for v in trace["variants"]]
    panels = " | ".join(FAMILY_LABELS.get(f, label(f)) for f in family_panels(names))
    out = [_figure(_png(load_panels_fig(trace)), f"instantaneous load, {task}",
                   f"Instantaneous communication load per slot, one panel per policy family (Wired and Wireless, "
                   f"every slot's full message, in each): a dot per packet sent, the line its rolling mean over "
                   f"{ROLL_S:g} s (slots sending nothing count as 0 B).", f"load-{task}", panels)]
    for key, what in (("e_q", "angle"), ("e_dq", "velocity")):
        out.append(_figure(
            _png(error_panels_fig(trace, key, variants)), f"{what} error, {task}",
            f"Normalised joint {what} error against time, one panel per policy family with Wired and Wireless as "
            f"references: above, per slot on a log scale; below, on a linear scale, the increase over the "
            f"Wireless twin's error in the same slot (rolling mean over {ROLL_S:g} s) in percent of the Wireless "
            "twin's mean error over this run, with each policy's constraint dashed (absolute constraints converted "
            "with that mean error).", f"{what}-error-{task}", panels))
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
                           "Task phase in every slot: FS's segmentation (Alg. 1-3) and the log's own labels."))
    return out


def training_figure(task: str, variant: str, tr: TrainingRecord, constraint_pct: tuple[float, float] | None) -> str:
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
    for ax, key, name, ci in ((axes[2], "angle_increase_pct", "angle error increase (%)", 0),
                              (axes[3], "velocity_increase_pct", "velocity error increase (%)", 1)):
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
    return _figure(_png(fig), f"training curves, {task}, {variant}",
                   f"Training of {name} on {task}: multipliers, load and average error increase per "
                   "episode (dashed: the constraint).")


def _relative(s: VariantSummary, key: str) -> tuple[float, float]:
    """An increase (mean, interval) as percent of the Wireless twin's error on the same runs."""
    err = "mean_angle_error" if key.startswith("angle") else "mean_velocity_error"
    wl = s.mean[err] - s.mean[key] / 100.0
    return s.mean[key] / wl, (s.ci95.get(key) or 0.0) / wl


def _rel_run(r: RunRecord, key: str) -> float:
    """One run's increase in percent of the Wireless twin's error on the same run (NaN without that error)."""
    err = "mean_angle_error" if key.startswith("angle") else "mean_velocity_error"
    wl = r[err] - r[key] / 100.0
    return r[key] / wl if wl > 0 else float("nan")


def _label_means(ax: Any, means: Sequence[tuple[float, float, str]]) -> None:
    """Name each mean beside its ring; means that fall on the same spot (symlog x) share one label."""
    groups: list[tuple[float, float, list[str]]] = []
    for x, y, name in means:
        for gx, gy, names in groups:
            if abs(math.asinh(x / 0.1) - math.asinh(gx / 0.1)) < 0.25 and abs(y - gy) < 2.5:
                names.append(name)
                break
        else:
            groups.append((x, y, [name]))
    for x, y, names in groups:
        ax.annotate(", ".join(names), (x, y), xytext=(9, 5), textcoords="offset points", fontsize=7, color="#333",
                    zorder=5)


def headline_fig(variants: Mapping[str, VariantSummary]) -> Any | None:
    """Load reduction against angle (left) and velocity (right) error increase, one point per held-out run of every
    variant (colour: the policy; marker: its training seed), a ring at each policy's mean, the constraints dashed
    with the region beyond them shaded; increases in percent of the Wireless twin's own error on the same run.
    None when no variant has per-run records."""
    plt = _plt()
    keyed = {v: [r for r in s.per_seed or () if "angle_error_increase_pct" in r and "load_reduction_pct" in r]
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
    for ax, key, which in ((axes[0], "angle_error_increase_pct", "angle"),
                           (axes[1], "velocity_error_increase_pct", "velocity")):
        means: list[tuple[float, float, str]] = []
        for v, recs in keyed.items():
            for sd in dict.fromkeys(r.train_seed for r in recs):
                mine = [r for r in recs if r.train_seed == sd]
                ax.scatter([_rel_run(r, key) for r in mine], [r["load_reduction_pct"] for r in mine], s=22,
                           marker="o" if sd is None else marker[sd], color=colour[v], alpha=0.75, linewidths=0,
                           zorder=3)
            s = variants[v]
            if key in s.mean and "mean_angle_error" in s.mean and "mean_velocity_error" in s.mean:
                means.append((_relative(s, key)[0], s.mean["load_reduction_pct"], label(v)))
                ax.scatter([means[-1][0]], [means[-1][1]], s=170, facecolors="none", edgecolors=colour[v],
                           linewidths=1.8, zorder=4)
        _label_means(ax, means)
        xs = []
        for c in cons.values():
            x = _constraint_rel(c, which, wls[which])
            if x is not None:
                xs.append((x, c.name))
                ax.plot([x], [0.0], alpha=0)  # inside the autoscaled limits
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlabel(f"{which} error increase (% of the Wireless twin's on the same run)", fontsize=9)
        ax.set_ylabel("load reduction (%)", fontsize=9)
        ax.set_title(f"{which}: up and to the left is better", fontsize=9, loc="left")
        ax.autoscale_view()
        lo, hi = ax.get_xlim()
        for x, name in xs:
            ax.axvline(x, color="k", ls="--", lw=1.0, zorder=2)
            ax.axvspan(x, hi, color="#c44e52", alpha=0.1, lw=0, zorder=1)
            ax.text(x, 0.98, f" {name} ", transform=ax.get_xaxis_transform(), rotation=90, va="top", ha="right",
                    fontsize=7)
        ax.set_xlim(lo, hi)
        ax.grid(alpha=0.3, lw=0.5)
        ax.tick_params(labelsize=8)
    handles = [plt.Line2D([], [], ls="", marker="o", color=colour[v], label=label(v)) for v in keyed]
    handles += [plt.Line2D([], [], ls="", marker=marker[sd], color="#555", label=f"training seed {sd}")
                for sd in seeds]
    if seeds:
        handles.append(plt.Line2D([], [], ls="", marker="o", color="#555", label="a run of a non-learning policy"))
    handles += [plt.Line2D([], [], ls="", marker="o", ms=11, mfc="none", mec="#555", mew=1.8,
                           label="mean of its runs"),
                plt.Line2D([], [], color="k", ls="--", lw=1.0, label="constraint"),
                plt.Rectangle((0, 0), 1, 1, color="#c44e52", alpha=0.15, label="beyond it")]
    fig.set_figheight(max(4.2, 0.19 * len(handles) + 0.4))  # room for a one-column legend beside the panels
    fig.legend(handles=handles, loc="outside right upper", fontsize=8, frameon=False)
    return fig


def headline_figure(task: str, variants: Mapping[str, VariantSummary]) -> str:
    """The headline of a task section: :func:`headline_fig` as a figure (or a note that there are no runs)."""
    fig = headline_fig(variants)
    if fig is None:
        return '<p class="missing">No per-run records in this results store: the load-error figure is missing.</p>'
    return _figure(_png(fig), f"load against error, {task}",
                   "Who wins where: load reduction against error increase, one point per held-out run of every "
                   "policy (colour: the policy; marker: its training seed; ring: the mean of its runs), the "
                   "increases in percent of the Wireless twin's own error on the same run (symmetric log scale, "
                   "linear within ±0.1 %); dashed: the constraints (absolute ones converted with the Wireless twin's "
                   "mean error), shaded beyond them.", f"headline-{task}")


def pareto_figure(task: str, pareto: ParetoStudy, variants: Mapping[str, VariantSummary]) -> str:
    """Load reduction against error increase along each baseline's parameter grid, PPDQN's points beside, the
    increases in relative units: percent of the Wireless twin's own error on the same runs."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))

    def curve(ax: Any, key: str, pts: Sequence[VariantSummary], **style: Any) -> None:
        xs = [_relative(p, key) for p in pts]
        ax.errorbar([x for x, _ in xs], [p.mean["load_reduction_pct"] for p in pts], xerr=[e for _, e in xs],
                    yerr=[p.ci95.get("load_reduction_pct") or 0 for p in pts], capsize=2, **style)

    for k, (fam, fam_pts) in enumerate(pareto.families.items()):
        pts = sorted(fam_pts, key=lambda p: p.value)
        for ax, key in ((axes[0], "angle_error_increase_pct"), (axes[1], "velocity_error_increase_pct")):
            curve(ax, key, [p.summary for p in pts], marker="o", ms=3, lw=1, color=COLOURS[(k + 3) % len(COLOURS)],
                  label=FAMILIES[fam].label if fam in FAMILIES else fam)
    cons = {}
    learned = pareto.ppdqn
    if learned:
        # FS&PPDQN trained under each constraint of the study, evaluated like the baselines' grids
        for ax, key in ((axes[0], "angle_error_increase_pct"), (axes[1], "velocity_error_increase_pct")):
            curve(ax, key, [p.summary for p in learned], marker="*", ms=9, lw=1.2, color="k",
                  label="FS&PPDQN (one policy per constraint)")
            for p in learned:
                ax.annotate(f"{p.scale:g}x", (_relative(p.summary, key)[0], p.summary.mean["load_reduction_pct"]),
                            fontsize=7, xytext=(4, -8), textcoords="offset points")
    for v, s in variants.items():
        if v.startswith("fs_ppdqn") and "load_reduction_pct" in s.mean and not learned:
            for ax, key in ((axes[0], "angle_error_increase_pct"), (axes[1], "velocity_error_increase_pct")):
                x = _relative(s, key)[0]
                ax.plot([x], [s.mean["load_reduction_pct"]], "*", ms=10, color="k")
                ax.annotate(label(v), (x, s.mean["load_reduction_pct"]), fontsize=7, xytext=(4, -8),
                            textcoords="offset points")
        if s.constraint is not None:
            cons[s.constraint.name] = s.constraint
    wl = variants.get("wireless")
    wls = (wl.mean.get("mean_angle_error"), wl.mean.get("mean_velocity_error")) if wl is not None else (None, None)
    for ax, key, name, w in ((axes[0], "angle_pct", "angle error increase (% of Wireless's)", wls[0]),
                             (axes[1], "velocity_pct", "velocity error increase (% of Wireless's)", wls[1])):
        for c in cons.values():
            if c.relative or w:
                ax.axvline(getattr(c, key) if c.relative else getattr(c, key) / w, color="k", ls="--", lw=0.8)
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlabel(name)
        ax.set_ylabel("load reduction (%)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _figure(_png(fig), f"Pareto curves, {task}",
                   f"Load reduction against error increase, in percent of the Wireless twin's own error on the same "
                   f"runs, along each baseline's parameter ({pareto.seeds} seeds per test episode, 95 % intervals) "
                   "and of FS&PPDQN trained under each constraint (stars, labelled with the constraint as a multiple "
                   "of the strict one, the mean across its training seeds with the interval across them; without a "
                   "Pareto run of it, its test points); dashed: the constraints, the "
                   "absolute ones converted with the Wireless twin's mean error.")


def _load_txt(x: float) -> str:
    return f"−{x:.2f} %" if x > 0 else f"{-x + 0.0:+.2f} %".replace("-", "−")  # + 0.0: no "-0.00"


def _inc_txt(x: float) -> str:
    return f"{x + 0.0:+.5f} %".replace("-", "−")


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
        rows.append(f"<tr><td>{p.scale:g} x strict ({c.angle_pct if c else nan:g} % / "
                    f"{c.velocity_pct if c else nan:g} %)</td><td>{_load_txt(m['load_reduction_pct'])}</td>"
                    f"<td>{_inc_txt(m['angle_error_increase_pct'])}</td><td>{_inc_txt(m['velocity_error_increase_pct'])}</td>"
                    f"<td>{100 * (nan if frac is None else frac):.0f} %</td><td>{esc(per_seed)}</td>"
                    f"<td>{meeting}</td></tr>")
    return (f'<table class="results" id="pareto-ppdqn-{esc(task)}"><caption>FS&amp;PPDQN trained under each '
            f"constraint of the Pareto study, evaluated on the held-out episodes x {esc(pareto.seeds)} "
            "seeds: load reduction against Wireless, error increases (the mean across the training seeds), "
            "share of all runs within the constraint it was trained for, each training seed's load reduction (%) "
            "and the seeds whose policy meets it on at least 95 % of its runs</caption>\n<tr><th>Constraint "
            "(angle / velocity)</th><th>Load</th><th>Angle</th><th>Velocity</th><th>Met</th><th>Per seed</th>"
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
                   f"+{s.mean.get('velocity_error_increase_pct', float('nan')):.4f} %")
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


def distance_figure(task: str, study: ConditionStudy) -> str | None:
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
    axes[1].set_ylabel("velocity error increase (%)")
    axes[1].set_yscale("symlog", linthresh=1e-4)
    for ax in axes:
        ax.set_xlabel("distance d (m)")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _figure(_png(fig), f"distance sweep, {task}",
                   "Load reduction and velocity error increase against the robot-server distance, every policy "
                   "as trained or tuned at the sweep's own distance.")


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
        ("constraints", "; ".join(f"{c['name']} (angle +{c['angle_pct']} %, velocity +{c['velocity_pct']} %)"
                                  for c in cfg.get("constraints", []))),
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


def _task_section(task: str, t: TaskResult | FailedTask, res: ResultsStore, run_dir: Path, out_dir: Path) -> str:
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
    parts.append(headline_figure(task, variants))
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
        parts.extend(trace_figures(task, trace, variants))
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
                                         else None))
    if t.test is not None:
        parts.append("<h3>Test episodes</h3>")
        parts.append(test_html(task, t.test))
    if t.pareto is not None:
        parts.append("<h3>Pareto curves</h3>")
        parts.append(pareto_figure(task, t.pareto, variants))
        parts.append(pareto_ppdqn_html(task, t.pareto))
    if t.study is not None:
        parts.append("<h3>Other conditions</h3>")
        parts.append(study_html(task, t.study))
        fig = distance_figure(task, t.study)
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


def aggregates_html(res: ResultsStore) -> str:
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
            parts.append(_figure(_png(profile_fig(agg, cname)), f"performance profiles under {cname}",
                                 f"{cname}: share of runs above each load reduction (each task weighted equally)",
                                 fig_id=f"profile-{cname}"))
    parts.append("</section>")
    return "".join(parts)


def render(res: ResultsStore, run_dir: Path, out_dir: Path) -> str:
    tasks = res.tasks
    nav = " · ".join(f'<a href="#task-{esc(k)}">{esc(k)}</a>' for k in tasks)
    body = [f"<h1>gsc-replay sweep report: {esc(Path(run_dir).name)}</h1>",
            f"<p>Generated from <code>{esc(run_dir / 'results.json')}</code> alone. Tasks: {nav}</p>",
            _summary(res, run_dir)]
    head = headline_html(res)
    if head:
        body.append(f'<section id="headline"><h2>Headline</h2>{head}</section>')
    body.append(aggregates_html(res))
    for task, t in tasks.items():
        body.append(_task_section(task, t, res, run_dir, out_dir))
    files = [("results.json", run_dir / "results.json"), ("results.md", run_dir / "results.md"),
             ("results.csv", run_dir / "results.csv"),
             ("runs.parquet (every run behind the tables and figures, one row each)", run_dir / "runs.parquet"),
             ("runs.csv (the same rows)", run_dir / "runs.csv"),
             ("tables.md (this report's tables)", out_dir / "tables.md"),
             ("tables.csv", out_dir / "tables.csv")]
    links = "".join(f'<li><a href="{esc(_rel(p, out_dir))}">{esc(n)}</a></li>' for n, p in files)
    body.append(f'<section id="files"><h2>Files</h2><ul>{links}</ul></section>')
    return ("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>gsc-replay report: {esc(Path(run_dir).name)}</title><style>{CSS}</style></head>\n<body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def write_report(run_dir: Path, out_dir: Path | None = None) -> Path:
    """Render ``run_dir``'s results store into ``out_dir`` (default ``reports/<run-name>/``); returns index.html."""
    run_dir = Path(run_dir)
    res = load_results(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else Path("reports") / run_dir.resolve().name
    ensure_dir(out_dir)
    md, csv_text = markdown_and_csv(res)
    page = render(res, run_dir, out_dir)  # first: a store that fails here leaves no tables without their page
    # written as one: on a full disk the old report stays whole (or there is none), never tables without a page
    atomic_write_all([(out_dir / "tables.md", lambda f: f.write(md), False),
                      (out_dir / "tables.csv", lambda f: f.write(csv_text), False),
                      (out_dir / "index.html", lambda f: f.write(page), False)])
    return out_dir / "index.html"
