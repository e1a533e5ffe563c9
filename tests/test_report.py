"""The HTML report: golden tables, escaping, missing parts, and a real headless Chromium rendering a tiny sweep."""

from __future__ import annotations

import copy
import csv
import html
import json
import re
import shutil
import subprocess
import urllib.parse
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from gsc_replay.results import (
    CONSTRAINTS,
    FailedTask,
    ResultsStore,
    TaskResult,
    TraceRef,
    VariantSummary,
    constraint_met,
)
from gsc_replay.study import report
from gsc_replay.study.report import (
    FAMILY_LABELS,
    ROLL_S,
    _inc_txt,
    _load_txt,
    around,
    error_panels_fig,
    headline_fig,
    load_panels_fig,
    load_results,
    overlapping_labels,
    tidy_labels,
    write_report,
)
from gsc_replay.study.tables import breaches, headline_table, store_tables, table_html
from tests.conftest import BUNDLED_DATASET, REPO

GOLDEN = Path(__file__).parent / "golden"

# A fixed store fragment: three baselines and one policy whose velocity increase breaks its constraint.
VARIANTS = {
    "wired": {"cumulative_load_bytes": 44000.0, "load_reduction_pct": 0.0, "mean_angle_error": 9.1e-11,
              "mean_velocity_error": 8.0e-9, "packets_sent": 1000.0, "packets_delivered": 1000.0},
    "wireless": {"cumulative_load_bytes": 44000.0, "load_reduction_pct": 0.0, "mean_angle_error": 4.2e-8,
                 "mean_angle_error_ci95": 1.5e-9, "angle_error_increase_pct": 0.0, "mean_velocity_error": 3.1e-6,
                 "velocity_error_increase_pct": 0.0, "packets_sent": 1000.0, "packets_delivered": 965.0},
    "fs": {"cumulative_load_bytes": 25300.0, "cumulative_load_bytes_ci95": 12.5, "load_reduction_pct": 42.5,
           "mean_angle_error": 4.25e-8, "angle_error_increase_pct": 0.00001, "mean_velocity_error": 3.4e-6,
           "velocity_error_increase_pct": 0.00027, "packets_sent": 1000.0, "packets_delivered": 966.0},
    "fs_ppdqn_sc": {"cumulative_load_bytes": 5900.0, "load_reduction_pct": 86.6, "mean_angle_error": 5.3e-6,
                    "angle_error_increase_pct": 0.0015, "mean_velocity_error": 6.1e-5,
                    "velocity_error_increase_pct": 0.0061, "velocity_error_increase_pct_ci95": 0.0004,
                    "packets_sent": 230.0, "packets_delivered": 222.0, "runs": 40, "constraint_met_fraction": 0.25,
                    "constraint": {"name": "strict", "angle_pct": 0.002, "velocity_pct": 0.005}},
}


SUMMARIES = {v: VariantSummary.from_json(s) for v, s in VARIANTS.items()}


def test_table_html_matches_golden():
    got = table_html("pick_place", SUMMARIES)
    assert got == (GOLDEN / "report_table.html").read_text()
    assert breaches(SUMMARIES["fs_ppdqn_sc"]) == {"velocity_error_increase_pct"}
    assert breaches(SUMMARIES["fs"]) == set()  # no constraint of its own


def test_markdown_table_matches_golden():
    task = TaskResult(variants=SUMMARIES, training={}, trace=TraceRef("stages/none.npz", "e.mcap", 0), logs=[],
                      train_episodes=[], eval_episodes=[], disjoint_episodes=True)
    store = ResultsStore(config={}, provenance={}, wall_s={},
                         tasks={"pick_place": task, "push_pull": FailedTask("no episodes")})
    md, rows = store_tables(store)
    assert md == (GOLDEN / "results.md").read_text()
    assert rows[0][:3] == ["task", "method", "Cumulative load (B)"] and rows[4][1] == "FS&PPDQN(SC)"
    assert rows[4][-1] == 0.25


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """A real final sweep of one task and one constraint on 600-slot episodes (about 20 s): evaluated on the test
    split, with the test dataset's other episodes (none of the dataset's splits, so the bundled dataset's test
    episode is what the test study replays)."""
    from gsc_replay.study.ledger import init_ledger  # noqa: PLC0415

    base = tmp_path_factory.mktemp("report")
    run = base / "run"
    init_ledger(base / "ledger.json")
    r = CliRunner().invoke(main, ["sweep", "--dataset", str(BUNDLED_DATASET), "--tasks", "push_pull",
                                  "--constraints", "strict", "--episodes", "1", "--train-seeds", "2",
                                  "--parallel", "1", "--eval-seeds", "2", "--max-slots", "600",
                                  "--baselines", "periodic",
                                  "--pareto", "--pareto-scales", "3", "--distances", "80,140",
                                  "--test-dataset", str(BUNDLED_DATASET), "--study", "acks", "--study-seeds", "2",
                                  "--final", "--ledger", str(base / "ledger.json"), "--out", str(run),
                                  "--report-dir", str(base / "rep")])
    assert r.exit_code == 0, r.output
    assert f"report: {base / 'rep' / 'index.html'}" in r.output
    return run, base / "rep"


class Cells(HTMLParser):
    """Text of every results-table cell, keyed by (table id, variant, metric); and the img/script tags."""

    def __init__(self):
        super().__init__()
        self.cells, self.imgs, self.alts, self.scripts = {}, [], [], 0
        self.table = self.variant = self.metric = None
        self.buf = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.table = a.get("id")
        elif tag == "tr":
            self.variant = a.get("data-variant")
        elif tag == "td" and "data-metric" in a:
            self.metric, self.buf = a["data-metric"], []
        elif tag == "img":
            self.imgs.append(a.get("src", ""))
            self.alts.append(a.get("alt", ""))
        elif tag == "script":
            self.scripts += 1

    def handle_data(self, data):
        if self.metric:
            self.buf.append(data)

    def handle_endtag(self, tag):
        if tag == "td" and self.metric:
            self.cells[(self.table, self.variant, self.metric)] = "".join(self.buf)
            self.metric = None


