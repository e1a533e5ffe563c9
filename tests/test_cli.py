"""The command line: one vocabulary (seed sets, constraints, --train-seed, --config), one-line errors, exit codes
(0 ok, 1 error, 2 usage, 3 failed), and the record/inspect/dataset commands on small inputs."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result

from gsc_replay.cli import main
from gsc_replay.errors import GscError
from gsc_replay.logs.dataset import sha256_file
from gsc_replay.policies.ppdqn import PPDQNConfig
from gsc_replay.replay import ReplayConfig
from gsc_replay.results import CONSTRAINTS, parse_constraint
from gsc_replay.sim.channel import ChannelConfig
from gsc_replay.sim.twin import TwinConfig
from gsc_replay.study import replay_io, sweep, training
from gsc_replay.study.sweep import SweepConfig
from tests.conftest import DEFAULT_DATASET


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line_error(result: Result, code: int = 1) -> str:
    """The one line ``error: ...`` a failed command prints (usage errors too, exit 2)."""
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_inspect_text_and_json(synthetic_log):
    path, ep = synthetic_log
    r = run("inspect", path)
    assert r.exit_code == 0, r.output
    assert "/joint_states" in r.output and "1000.0" in r.output and "phases:" in r.output
    r = run("inspect", path, "--json")
    s = json.loads(r.output)
    assert s["topics"]["/joint_states"]["count"] == ep.n_slots


def test_inspect_bad_inputs(tmp_path, synthetic_log):
    (tmp_path / "a.txt").write_text("not a log")
    assert "not an MCAP file" in one_line_error(run("inspect", tmp_path / "a.txt"))
    assert "no such file" in one_line_error(run("inspect", tmp_path / "none.mcap"))
    path, _ = synthetic_log
    assert "no topic /js" in one_line_error(run("inspect", path, "--joint-topic", "/js"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    r = run("inspect", cut)
    assert r.exit_code == 3 and "WARNING" in r.output and "readable:" in r.output and "Traceback" not in r.output


def test_record_bad_inputs(tmp_path):
    assert "Invalid value for '--task'" in one_line_error(run("record", "--task", "stack"), code=2)
    assert "bad seed -1" in one_line_error(run("record", "--task", "pick_place", "--seed", -1), code=2)
    assert "not a valid integer" in one_line_error(run("record", "--task", "pick_place", "--seed", "x"), code=2)
    existing = tmp_path / "e.mcap"
    existing.write_bytes(b"keep")
    assert "exists; pass --force" in one_line_error(run("record", "--task", "pick_place", "--out", existing))
    assert existing.read_bytes() == b"keep"


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_record_unwritable_directory(tmp_path):  # pragma: no cover - CI runs as root
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    assert "not writable" in one_line_error(run("record", "--task", "pick_place", "--out", ro / "x.mcap"))


def test_record_output_under_a_file_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("x")
    msg = one_line_error(run("record", "--task", "pick_place", "--out", tmp_path / "file" / "x.mcap"))
    assert "cannot create output directory" in msg


def test_record_writes_a_successful_episode(tmp_path):
    pytest.importorskip("pybullet")
    out = tmp_path / "pp.mcap"
    r = run("record", "--task", "pick_place", "--seed", 1, "--out", out)
    assert r.exit_code == 0, r.output
    assert "task succeeded" in r.output and out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["pp.mcap"]  # no temporary left behind
    s = json.loads(run("inspect", out, "--json").output)
    # a real Franka's state stream misses samples: fewer JointState messages than slots
    missing = int(s["episode"]["joint_states_missing"])
    assert s["episode"]["seed"] == "1" and missing > 0
    assert s["topics"]["/joint_states"]["count"] == int(s["episode"]["n_slots"]) - missing


def test_dataset_bad_seeds_and_tasks(tmp_path):
    assert "bad seed set '4-1'" in one_line_error(run("dataset", "build", "--out", tmp_path, "--seeds", "4-1"), code=2)
    assert "unknown task 'x'" in one_line_error(run("dataset", "build", "--out", tmp_path, "--tasks", "x"), code=2)
    assert "has no manifest.json" in one_line_error(run("dataset", "verify", tmp_path))


# ---------------------------------------------------------------------------------------------- one vocabulary
# The library calls are replaced by a recorder of their arguments that stops the command with a library error
# (exit 1), so every test sees exactly what the flags (and config files) became.

class Stop(GscError):
    pass


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    from gsc_replay.recorders import build  # noqa: PLC0415 - imports PyBullet (the sim extra); only this fixture needs it

    got: dict[str, Any] = {}

    def fake(name: str) -> Any:
        def call(*args: Any, **kwargs: Any) -> None:
            got[name] = (args, kwargs)
            raise Stop(f"stopped in {name}")
        return call

    monkeypatch.setattr(sweep, "run_sweep", fake("sweep"))
    monkeypatch.setattr(training, "run_train", fake("train"))
    monkeypatch.setattr(replay_io, "run_replay_command", fake("replay"))
    monkeypatch.setattr(build, "build_dataset", fake("build"))
    return got


def stopped(result: Result) -> None:
    assert "stopped in" in one_line_error(result, code=1)


def sweep_cfg(captured: dict[str, Any], *args: object) -> Any:
    stopped(run("sweep", *args))
    return captured["sweep"][0][0]


def train_call(captured: dict[str, Any], *args: object) -> tuple[Any, ...]:
    stopped(run("train", "--task", "push_pull", *args))
    return captured["train"][0]


@pytest.mark.parametrize(("spec", "seeds"),
                         [("0-2", [0, 1, 2]), ("0,3,7", [0, 3, 7]), ("5", [5]), ("7,1-2,7", [1, 2, 7])])
def test_seeds_is_a_seed_set_in_replay_and_dataset_build(captured: dict[str, Any], tmp_path: Path, spec: str,
                                                         seeds: list[int]) -> None:
    stopped(run("replay", DEFAULT_DATASET / "push_pull_seed0.mcap", "--seeds", spec))
    assert captured["replay"][0][2] == seeds
    stopped(run("dataset", "build", "--out", tmp_path, "--tasks", "push_pull", "--seeds", spec))
    assert captured["build"][0][1:3] == (["push_pull"], seeds)


def test_replay_default_seeds_are_0_to_19(captured: dict[str, Any]) -> None:
    stopped(run("replay", DEFAULT_DATASET / "push_pull_seed0.mcap"))
    assert captured["replay"][0][2] == list(range(20))


@pytest.mark.parametrize("bad", ["4-1", "x", "-2", "1,,2", "0-99999999", "0-4294967296"])
def test_bad_seed_sets_are_usage_errors(captured: dict[str, Any], tmp_path: Path, bad: str) -> None:
    for args in (("replay", DEFAULT_DATASET / "push_pull_seed0.mcap"), ("dataset", "build", "--out", tmp_path)):
        msg = one_line_error(run(*args, "--seeds", bad), code=2)
        assert "Invalid value for '--seeds'" in msg and repr(bad) in msg
    assert not captured
    assert "names 100000000 seeds; at most 10000" in one_line_error(
        run("replay", DEFAULT_DATASET / "push_pull_seed0.mcap", "--seeds", "0-99999999"), code=2)


def test_one_constraint_syntax_in_train_and_sweep(captured: dict[str, Any]) -> None:
    c = train_call(captured, "--constraint", "0.01:0.02")[1]
    assert (c.name, c.angle_pct, c.velocity_pct) == ("custom(0.01,0.02)", 0.01, 0.02)
    assert train_call(captured, "--constraint", "relaxed")[1].angle_pct == 0.02
    cfg = sweep_cfg(captured, "--constraints", "strict, 0.01:0.02,relaxed")
    assert [(x.name, x.angle_pct, x.velocity_pct) for x in cfg.constraints] == [
        ("strict", 0.002, 0.005), ("custom(0.01,0.02)", 0.01, 0.02), ("relaxed", 0.02, 0.05)]
    for cmd, opt in ((("train", "--task", "push_pull"), "--constraint"), (("sweep",), "--constraints")):
        for bad in ("tight", "0.01,0.02", "-1:2", "1:2:3"):
            msg = one_line_error(run(*cmd, opt, bad), code=2)
            assert (f"Invalid value for '{opt}'" in msg and "ANGLE_PCT:VELOCITY_PCT" in msg) or "positive" in msg


def test_train_seed_and_ppdqn_options_in_train_and_sweep(captured: dict[str, Any]) -> None:
    args = ("--train-seed", 3, "--episodes", 2, "--parallel", 1, "--lr", 0.001, "--lagrangian", "integral",
            "--state", "paper")
    want = {"seed": 3, "episodes": 2, "parallel": 1, "lr": 0.001, "lagrangian": "integral", "state": "paper"}
    p_train = train_call(captured, *args)[4]
    p_sweep = sweep_cfg(captured, *args).ppdqn
    for p in (p_train, p_sweep):
        assert {k: getattr(p, k) for k in want} == want
    assert "No such option '--seed'" in one_line_error(run("train", "--task", "push_pull", "--seed", 3), code=2)


def test_train_takes_the_channel_and_twin_options(captured: dict[str, Any]) -> None:
    args = ("--distance-m", 80, "--channel-model", "gilbert_elliott", "--ack-loss", 0.1, "--header-bytes", 8,
            "--mass-error", 0.1, "--fit-window-s", 0.02, "--predictor", "hold")
    r_train = train_call(captured, *args)[5]
    r_sweep = sweep_cfg(captured, *args).replay
    stopped(run("replay", DEFAULT_DATASET / "push_pull_seed0.mcap", *args))
    r_replay = captured["replay"][0][3]
    for r in (r_train, r_sweep, r_replay):
        assert (r.channel.distance_m, r.channel.model, r.channel.ack_loss, r.header_bytes) == (80, "gilbert_elliott",
                                                                                             0.1, 8)
        assert (r.twin.mass_error, r.twin.fit_window_s, r.twin.predictor) == (0.1, 0.02, "hold")
    assert r_train == r_sweep == r_replay


@pytest.mark.parametrize("args", [("record",), ("train",), ("record", "--task", "pick_place", "--bogus"),
                                  ("inspect",), ("replay", "x.mcap", "--seed-base", 3), ("sweep", "--eval-seeds", 0),
                                  ("sweep", "--jobs", "many"), ("dataset", "build", "--seeds"), ("report",),
                                  ("dataset", "verify", "--nope"), ("nocommand",)])
def test_click_usage_errors_are_one_line_and_exit_2(args: tuple[object, ...]) -> None:
    one_line_error(run(*args), code=2)


def test_usage_error_2_against_error_1(captured: dict[str, Any], tmp_path: Path) -> None:
    assert "unknown task 'stack'" in one_line_error(run("sweep", "--tasks", "push_pull,stack"), code=2)
    assert "Invalid value for '--task'" in one_line_error(run("train", "--task", "stack"), code=2)
    assert "unknown baseline 'random'" in one_line_error(run("sweep", "--baselines", "random"), code=2)
    assert "distance_m = -5.0" in one_line_error(run("train", "--task", "push_pull", "--distance-m", -5), code=2)
    # a value the flags allow but the run cannot use is an error of the run (1), not of its usage
    assert "has no manifest.json" in one_line_error(run("dataset", "verify", tmp_path), code=1)
    assert "no such file" in one_line_error(run("inspect", tmp_path / "none.mcap"), code=1)


def _custom_sweep_config() -> Any:
    return SweepConfig(("push_pull", "pick_toss"), (CONSTRAINTS["strict"], parse_constraint("0.01:0.03")),
                       DEFAULT_DATASET, eval_seeds=3,
                       ppdqn=PPDQNConfig(kp=0.3, integral_max=5.0, hidden=(64, 32), select="last", seed=4),
                       replay=ReplayConfig(channel=ChannelConfig(distance_m=80.0, jakes_paths=16),
                                           twin=TwinConfig(omega_n=100.0, fit_points=2), header_bytes=4),
                       max_slots=900, pareto=True, pareto_scales=(3.0,), distances=(50.0, 140.0), study=("acks",),
                       study_seeds=2, baselines=("periodic", "petc"), tune_margin=0.7, jobs=1)


def test_config_round_trip_from_a_results_json(captured: dict[str, Any], tmp_path: Path) -> None:
    """A sweep's results.json, fed back as --config, gives the same SweepConfig; explicit flags override it."""
    cfg = _custom_sweep_config()
    store = tmp_path / "results.json"
    store.write_text(json.dumps({"format_version": 1, "config": cfg.as_dict(), "tasks": {}}))
    again = sweep_cfg(captured, "--config", store)
    assert again.as_dict() == cfg.as_dict() and again == cfg
    over = sweep_cfg(captured, "--config", store, "--eval-seeds", 5, "--distance-m", 60, "--train-seed", 9)
    assert (over.eval_seeds, over.replay.channel.distance_m, over.ppdqn.seed) == (5, 60.0, 9)
    assert over.ppdqn.kp == 0.3 and over.replay.twin.omega_n == 100.0 and over.tasks == cfg.tasks  # from the file
    # the config key of the store alone (as JSON) works as well
    (tmp_path / "c.json").write_text(json.dumps(cfg.as_dict()))
    assert sweep_cfg(captured, "--config", tmp_path / "c.json") == cfg


