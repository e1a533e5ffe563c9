"""The HTML report: golden tables, escaping, missing parts, and a real headless Chromium rendering a tiny sweep."""

from __future__ import annotations

import copy
import html
import json
import re
import shutil
import subprocess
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
)
from gsc_replay.study.report import (
    FAMILY_LABELS,
    _inc_txt,
    _load_txt,
    error_panels_fig,
    headline_fig,
    load_panels_fig,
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
        self.cells, self.imgs, self.scripts = {}, [], 0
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
    # headline (load against error), load/time, two error plots, phases, training (two seeds), Pareto, distance:
    # nine inline PNGs
    assert len(p.imgs) == 9 and all(s.startswith("data:image/png;base64,") for s in p.imgs)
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
    assert t["test"]["episodes"] == ["push_pull_seed12.mcap"]  # the test split (validation is neither)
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
        assert s["interval"] == "across 2 training seeds (t with 1 dof)"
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
    # the load reduction of FS&PPDQN's runs, and their increases in percent of the Wireless twin's on the same run
    ys = sorted(y for c in runs for _, y in c.get_offsets())
    assert ys == pytest.approx(sorted(r["load_reduction_pct"] for s in variants.values() for r in s.per_seed))
    # the strict constraint (absolute), converted with the Wireless twin's mean error, dashed in both panels
    wl = variants["wireless"].mean
    for ax, pct, err in ((a_ax, 0.002, wl["mean_angle_error"]), (v_ax, 0.005, wl["mean_velocity_error"])):
        dashed = [ln.get_xdata()[0] for ln in ax.get_lines() if ln.get_linestyle() == "--"]
        assert dashed == pytest.approx([pct / err])
        assert ax.get_xlim()[0] < pct / err < ax.get_xlim()[1]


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
    assert "580 packets" in fs.get_title(loc="left")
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
        fs_inc = lows[2].get_lines()[-1].get_ydata()  # FS's rolling mean, in percent of Wireless's mean error
        # (its average differs from the run's by the shorter windows at both ends: within 15 %)
        assert fs_inc.mean() == pytest.approx(100 * (e[names.index("fs")] - wl).mean() / wl.mean(), rel=0.15)
        # not one scale for every family: FS's panel is not joined to FS&PPDQN's, and its top is its own data's
        assert not lows[2].get_shared_y_axes().joined(lows[2], lows[0])
        own = max(float(np.max(ln.get_ydata())) for ln in lows[2].get_lines())
        low_end = min(float(np.min(ln.get_ydata())) for ln in lows[2].get_lines())
        assert own <= lows[2].get_ylim()[1] <= own + 0.06 * (own - low_end)  # matplotlib's 5 % margin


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
    assert probe == {"images": 9, "bad": [], "errors": []}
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
    assert _inc_txt(0.0043) == "+0.00430 %" and _inc_txt(-0.0003) == "−0.00030 %"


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
    assert "- push_pull, relaxed:" not in text  # every seed within (at 0f28547 seeds 0 and 1 were not)
    # the policies' own shortfall, on a copy of the store in which push_pull relaxed seed 0 met its constraint on
    # 70 % of the test runs and its selection found no snapshot within the margin (the store of 0f28547's case)
    raw2 = copy.deepcopy(raw)
    rc = raw2["tasks"]["push_pull"]["variants"]["fs_ppdqn_rc"]
    rc["seeds_meeting"] = 2 / 3
    sd0 = rc["train_seeds"][0]
    sd0["constraint_met_fraction"], sd0["meets"] = 0.7, False
    for r in raw2["tasks"]["push_pull"]["training"].values():
        if r["stage"] == sd0["stage"]:
            r["selection"]["any_feasible"] = False
    text2 = headline_table(ResultsStore.from_json(raw2))
    assert "- push_pull, relaxed: 1 of 3 seeds below 95 %" in text2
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