def test_report_content_from_store(tiny_sweep):
    run, rep = tiny_sweep
    res = json.loads((run / "results.json").read_text())
    page = (rep / "index.html").read_text()
    p = Cells()
    p.feed(page)
    v = res["tasks"]["push_pull"]["variants"]
    assert set(v) == {"wired", "wireless", "fs", "fs_ppdqn_sc", "fs_periodic_sc"}
    assert v["fs_periodic_sc"]["tuned"]["value"] >= 1
    for var in ("wired", "wireless", "fs", "fs_ppdqn_sc", "fs_periodic_sc"):
        assert p.cells[("table-push_pull", var, "load_reduction_pct")].startswith(f"{v[var]['load_reduction_pct']:.2f}")
        assert p.cells[("table-push_pull", var, "cumulative_load_bytes")].startswith(
            f"{v[var]['cumulative_load_bytes']:.0f}")
    frac = v["fs_ppdqn_sc"]["constraint_met_fraction"]
    assert p.cells[("table-push_pull", "fs_ppdqn_sc", "constraint_met_fraction")].startswith(f"{100 * frac:.0f} %")
    # the seeds table: each training seed's load reduction, and the paired difference against the baseline
    seeds = v["fs_ppdqn_sc"]["train_seeds"]
    assert [x["train_seed"] for x in seeds] == [0, 1]
    assert p.cells[("seeds-push_pull", "fs_ppdqn_sc", "load_reduction_pct")].startswith(
        f"{v['fs_ppdqn_sc']['paired']['mean']['load_reduction_pct']:+.2f}")
    assert v["fs_ppdqn_sc"]["paired"]["against"] == "fs_periodic_sc"
    # the performance profile of the across-task section (the store has aggregates), then per task the headline
    # (load against error), load/time, two error plots, phases, training (two seeds), Pareto, distance: ten
    # inline PNGs
    assert p.alts == ["performance profiles under strict", "load against error, push_pull",
                      "instantaneous load, push_pull", "angle error, push_pull", "velocity error, push_pull",
                      "phase timeline, push_pull", "training curves, push_pull, fs_ppdqn_sc",
                      "training curves, push_pull, fs_ppdqn_sc#s1", "Pareto curves, push_pull",
                      "distance sweep, push_pull"]
    assert len(p.imgs) == 10 and all(s.startswith("data:image/png;base64,") for s in p.imgs)
    assert page.index('<figure id="profile-strict">') < page.index('<section id="task-push_pull">')
    # the headline figure is the task section's first figure, above its comparison table
    sec = page[page.index('<section id="task-push_pull">'):]
    assert sec.index('<figure id="headline-push_pull">') == sec.index("<figure")
    assert sec.index('<figure id="headline-push_pull">') < sec.index('id="table-push_pull"')
    # the small multiples: one panel per policy family present (FS&PPDQN, the periodic baseline, FS), in that order
    panels = "FS&amp;PPDQN | FS&amp;Periodic | FS (feature selection alone)"
    for fid in ("load-push_pull", "angle-error-push_pull", "velocity-error-push_pull"):
        assert f'<figure id="{fid}" data-panels="{panels}">' in sec
    assert "Load against error</h3>" not in page  # the old bottom-of-section plot is the headline now
    t = res["tasks"]["push_pull"]
    assert [x["value"] for x in t["pareto"]["families"]["periodic"]] == [1, 2, 4, 8, 12, 16, 20, 24]
    # FS&PPDQN's curve: the sweep's strict policies and ones trained under 3 x strict, every training seed's,
    # evaluated on held-out data; each point the mean across the seeds
    learned = t["pareto"]["ppdqn"]
    assert [(x["variant"], x["scale"]) for x in learned] == [("fs_ppdqn_sc", 1.0), ("fs_ppdqn_strict_x3", 3.0)]
    c3 = learned[1]["constraint"]
    assert c3["name"] == "strict_x3" and (c3["angle_pct"], c3["velocity_pct"]) == pytest.approx((0.006, 0.015))
    assert learned[1]["runs"] == 2 * 1 * 2  # 2 training seeds x 1 test episode x 2 study seeds
    assert len(list((run / "stages").glob("train_push_pull_fs_ppdqn_strict_x3_*"))) == 2
    assert 'id="pareto-ppdqn-push_pull"' in page
    for x in learned:
        assert [s["train_seed"] for s in x["train_seeds"]] == [0, 1]
        means = [s["mean"]["load_reduction_pct"] for s in x["train_seeds"]]
        assert x["load_reduction_pct"] == pytest.approx(sum(means) / 2)
        assert f"<td>−{x['load_reduction_pct']:.2f} %</td>" in page
        assert f"<td>{means[0]:.1f}, {means[1]:.1f}</td>" in page
    # the sweep's own strict point is its evaluation's policies on the Pareto's runs: each seed's figures are its
    # own policy's (a seed that sent nothing in the evaluation sends nothing here either)
    for s in learned[0]["train_seeds"]:
        ev = next(x for x in v["fs_ppdqn_sc"]["train_seeds"] if x["train_seed"] == s["train_seed"])
        assert (s["mean"]["cumulative_load_bytes"] == 0) == (ev["mean"]["cumulative_load_bytes"] == 0)
    # the "test" study of the default dataset covers every episode but the training ones (validation and
    # test splits); on the test split's episodes its runs are the evaluation's of training seed 0 (the test study's
    # policy of each learned cell)
    assert t["test"]["episodes"] == ["push_pull_seed16.mcap"]  # the test split (validation is neither)
    pe = t["test"]["variants"]["fs_ppdqn_sc"]["per_episode"]
    assert set(pe) == set(t["test"]["episodes"])
    recs = v["fs_ppdqn_sc"]["per_seed"]
    for ep, got in pe.items():
        if ep not in t["eval_episodes"]:
            continue
        mine = [x["velocity_error_increase_pct"] for x in recs if x["episode"] == ep and x["train_seed"] == 0]
        assert len(mine) == 2  # the 2 evaluation seeds
        assert got["velocity_error_increase_pct"] == pytest.approx(sum(mine) / len(mine))
    assert 'id="test-push_pull"' in page
    conds = [c["condition"] for c in t["study"]["conditions"]]
    assert conds == ["d = 80 m", "d = 140 m", "10% of ACKs lost", "30% of ACKs lost"]
    for c in t["study"]["conditions"]:  # both training seeds' policies, each on 1 test episode x 2 study seeds
        s = c["variants"]["fs_ppdqn_sc"]
        assert s["runs"] == 4 and [x["train_seed"] for x in s["train_seeds"]] == [0, 1]
        assert s["interval"].startswith("95 % two-way bootstrap over 2 training seeds x 1 episodes")
        means = [x["mean"]["load_reduction_pct"] for x in s["train_seeds"]]
        assert s["load_reduction_pct"] == pytest.approx(sum(means) / 2)
    # each seed's study figures are that seed's policy's: one that sent nothing in the evaluation sends nothing under
    # any condition, one that sent does
    silent = {x["train_seed"]: x["mean"]["cumulative_load_bytes"] == 0 for x in v["fs_ppdqn_sc"]["train_seeds"]}
    for c in t["study"]["conditions"]:
        assert {x["train_seed"]: x["mean"]["cumulative_load_bytes"] == 0
                for x in c["variants"]["fs_ppdqn_sc"]["train_seeds"]} == silent
    far = t["study"]["conditions"][1]["variants"]["wireless"]
    near = t["study"]["conditions"][0]["variants"]["wireless"]
    assert far["packets_delivered"] < near["packets_delivered"]  # 140 m loses more than 80 m
    assert "payload only" in page and "Nakagami-m = 1.0, d = 110.0 m" in page
    assert p.scripts == 0 and "http://" not in page and "https://" not in page
    assert "The paper's published figures" in page and "61.3" in page  # the paper's push_pull SC, labelled
    assert "No evaluated policy for constraint" not in page
    assert (rep / "tables.md").read_text() == (run / "results.md").read_text()