def test_toml_config_for_train_and_replay(captured: dict[str, Any], tmp_path: Path) -> None:
    f = tmp_path / "train.toml"
    f.write_text('constraint = "0.01:0.02"\neval_seeds = 3\n[ppdqn]\nkp = 0.3\nlr = 0.01\nepisodes = 3\n'
                 'hidden = [64, 64]\n[replay.channel]\ndistance_m = 80\n[replay.twin]\nomega_n = 120\n')
    _task, c, _dataset, _out, p, r = train_call(captured, "--config", f, "--lr", 0.001)
    kwargs = captured["train"][1]
    assert c.name == "custom(0.01,0.02)" and kwargs["eval_seeds"] == 3
    assert (p.kp, p.lr, p.episodes, p.hidden) == (0.3, 0.001, 3, (64, 64))  # --lr given: it wins over the file
    assert (r.channel.distance_m, r.twin.omega_n) == (80.0, 120.0)
    g = tmp_path / "replay.toml"
    g.write_text("threads = 1\nheader_bytes = 2\n[channel]\nnakagami_m = 2.0\n[fs]\non_anomaly = 'none'\n")
    stopped(run("replay", DEFAULT_DATASET / "push_pull_seed0.mcap", "--config", g, "--header-bytes", 6))
    rc = captured["replay"][0][3]
    assert (rc.threads, rc.header_bytes, rc.channel.nakagami_m, rc.fs.on_anomaly) == (1, 6, 2.0, "none")


