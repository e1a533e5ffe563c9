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
a summary, per task the comparison table with 95 % intervals and constraint
marks beside the paper's published figures, load and error against time, the
FS and ground-truth phase timelines, the training curves per constraint, a
load-error plot with one point per evaluation run, and links to the files.
"""

from __future__ import annotations

import base64
import csv
import io
import math
import os
import stat
import urllib.parse
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.errors import GscError
from gsc_replay.fsutil import atomic_write, ensure_dir
from gsc_replay.policies.baselines import FAMILIES
from gsc_replay.results import (
    ConditionStudy,
    FailedTask,
    ParetoStudy,
    ResultsStore,
    TaskResult,
    TestStudy,
    TrainingRecord,
    VariantSummary,
)
from gsc_replay.sim.features import FS_PHASES
from gsc_replay.study.paper import PAPER_COLUMNS, PAPER_TABLE
from gsc_replay.study.tables import (
    allowance_text,
    breaches,
    esc,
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


def _figure(uri: str, alt: str, caption: str) -> str:
    return f'<figure><img src="{uri}" alt="{esc(alt)}"><figcaption>{esc(caption)}</figcaption></figure>'


def _plt() -> Any:
    """matplotlib's pyplot on the Agg backend (imported here, not at module level: heavy, and only for figures)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def trace_figures(task: str, trace: Mapping[str, np.ndarray]) -> list[str]:
    """Load against time (one panel per variant), errors against time, and the phase timelines."""
    plt = _plt()
    t = trace["t_s"]
    names = [str(v) for v in trace["variants"]]
    out = []
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 1.25 * len(names) + 0.6), sharex=True, squeeze=False)
    for k, (ax, v) in enumerate(zip(axes[:, 0], names, strict=True)):
        b = trace["bytes"][k]
        sent = b > 0
        ax.plot(t[sent], b[sent], ".", ms=1.5, color=COLOURS[k % len(COLOURS)])
        ax.set_ylim(0, max(48, int(b.max()) + 4))
        ax.set_ylabel("B", fontsize=8)
        ax.set_title(f"{label(v)}: {int(sent.sum())} packets, {int(b.sum())} B", fontsize=9, loc="left")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    out.append(_figure(_png(fig), f"instantaneous load, {task}",
                       "Instantaneous communication load per slot, one panel per variant (no dot: nothing sent)."))
    for key, what in (("e_q", "joint angle"), ("e_dq", "joint velocity")):
        fig, ax = plt.subplots(figsize=(11, 3.2))
        for k, v in enumerate(names):
            e = np.maximum(trace[key][k], 1e-16)
            ax.plot(t, e, lw=0.8, color=COLOURS[k % len(COLOURS)], label=label(v))
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"normalised {what} error")
        ax.legend(fontsize=8, ncol=min(5, len(names)), loc="upper right")
        fig.tight_layout()
        out.append(_figure(_png(fig), f"{what} error, {task}",
                           f"Normalised {what} error against time for every variant (log scale)."))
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


def _increase_axes(axes: Any, cons: Mapping[str, Any], annotate: bool) -> None:
    """Angle (left) and velocity (right) error increase on x, load reduction on y, constraints dashed."""
    for ax, key, name in ((axes[0], "angle_pct", "angle error increase (%)"),
                          (axes[1], "velocity_pct", "velocity error increase (%)")):
        for c in cons.values():
            ax.axvline(getattr(c, key), color="k", ls="--", lw=0.8)
            if annotate:
                ax.annotate(c.name, (getattr(c, key), 0), fontsize=7, rotation=90, va="bottom")
        ax.set_xscale("symlog", linthresh=1e-4)
        ax.set_xlabel(name)
        ax.set_ylabel("load reduction (%)")