def _outside(fig, legend) -> bool:
    """Whether ``legend`` overlaps none of ``fig``'s axes (drawn extents, pixels)."""
    fig.canvas.draw()
    box = legend.get_window_extent()
    return not any(box.overlaps(ax.get_window_extent()) for ax in fig.axes)


def test_headline_figure_draws_every_run_seeds_and_constraints(tiny_sweep):
    run, _ = tiny_sweep
    store = ResultsStore.load(run / "results.json")
    variants = store.tasks["push_pull"].variants
    fig = headline_fig(variants)
    a_ax, v_ax = fig.axes
    assert not a_ax.get_legend() and not v_ax.get_legend() and len(fig.legends) == 1 and _outside(fig, fig.legends[0])
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[:5] == ["Wired", "Wireless", "FS", "FS&PPDQN(SC)", "FS&Periodic(SC)"]
    seed_marks = {h.get_label(): h.get_marker() for h in fig.legends[0].legend_handles
                  if h.get_label().startswith("training seed")}
    assert list(seed_marks) == ["training seed 0", "training seed 1"] and len(set(seed_marks.values())) == 2
    # every held-out run is a point: 2 runs per policy (FS&PPDQN: 2 runs x 2 training seeds), each seed its own set
    runs = [c for c in a_ax.collections if c.get_offsets().shape[0] and c.get_sizes()[0] < 100]
    assert sum(c.get_offsets().shape[0] for c in runs) == sum(len(s.per_seed) for s in variants.values())
    ppdqn = variants["fs_ppdqn_sc"]
    assert {r.train_seed for r in ppdqn.per_seed} == {0, 1}
    shapes = {tuple(map(tuple, c.get_paths()[0].vertices.round(3))) for c in runs}
    assert len(shapes) == 3  # circles (non-learning), and one marker per training seed
    # every run's load reduction, and its increases in percentage points over the Wireless twin's on the same run
    # (the store's own numbers: no conversion)
    ys = sorted(y for c in runs for _, y in c.get_offsets())
    assert ys == pytest.approx(sorted(r["load_reduction_pct"] for s in variants.values() for r in s.per_seed))
    for ax, key in ((a_ax, "angle_error_increase_pct"), (v_ax, "velocity_error_increase_pct")):
        xs = sorted(x for c in ax.collections if c.get_offsets().shape[0] and c.get_sizes()[0] < 100
                    for x, _ in c.get_offsets())
        assert xs == pytest.approx(sorted(r[key] for s in variants.values() for r in s.per_seed))
    # filled markers for the runs that meet their policy's constraint, open ones for those that break it
    strict = CONSTRAINTS["strict"]
    for ax in (a_ax, v_ax):
        met = [c for c in ax.collections if c.get_gid() == "met"]
        broken = [c for c in ax.collections if c.get_gid() == "broken"]
        n_met = sum(len(c.get_offsets()) for c in met)
        n_broken = sum(len(c.get_offsets()) for c in broken)
        want_met = sum(constraint_met(r, strict) for v in ("fs_ppdqn_sc", "fs_periodic_sc")
                       for r in variants[v].per_seed)
        assert (n_met, n_broken) == (want_met, len(ppdqn.per_seed) + len(variants["fs_periodic_sc"].per_seed)
                                     - want_met)
        assert all(np.allclose(c.get_facecolors()[:, :3], 1.0) for c in broken)  # white inside: open
        assert not any(np.allclose(c.get_facecolors()[:, :3], 1.0) for c in met)
    # the strict constraint (absolute: its own percentage points) dashed in both panels, what it allows shaded from
    # the axis's left end up to it
    for ax, pp in ((a_ax, 0.002), (v_ax, 0.005)):
        dashed = [ln.get_xdata()[0] for ln in ax.get_lines() if ln.get_linestyle() == "--"]
        assert dashed == pytest.approx([pp])
        lo, hi = ax.get_xlim()
        assert lo < pp < hi
        spans = [p.get_path().transformed(p.get_patch_transform()).get_extents() for p in ax.patches]
        assert len(spans) == 1 and (spans[0].x0, spans[0].x1) == pytest.approx((lo, pp))