@pytest.mark.parametrize(("text", "key"), [
    ("[ppdqn]\nkq = 0.3\n", "'ppdqn.kq'"),
    ("[replay.channel]\ndistance_m = 'far'\n", "'replay.channel.distance_m' must be a number"),
    ("eval_seeds = 2.5\n", "'eval_seeds' must be a whole number"),
    ("tasks = 'push_pull'\n", "'tasks' must be a list"),
    ("[replay.twin]\nomega_n = 100.0\nkp = 1.0\n", "'replay.twin.kp' = 1.0 disagrees"),
    ("baselines = ['random']\n", "unknown baseline 'random'"),
    ("constraints = ['tight']\n", "constraint 'tight' is not"),
    ("[ppdqn]\nlagrangian = 'fuzzy'\n", "lagrangian must be 'pid' or 'integral'"),
    ("not toml", "is not valid TOML"),
])
def test_config_errors_are_one_line_usage_errors_naming_the_key(captured: dict[str, Any], tmp_path: Path, text: str,
                                                               key: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    msg = one_line_error(run("sweep", "--config", f), code=2)
    assert key in msg and str(f) in msg
    assert not captured


def test_dataset_verify_reads_the_manifest_file_it_is_given(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.mcap").write_bytes(b"abc")
    other = tmp_path / "elsewhere" / "other-name.json"
    other.parent.mkdir()
    entry = {"file": "a.mcap", "sha256": sha256_file(data / "a.mcap")}
    other.write_text(json.dumps({"manifest_version": 1, "episodes": [entry]}))
    (other.parent / "manifest.json").write_text(json.dumps({"manifest_version": 1, "episodes": []}))  # a decoy
    r = run("dataset", "verify", data, "--manifest", other)
    assert r.exit_code == 0, r.output
    assert "ok  a.mcap" in r.output and f"all 1 files match {other}" in r.output
    other.write_text(json.dumps({"manifest_version": 1, "episodes": [{**entry, "sha256": "0" * 64}]}))
    r = run("dataset", "verify", data, "--manifest", other)
    assert r.exit_code == 1 and "BAD a.mcap sha256 differs" in r.output
    assert r.output.splitlines()[-1] == "error: 1 of 1 files do not match the manifest"
    assert "does not exist" in one_line_error(run("dataset", "verify", data, "--manifest", tmp_path / "none.json"))


def test_info_is_inspect_under_the_ros_name(synthetic_log):
    """``info`` (as ``ros2 bag info``) prints what ``inspect`` prints, text and JSON, and exits as it does."""
    path, _ep = synthetic_log
    for extra in ((), ("--json",)):
        a, b = run("inspect", path, *extra), run("info", path, *extra)
        assert a.exit_code == b.exit_code == 0 and a.output == b.output and "/joint_states" in a.output
    assert one_line_error(run("info", path.parent / "missing.mcap")) == one_line_error(
        run("inspect", path.parent / "missing.mcap"))


def _verbs() -> list[tuple[str, Any]]:
    """Every verb and sub-verb with its click command."""
    import click  # noqa: PLC0415

    out = []

    def walk(cmd: Any, path: str) -> None:
        if isinstance(cmd, click.Group):
            for name, sub in cmd.commands.items():
                walk(sub, f"{path} {name}".strip())
        else:
            out.append((path, cmd))
    walk(main, "")
    return out


def test_one_vocabulary_across_every_verb():
    """The CLI's naming rules, checked on every verb's parameters: a seed set is ``--seeds`` (a SeedSet) and a
    count of seeds names what it counts; ``--json`` is a flag; the report directory is ``--report-dir``; a list
    is comma-separated (its metavar says so, ``X,X``) and only ``NAME=VALUE`` pairs and paths repeat; the constraint
    options list every preset and the relative form."""
    import click  # noqa: PLC0415

    from gsc_replay.cliopts import SeedSet  # noqa: PLC0415

    verbs = _verbs()
    assert {"replay", "evaluate", "report", "sweep", "inspect", "info", "dataset build"} <= {v for v, _ in verbs}
    for verb, cmd in verbs:
        for p in cmd.params:
            if not isinstance(p, click.Option):
                continue
            where = f"{verb} {'/'.join(p.opts)}"
            names = set(p.opts)
            if "--seeds" in names:
                assert isinstance(p.type, SeedSet), where
            if any(n.endswith("seeds") for n in p.opts) and not isinstance(p.type, SeedSet):
                assert isinstance(p.type, (click.types.IntParamType, click.IntRange)), where
                assert all(n.endswith("-seeds") and n != "--seeds" for n in p.opts), where
            if "--json" in names:
                assert p.is_flag, where
            if any("report" in n for n in p.opts):
                assert "--report-dir" in names, where
            assert not names & {"--output", "--output-dir", "--out-dir", "--json-out"}, where
            metavar = p.metavar or getattr(p.type, "name", "")
            if p.multiple:  # repeated: pairs, and paths (a path may hold a comma)
                assert "=" in metavar or isinstance(p.type, click.Path), where
            if "comma-separated" in (p.help or "").lower():
                assert "," in metavar and not p.multiple, where
            if "--constraint" in names or "--constraints" in names:
                assert all(k in p.help for k in CONSTRAINTS) and "rel:A:V" in p.help, where


def test_options_that_would_be_ignored_are_refused_and_rel_constraints_can_be_typed(tmp_path):
    assert "--mcap-seed picks the twins of --mcap-out" in one_line_error(
        run("replay", DEFAULT_DATASET / "pick_place_seed0.mcap", "--mcap-seed", 3), code=2)
    assert "--force overwrites --out, --trace-out or --mcap-out" in one_line_error(
        run("replay", DEFAULT_DATASET / "pick_place_seed0.mcap", "--force"), code=2)
    ctx = main.commands["sweep"].make_context("sweep", ["--constraints", "strict,rel:1,10,relaxed-rel"])
    assert [c.name for c in ctx.params["constraints"]] == ["strict", "rel(1,10)", "relaxed-rel"]
    ctx = main.commands["sweep"].make_context("sweep", ["--constraints", "rel:1:10"])
    assert ctx.params["constraints"] == (parse_constraint("rel:1,10"),)
    assert "No such option" in one_line_error(run("evaluate", tmp_path, tmp_path, "--seeds", 2), code=2)


def test_help_loads_neither_pinocchio_nor_torch():
    """``gsc-replay --help`` and every verb's ``--help`` print without importing Pinocchio, example-robot-data or
    torch (each command loads its library when it runs); the time it takes is a benchmark
    (``benchmarks/cli_help.py``), not a test."""
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    code = ("import sys\nfrom click.testing import CliRunner\nfrom gsc_replay.cli import main\n"
            "groups = [[v, s] for v in ('dataset', 'ledger') for s in main.commands[v].commands]\n"
            "verbs = [[]] + [[v] for v in main.commands] + groups\n"
            "for v in verbs:\n"
            "    r = CliRunner().invoke(main, [*v, '--help'])\n"
            "    assert r.exit_code == 0 and 'Usage:' in r.output, (v, r.output)\n"
            "print(sorted(m for m in ('pinocchio', 'example_robot_data', 'torch') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


@pytest.mark.parametrize(("argv", "starts_again"), [(["--help"], False), (["sweep", "-h"], False), ([], False),
                                                     (["--version"], False), (["numerics"], True)])
def test_help_and_version_are_not_started_again_under_the_numerics(monkeypatch, capsys, argv, starts_again):
    """The console script starts itself again under the portable numerics' switches only for a command that
    computes: help, the version and the bare usage print and exit at once."""
    import sys  # noqa: PLC0415

    from gsc_replay import cli, numerics  # noqa: PLC0415

    calls = []
    monkeypatch.setattr(numerics, "reexec_if_needed", lambda: calls.append(1))
    monkeypatch.setattr(sys, "argv", ["gsc-replay", *argv])
    with pytest.raises(SystemExit) as done:
        cli.entry()
    assert done.value.code in (0, None, 2) and bool(calls) == starts_again
    out = capsys.readouterr()
    assert "usage" in (out.out + out.err).lower() or argv in (["--version"], ["numerics"])