def load_error_figure(task: str, variants: Mapping[str, VariantSummary]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
    cons = {}
    for k, (v, s) in enumerate(variants.items()):
        recs = [r for r in s.per_seed or () if "angle_error_increase_pct" in r]
        if not recs:
            continue
        y = [r["load_reduction_pct"] for r in recs]
        for ax, key in ((axes[0], "angle_error_increase_pct"), (axes[1], "velocity_error_increase_pct")):
            ax.plot([r[key] for r in recs], y, "o", ms=3, alpha=0.7, color=COLOURS[k % len(COLOURS)], label=label(v))
        if s.constraint is not None:
            cons[s.constraint.name] = s.constraint
    _increase_axes(axes, cons, annotate=True)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return _figure(_png(fig), f"load against error, {task}",
                   "Load reduction against error increase, one point per held-out run (dashed: constraints).")


def _relative(s: VariantSummary, key: str) -> tuple[float, float]:
    """An increase (mean, interval) as percent of the Wireless twin's error on the same runs."""
    err = "mean_angle_error" if key.startswith("angle") else "mean_velocity_error"
    wl = s.mean[err] - s.mean[key] / 100.0
    return s.mean[key] / wl, (s.ci95.get(key) or 0.0) / wl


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
                   "of the strict one; without a Pareto run of it, its test points); dashed: the constraints, the "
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
    """FS&PPDQN's points of the Pareto study: one row per constraint it was trained under."""
    if not pareto.ppdqn:
        return ""
    rows = []
    nan = float("nan")
    for p in pareto.ppdqn:
        c, m = p.summary.constraint, p.summary.mean
        frac = p.summary.constraint_met_fraction
        rows.append(f"<tr><td>{p.scale:g} x strict ({c.angle_pct if c else nan:g} % / "
                    f"{c.velocity_pct if c else nan:g} %)</td><td>{_load_txt(m['load_reduction_pct'])}</td>"
                    f"<td>{_inc_txt(m['angle_error_increase_pct'])}</td><td>{_inc_txt(m['velocity_error_increase_pct'])}</td>"
                    f"<td>{100 * (nan if frac is None else frac):.0f} %</td></tr>")
    return (f'<table class="results" id="pareto-ppdqn-{esc(task)}"><caption>FS&amp;PPDQN trained under each '
            f"constraint of the Pareto study, evaluated on the held-out episodes x {esc(pareto.seeds)} "
            "seeds: load reduction against Wireless, error increases, share of runs within the constraint it "
            "was trained for</caption>\n<tr><th>Constraint (angle / velocity)</th><th>Load</th><th>Angle</th>"
            "<th>Velocity</th><th>Met</th></tr>\n" + "\n".join(rows) + "\n</table>")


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


def load_trace(path: Path, n_max: int = 10**8) -> dict[str, np.ndarray]:
    """A trace ``.npz`` with its arrays checked: names, shapes (variants x slots) and numeric types.

    Raises:
        GscError: not an npz (or a damaged one), an array missing or of the wrong shape, naming the file and array.
    """
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise GscError(f"{path}: not a trace (.npz of arrays)")
        with z:
            if any(z.zip is not None and z.zip.getinfo(k + ".npy").file_size > n_max for k in z.files):
                raise GscError(f"{path}: an array of the trace is larger than {n_max} bytes")
            trace = {k: z[k] for k in z.files}
    except GscError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise GscError(f"{path}: not a readable trace ({type(exc).__name__}: {' '.join(str(exc).split())})") from None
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
                 + (" (disjoint episodes)" if t.disjoint_episodes else " (the same episodes: only one in the dataset)")
                 + "."
                 " Cells marked ✗ break their constraint on the mean.</p>")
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
        parts.extend(trace_figures(task, trace))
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
    parts.append("<h3>Load against error</h3>")
    parts.append(load_error_figure(task, variants))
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


def render(res: ResultsStore, run_dir: Path, out_dir: Path) -> str:
    tasks = res.tasks
    nav = " · ".join(f'<a href="#task-{esc(k)}">{esc(k)}</a>' for k in tasks)
    body = [f"<h1>gsc-replay sweep report: {esc(Path(run_dir).name)}</h1>",
            f"<p>Generated from <code>{esc(run_dir / 'results.json')}</code> alone. Tasks: {nav}</p>",
            _summary(res, run_dir)]
    for task, t in tasks.items():
        body.append(_task_section(task, t, res, run_dir, out_dir))
    files = [("results.json", run_dir / "results.json"), ("results.md", run_dir / "results.md"),
             ("results.csv", run_dir / "results.csv"), ("tables.md (this report's tables)", out_dir / "tables.md"),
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
    atomic_write(out_dir / "tables.md", lambda f: f.write(md), binary=False)
    atomic_write(out_dir / "tables.csv", lambda f: f.write(csv_text), binary=False)
    atomic_write(out_dir / "index.html", lambda f: f.write(page), binary=False)
    return out_dir / "index.html"