def test_small_multiples_one_panel_per_family_with_references(tiny_sweep):
    run, _ = tiny_sweep
    store = ResultsStore.load(run / "results.json")
    t = store.tasks["push_pull"]
    with np.load(run / t.trace.file) as z:
        trace = {k: z[k] for k in z.files}
    names = [str(v) for v in trace["variants"]]
    want = [FAMILY_LABELS["ppdqn"], FAMILY_LABELS["periodic"], FAMILY_LABELS["fs"]]
    fig = load_panels_fig(trace)
    assert [ax.get_title(loc="left").split("\n")[0] for ax in fig.axes] == want
    assert len(fig.legends) == 1 and _outside(fig, fig.legends[0]) and not any(ax.get_legend() for ax in fig.axes)
    for ax in fig.axes:  # Wired and Wireless (every slot's 44 B) in every panel
        refs = [ln for ln in ax.get_lines() if ln.get_color() in ("k", "#8c8c8c")]
        assert len(refs) == 2 and all(np.allclose(ln.get_ydata(), 44.0) for ln in refs)
    fs = fig.axes[2]
    fs_bytes = trace["bytes"][names.index("fs")]
    assert f"FS: {int((fs_bytes > 0).sum())} packets, {int(fs_bytes.sum())} B" in fs.get_title(loc="left")
    for key in ("e_q", "e_dq"):
        fig = error_panels_fig(trace, key, t.variants)
        assert len(fig.axes) == 2 * len(want)  # per family: the log-scale error and the linear increase below
        tops, lows = fig.axes[0::2], fig.axes[1::2]
        assert [ax.get_title(loc="left") for ax in tops] == want
        assert all(ax.get_yscale() == "log" for ax in tops) and all(ax.get_yscale() == "linear" for ax in lows)
        assert len(fig.legends) == 1 and _outside(fig, fig.legends[0])
        for ax in tops:
            colours = [ln.get_color() for ln in ax.get_lines()]
            assert colours[:2] == ["k", "#8c8c8c"] and len(colours) == 3  # Wired, Wireless, the family's one
        # the increase rows keep their own scale: FS's small increase is not flattened by FS&PPDQN's large one
        e = trace[key]
        wl = e[names.index("wireless")]
        fs_inc = lows[2].get_lines()[-1].get_ydata()  # FS's rolling mean, in percentage points of the error
        # the centred rolling mean over ROLL_S of 100 x (FS's error - Wireless's) slot by slot, shorter at the ends
        diff = 100 * (e[names.index("fs")] - wl)
        t_s = trace["t_s"]
        w = max(1, min(len(t_s) // 5, round(ROLL_S / float(t_s[1] - t_s[0]))))
        want_inc = [diff[max(0, i - w // 2):i - w // 2 + w].mean() for i in range(len(diff))]
        assert fs_inc == pytest.approx(want_inc, rel=1e-9, abs=1e-12)
        # not one scale for every family: FS's panel is not joined to FS&PPDQN's, and its top is its own data's
        assert not lows[2].get_shared_y_axes().joined(lows[2], lows[0])
        own = max(float(np.max(ln.get_ydata())) for ln in lows[2].get_lines())
        low_end = min(float(np.min(ln.get_ydata())) for ln in lows[2].get_lines())
        assert own <= lows[2].get_ylim()[1] <= own + 0.06 * (own - low_end)  # matplotlib's 5 % margin


# --- readable labels, the rows behind each figure, the per-episode page -------------------------------------------

def test_no_two_labels_of_any_report_figure_overlap(tiny_sweep, tmp_path, monkeypatch):
    """Every figure the fixture's report draws, checked as it is saved (after :func:`tidy_labels`): no two drawn
    text labels share pixels; and the headline labels every policy's mean."""
    run, _ = tiny_sweep
    checked = []
    save = report._png_uri

    def check(fig):
        checked.append(overlapping_labels(fig))
        return save(fig)

    monkeypatch.setattr(report, "_png_uri", check)
    page = report.render(load_results(run), run, tmp_path, report.Downloads())
    assert len(checked) == page.count("<img ") == 10
    assert checked == [[]] * 10
    # the headline figure built alone: its labels placed by headline_fig itself, none left off for want of room
    variants = load_results(run).tasks["push_pull"].variants
    fig = headline_fig(variants)
    assert overlapping_labels(fig) == [] and report.hidden_labels(fig) == []
    for ax in fig.axes:  # every policy's mean named once per panel, the strict bound named on its line
        mine = [t.get_text() for t in report.drawn_texts(fig) if t.get_gid() == "label" and t.axes is ax]
        names = sorted(n for t in mine if t != "strict" for n in t.replace(",\n", ", ").split(", "))
        assert names == sorted(report.label(v) for v in variants) and mine.count("strict") == 1


def test_tidy_labels_moves_or_hides_labels_on_one_point():
    plt = report._plt()
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0.0, 1.0], [0.0, 1.0], "o")
    xy = (0.5, 0.5)
    places = around(xy)
    anns = [ax.annotate(text, xy, xytext=places[0][1], textcoords="offset points", ha=places[0][2],
                        va=places[0][3]) for text in ("first label", "second label")]
    assert overlapping_labels(fig) == [("first label", "second label")]  # drawn where they were made: on each other
    assert tidy_labels(fig, [(a, places) for a in anns]) == []
    assert overlapping_labels(fig) == []
    assert anns[0].xyann == places[0][1]  # the first keeps the best place, the second is moved and still shown
    assert anns[1].xyann != places[0][1] and anns[1].get_visible()
    plt.close(fig)
    # more labels than the places around the point: those left without one are hidden, and named
    fig, ax = plt.subplots(figsize=(2.5, 1.6))
    ax.plot([0.0, 1.0], [0.0, 1.0], "o")
    anns = [ax.annotate(f"a long label number {k}", xy, xytext=places[0][1], textcoords="offset points")
            for k in range(12)]
    hidden = tidy_labels(fig, [(a, places) for a in anns])
    assert overlapping_labels(fig) == []
    assert hidden and hidden == [a.get_text() for a in anns if not a.get_visible()]
    assert anns[0].get_visible() and len(hidden) < len(anns)
    plt.close(fig)


def test_every_figure_links_the_rows_it_draws(tiny_sweep):
    run, rep = tiny_sweep
    page = (rep / "index.html").read_text()
    figures = re.findall(r"<figure[^>]*>.*?</figure>", page, re.S)
    assert len(figures) == 10
    linked = []
    for f in figures:
        hrefs = re.findall(r'<p class="download"><a href="([^"]+)" download>', f)
        assert len(hrefs) == 1, f[-300:]
        path = rep / urllib.parse.unquote(hrefs[0])
        assert path.parent == rep / "figure-data" and path.is_file(), hrefs[0]
        linked.append(path.name)
    assert sorted(set(linked)) == sorted(p.name for p in (rep / "figure-data").iterdir())  # none unlinked
    head = next(f for f in figures if f.startswith('<figure id="headline-push_pull"'))
    assert 'href="figure-data/headline-push_pull.csv"' in head
    # the headline's rows: every held-out run of every variant, with the store's own numbers (percentage points)
    # and the run's verdict under its policy's constraint, judged here from the raw store
    raw = json.loads((run / "results.json").read_text())["tasks"]["push_pull"]["variants"]
    with (rep / "figure-data" / "headline-push_pull.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    want = [(v, r) for v, s in raw.items() for r in s["per_seed"]]
    assert len(rows) == len(want) == 12
    for row, (v, r) in zip(rows, want, strict=True):
        assert (row["task"], row["variant"], row["episode"]) == ("push_pull", v, r["episode"])
        assert int(row["channel_seed"]) == r["seed"] and row["train_seed"] == str(r.get("train_seed", ""))
        for k in ("load_reduction_pct", "angle_error_increase_pct", "velocity_error_increase_pct"):
            assert float(row[k]) == r[k]
        c = raw[v].get("constraint")
        met = "" if c is None else str(r["angle_error_increase_pct"] <= c["angle_pct"]
                                      and r["velocity_error_increase_pct"] <= c["velocity_pct"])
        assert row["met"] == met
    assert {row["met"] for row in rows} == {"", "True", "False"}  # the fixture has all three kinds
    # the time plots' rows: one per slot, each variant's bytes as the trace has them
    store = ResultsStore.load(run / "results.json")
    with np.load(run / store.tasks["push_pull"].trace.file) as z:
        t_s, names, sent = z["t_s"], [str(v) for v in z["variants"]], z["bytes"]
    with (rep / "figure-data" / "trace-push_pull.csv").open(newline="") as f:
        trows = list(csv.DictReader(f))
    assert [float(x["t_s"]) for x in trows] == t_s.tolist()
    assert [float(x["fs:bytes"]) for x in trows] == sent[names.index("fs")].tolist()


def _episode_cells(text):
    """(task, episode, variant) -> metric -> the cell's text, from episodes.html."""
    out = {}
    for attrs, row in re.findall(r"<tr (data-task=[^>]*)>(.*?)</tr>", text, re.S):
        a = dict(re.findall(r'data-(\w+)="([^"]*)"', attrs))
        out[(html.unescape(a["task"]), html.unescape(a["episode"]), html.unescape(a["variant"]))] = {
            m: html.unescape(v) for m, v in re.findall(r'<td data-metric="(\w+)">([^<]*)</td>', row)}
    return out


def _signed_pp(x):
    return f"{x + 0.0:+.5f} pp".replace("-", "−")


def _check_episodes(rep, runs):
    """episodes.html and episodes.csv against the per-run table ``runs`` grouped here by pandas."""
    import pandas as pd  # noqa: PLC0415 - heavy; only these checks need it

    incs = ["angle_error_increase_pct", "velocity_error_increase_pct"]
    runs = runs.assign(met01=runs["met"].map({True: 1.0, False: 0.0, "True": 1.0, "False": 0.0}).astype(float))
    g = runs.groupby(["task", "episode", "variant"], sort=False)
    want = g[["load_reduction_pct", *incs, "met01"]].mean().join(g.size().rename("runs")).join(
        g["channel_seed"].nunique().rename("channel_seeds")).join(g["train_seed"].nunique().rename("train_seeds"))
    cells = _episode_cells((rep / "episodes.html").read_text())
    assert set(cells) == set(want.index) and len(cells) == 5
    got = pd.read_csv(rep / "episodes.csv", dtype={"task": str, "episode": str, "variant": str})
    assert len(got) == len(want)
    for _, row in got.iterrows():
        w = want.loc[(row["task"], row["episode"], row["variant"])]
        for k in ("load_reduction_pct", *incs):
            assert row[k] == pytest.approx(w[k], rel=1e-12, abs=1e-15)
        assert (row["runs"], row["channel_seeds"], row["train_seeds"]) == (w["runs"], w["channel_seeds"],
                                                                           w["train_seeds"])
        assert (pd.isna(row["met_share"]) and pd.isna(w["met01"])) or row["met_share"] == pytest.approx(w["met01"])
        c = cells[(row["task"], row["episode"], row["variant"])]
        assert c["load_reduction_pct"] == f"{w['load_reduction_pct']:.2f} %"
        assert [c[k] for k in incs] == [_signed_pp(w[k]) for k in incs]
        assert c["runs"] == str(int(w["runs"])) and c["met_share"] == ("" if pd.isna(w["met01"]) else
                                                                  f"{100 * w['met01']:.0f} %")
    return want


def test_episodes_page_means_are_the_runs_tables(tiny_sweep, tmp_path):
    import pandas as pd  # noqa: PLC0415 - heavy; only this test needs it

    run, rep = tiny_sweep
    want = _check_episodes(rep, pd.read_parquet(run / "runs.parquet"))
    ppdqn = want.loc[("push_pull", "push_pull_seed16.mcap", "fs_ppdqn_sc")]
    assert (ppdqn["runs"], ppdqn["train_seeds"], ppdqn["channel_seeds"]) == (4, 2, 2)
    assert 'href="episodes.html"' in (rep / "index.html").read_text()
    assert "from runs.parquet" in (rep / "index.html").read_text()
    # without runs.parquet the page is runs.csv's, with the same means
    copy_dir = tmp_path / "run"
    shutil.copytree(run, copy_dir)
    (copy_dir / "runs.parquet").unlink()
    write_report(copy_dir, tmp_path / "rep-csv")
    assert "from runs.csv" in (tmp_path / "rep-csv" / "index.html").read_text()
    _check_episodes(tmp_path / "rep-csv", pd.read_csv(run / "runs.csv", dtype={"episode": str}))
    # with neither, the page says so and the report is whole
    (copy_dir / "runs.csv").unlink()
    index = write_report(copy_dir, tmp_path / "rep-none")
    page = index.read_text()
    episodes = (tmp_path / "rep-none" / "episodes.html").read_text()
    assert '<p class="missing" id="no-runs">' in episodes and "neither runs.parquet nor runs.csv" in episodes
    assert "<tr data-task" not in episodes and not (tmp_path / "rep-none" / "episodes.csv").exists()
    assert 'href="episodes.html"' in page and "no per-run table in this run" in page
    assert page.count("<img ") == 10 and 'id="table-push_pull"' in page
    assert "runs.parquet" not in re.findall(r'<section id="files">.*?</section>', page, re.S)[0]


def test_report_escapes_and_says_what_is_missing(tiny_sweep, tmp_path):
    run, _ = tiny_sweep
    bad = tmp_path / "<script>alert(1)</script>"
    shutil.copytree(run, bad)
    res = json.loads((bad / "results.json").read_text())
    res["config"]["constraints"].append({"name": "relaxed", "angle_pct": 0.02, "velocity_pct": 0.05})
    res["tasks"]["push_pull"]["logs"] = ["/data/<script>x</script>.mcap"]
    res["tasks"]["pick_toss"] = {"error": "dataset has no episodes of task '<b>pick_toss</b>'"}
    res["failed"] = {"pick_toss": res["tasks"]["pick_toss"]["error"]}
    (bad / "results.json").write_text(json.dumps(res))
    for f in (bad / "stages").glob("trace_*.npz"):
        f.unlink()
    index = write_report(bad, tmp_path / "rep")
    page = index.read_text()
    assert "<script" not in page and "<b>" not in page
    # text escaped; hrefs percent-encoded (the log's link was its escaped path)
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "/data/%3Cscript%3Ex%3C/script%3E.mcap" in page
    assert "No evaluated policy for constraint relaxed" in page
    assert "This task did not run: dataset has no episodes of task &#x27;&lt;b&gt;pick_toss&lt;/b&gt;&#x27;" in page
    assert "No per-slot trace in this results store" in page


def test_report_command_errors(tmp_path):
    r = CliRunner().invoke(main, ["report", str(tmp_path / "none")])
    assert r.exit_code == 1 and "does not exist" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["report", str(tmp_path)])
    assert r.exit_code == 1 and "has no results.json" in r.output
    (tmp_path / "results.json").write_text("{not json")
    r = CliRunner().invoke(main, ["report", str(tmp_path)])
    assert r.exit_code == 1 and "is not valid JSON" in r.output
    (tmp_path / "results.json").write_text('{"format_version": 7, "tasks": {}}')
    r = CliRunner().invoke(main, ["report", str(tmp_path)])
    assert r.exit_code == 1 and "format version 1" in r.output


# --- a real browser -------------------------------------------------------------------------------------------

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]
PROBE = """<script>
window.__errs = [];
window.addEventListener('error', e => window.__errs.push(String(e.message || (e.target && e.target.src) || e)), true);
const __ce = console.error; console.error = (...a) => { window.__errs.push(a.join(' ')); __ce(...a); };
window.addEventListener('load', () => {
  const imgs = Array.from(document.images);
  const bad = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt);
  const pre = document.createElement('pre'); pre.id = 'probe';
  pre.textContent = JSON.stringify({images: imgs.length, bad: bad, errors: window.__errs});
  document.body.appendChild(pre);
});
</script>"""


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is not installed; the README's set-up (and .ci/run) install Debian's chromium")
    return exe


def browse(args, url, profile: Path) -> subprocess.CompletedProcess:
    return subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--enable-logging=stderr",
                           "--v=0", *args, url], capture_output=True, text=True, timeout=180, check=False)


def test_report_in_headless_chromium(tiny_sweep, tmp_path):
    run, rep = tiny_sweep
    res = json.loads((run / "results.json").read_text())
    # The page itself has no script; a probe is added to a copy to count loaded images and errors.
    probed = rep / "probed.html"
    probed.write_text((rep / "index.html").read_text().replace("<head>", "<head>" + PROBE, 1))
    r = browse(["--dump-dom", "--virtual-time-budget=10000"], probed.as_uri(), tmp_path / "p1")
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'<pre id="probe">(.*?)</pre>', r.stdout, re.S)
    assert m, r.stdout[-2000:]
    probe = json.loads(html.unescape(m.group(1)))
    assert probe == {"images": 10, "bad": [], "errors": []}
    assert not [ln for ln in r.stderr.splitlines() if "CONSOLE" in ln and ("ERROR" in ln or "Uncaught" in ln)]
    cells = Cells()
    cells.feed(r.stdout)  # the DOM as the browser built it
    v = res["tasks"]["push_pull"]["variants"]
    for var in ("wireless", "fs", "fs_ppdqn_sc"):
        assert cells.cells[("table-push_pull", var, "load_reduction_pct")].startswith(
            f"{v[var]['load_reduction_pct']:.2f}")

    shot = tmp_path / "shot.png"
    r = browse([f"--screenshot={shot}", "--window-size=1280,900", "--hide-scrollbars"], (rep / "index.html").as_uri(),
               tmp_path / "p2")
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    import matplotlib.image as mpimg  # noqa: PLC0415 - heavy (matplotlib); only this test needs it

    img = mpimg.imread(shot)[..., :3]
    assert img.shape[:2] == (900, 1280)
    colours = np.unique((img.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert img.std() > 0.05 and len(colours) > 20  # text, tables and figures, not a blank page
    assert (img.mean(axis=2) < 0.5).mean() > 0.005  # some dark pixels: text was drawn


def test_signed_cells():
    assert _load_txt(92.0234) == "−92.02 %" and _load_txt(0.0) == "+0.00 %" and _load_txt(-1.5) == "+1.50 %"
    assert _inc_txt(0.0043) == "+0.00430 pp" and _inc_txt(-0.0003) == "−0.00030 pp" and _inc_txt(-0.0) == "+0.00000 pp"


def test_report_markdown_names_command_revision_and_machine(tiny_sweep):
    run, _ = tiny_sweep
    r = CliRunner().invoke(main, ["report", str(run), "--markdown"])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    store = json.loads((run / "results.json").read_text())
    prov = store["provenance"]
    assert lines[0].startswith("<!-- generated by `gsc-replay report")
    assert f"made by `{prov['command']}`" in lines[1] and f"revision `{prov['git_revision']}`" in lines[1]
    assert prov["command"].startswith("gsc-replay sweep") and f"{prov['machine']['cores']} cores" in lines[1]
    # the headline row of the one learned cell: its load reduction and per-seed values from the store
    v = store["tasks"]["push_pull"]["variants"]["fs_ppdqn_sc"]
    row = next(x for x in lines if x.startswith("| push_pull | strict |"))
    assert f"{v['load_reduction_pct']:.1f}" in row and "61.3" in row  # the paper's push_pull SC figure
    assert ", ".join(f"{s['mean']['load_reduction_pct']:.1f}" for s in v["train_seeds"]) in row
    assert "| FS&PPDQN(SC) |" in r.output  # and the per-task comparison table


@pytest.mark.results
def test_headline_says_where_fs_alone_already_breaks_the_constraint():
    """The headline's FS-alone column and its notes, against the committed default store: the share of FS's
    own test runs whose increases are within the allowance, counted here from the per-run records directly."""
    path = REPO / "reports" / "sweep-default" / "results.json"
    store = ResultsStore.load(path)
    raw = json.loads(path.read_text())
    text = headline_table(store)
    for task, t in raw["tasks"].items():
        recs = t["variants"]["fs"]["per_seed"]
        for name in ("strict", "relaxed"):
            c = CONSTRAINTS[name]
            share = sum(r["angle_error_increase_pct"] <= c.angle_pct and
                        r["velocity_error_increase_pct"] <= c.velocity_pct for r in recs) / len(recs)
            row = next(x for x in text.splitlines() if x.startswith(f"| {task} | {name} |"))
            assert row.split(" | ")[5] == f"{100 * share:.0f}"  # the "FS alone met (%)" column
            seeds = t["variants"][f"fs_ppdqn_{'sc' if name == 'strict' else 'rc'}"]["train_seeds"]
            short = sum(sd["constraint_met_fraction"] < 0.95 for sd in seeds)
            note = next((x for x in text.splitlines() if x.startswith(f"- {task}, {name}:")), None)
            assert (note is None) == (short == 0)
            if note is not None:
                assert note.startswith(f"- {task}, {name}: {short} of {len(seeds)} seeds below 95 %")
                assert ("starts from a constraint already broken" in note) == (share < 0.95)
                if share >= 0.95:  # the policies' own shortfall: what each short seed's selection saw
                    by_stage = {r["stage"]: r["selection"] for r in t["training"].values()}
                    for sd in seeds:
                        said = f"seed {sd['train_seed']} (met on {100 * sd['constraint_met_fraction']:.0f} % of test"
                        assert (said in note) == (sd["constraint_met_fraction"] < 0.95)
                        if said in note:
                            part = note.split(said, 1)[1].split("; seed ", 1)[0]
                            sel = by_stage[sd["stage"]]
                            assert ("no snapshot passed" in part) == (not sel["any_feasible"])
    # every cell of the store is in the headline (checked above row by row)
    rows = [x for x in text.splitlines() for task in raw["tasks"] if x.startswith(f"| {task} | ")]
    assert len(rows) == 2 * len(raw["tasks"])
    # the policies' own shortfall, on a copy of the store in which every push_pull relaxed seed met its constraint
    # on every test run but seed 0, on 70 % of them, whose selection found no snapshot within the margin
    raw2 = copy.deepcopy(raw)
    rc = raw2["tasks"]["push_pull"]["variants"]["fs_ppdqn_rc"]
    n = len(rc["train_seeds"])
    rc["seeds_meeting"] = (n - 1) / n
    for sd in rc["train_seeds"]:
        sd["constraint_met_fraction"], sd["meets"] = 1.0, True
    sd0 = rc["train_seeds"][0]
    sd0["constraint_met_fraction"], sd0["meets"] = 0.7, False
    for r in raw2["tasks"]["push_pull"]["training"].values():
        if r["stage"] == sd0["stage"]:
            r["selection"]["any_feasible"] = False
    text2 = headline_table(ResultsStore.from_json(raw2))
    assert f"- push_pull, relaxed: 1 of {n} seeds below 95 %" in text2
    assert "seed 0 (met on 70 % of test runs): no snapshot passed" in text2


# --- paths and traces from a results file are not trusted --------------------------------------------------------

def _store_dir(tmp_path, trace_file="stages/trace_pick_place.npz", logs=()):
    run = tmp_path / "run"
    (run / "stages").mkdir(parents=True)
    task = TaskResult(variants=SUMMARIES, training={}, trace=TraceRef(trace_file, "e.mcap", 0), logs=list(logs),
                      train_episodes=[], eval_episodes=[], disjoint_episodes=True)
    store = ResultsStore(config={}, provenance={}, wall_s={}, tasks={"pick_place": task})
    (run / "results.json").write_text(json.dumps(store.to_json()))
    return run


def test_a_trace_path_outside_the_run_directory_is_refused(tmp_path):
    secret = tmp_path / "secret.npz"
    np.savez(secret, t_s=np.zeros(3))
    for file in ("../secret.npz", str(secret), "stages/../../secret.npz"):
        run = _store_dir(tmp_path / file.replace("/", "_"), trace_file=file)
        r = CliRunner().invoke(main, ["report", str(run), "--out", str(tmp_path / "rep")])
        assert r.exit_code == 1, r.output
        assert r.stderr == (f"error: {run / 'results.json'}: tasks.pick_place: trace.file {file!r} lies outside the "
                            f"run directory {run}; a results store names its traces relative to it "
                            "(stages/trace_TASK.npz)\n")
        assert not (tmp_path / "rep" / "tables.md").exists()  # no tables left without their page


def test_a_fifo_or_garbage_as_trace_is_refused_at_once(tmp_path):
    import os  # noqa: PLC0415
    import time  # noqa: PLC0415

    run = _store_dir(tmp_path)
    os.mkfifo(run / "stages" / "trace_pick_place.npz")
    t0 = time.monotonic()
    r = CliRunner().invoke(main, ["report", str(run), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 1 and time.monotonic() - t0 < 10
    assert r.stderr.endswith("trace.file 'stages/trace_pick_place.npz' is not a regular file\n")
    (run / "stages" / "trace_pick_place.npz").unlink()
    cases = {
        b"garbage": "not a readable trace (",
        None: "the trace has no array 'e_q'",
    }
    for content, message in cases.items():
        f = run / "stages" / "trace_pick_place.npz"
        if content is None:
            np.savez(f, t_s=np.zeros(4), variants=np.array(["wired"]), bytes=np.zeros((1, 4)))
        else:
            f.write_bytes(content)
        r = CliRunner().invoke(main, ["report", str(run), "--out", str(tmp_path / "rep")])
        assert r.exit_code == 1 and len(r.stderr.splitlines()) == 1 and message in r.stderr, r.stderr
        assert r.stderr.startswith(f"error: {f}: ")
    np.savez(f, t_s=np.zeros(4), variants=np.array(["wired"]), bytes=np.zeros((1, 4)), e_q=np.zeros((2, 4)),
             e_dq=np.zeros((1, 4)))
    r = CliRunner().invoke(main, ["report", str(run), "--out", str(tmp_path / "rep")])
    assert r.stderr == (f"error: {f}: array 'e_q' has shape (2, 4) (float64); expected (1, 4) numbers "
                        "(variants x slots)\n")
    assert not (tmp_path / "rep" / "tables.md").exists()


def test_a_javascript_url_in_a_log_link_is_a_file_name(tmp_path, monkeypatch):
    """Before: with the report in the working directory, href="javascript:alert(document.domain)"."""
    monkeypatch.chdir(tmp_path)
    run = _store_dir(tmp_path, logs=["javascript:alert(document.domain)", "data:text/html,<script>x</script>"])
    index = write_report(run, tmp_path)
    hrefs = re.findall(r'href="([^"]*)"', index.read_text())
    assert hrefs and not [h for h in hrefs if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", h)], hrefs
    assert "javascript%3Aalert%28document.domain%29" in hrefs
