"""The command line's one vocabulary: option groups defined once, their value types, config files, exit codes.

Every command composes its options from the groups here (as ros2bag's verbs share
``add_standard_reader_args``), so a name means the same thing wherever it appears:

- ``--seeds SET``: a set of seeds, ``5``, ``0-19``, ``0,3,7`` or a mix (bounded; see :mod:`gsc_replay.seedset`);
  counts have names of their own (``--eval-seeds N``, ``--study-seeds N``) and single seeds say whose
  (``record --seed N``, ``--train-seed N``).
- ``--constraint C`` / ``--constraints C,C``: ``strict``, ``relaxed`` or ``ANGLE_PCT:VELOCITY_PCT``.
- ``--task T`` / ``--tasks T,T``: tasks of :data:`gsc_replay.config.TASKS`.
- the channel, twin and PPDQN groups set fields of ``ChannelConfig``, ``TwinConfig`` and ``PPDQNConfig``.
- ``--config FILE``: a TOML or JSON table of the command's config; flags given explicitly override it.

Exit status, in every command: 0 ok; 1 an error (one line ``error: ...``); 2 a usage error (an unknown
option, a bad option value or config file, also one line); 3 the command ran and what it checked failed
(``record``: the task failed; ``inspect``: the log is incomplete).

This module parses and builds configs; it runs nothing.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import click
from click.core import ParameterSource

from gsc_replay.config import TASKS
from gsc_replay.configio import from_dict, load_config_file, merge, set_path
from gsc_replay.errors import GscError
from gsc_replay.executors import EXECUTORS, ExecutorConfig
from gsc_replay.policies.ppdqn import PPDQNConfig
from gsc_replay.replay import ReplayConfig
from gsc_replay.results import CONSTRAINTS, Constraint, parse_constraint, split_constraints
from gsc_replay.seedset import parse_seed_set
from gsc_replay.sim.channel import ChannelConfig
from gsc_replay.sim.reference import REFERENCES
from gsc_replay.sim.twin import TwinConfig
from gsc_replay.study.sweep import SweepConfig
from gsc_replay.study.training import TRAIN_SEED_BASE

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_FAILED = 0, 1, 2, 3
"""Exit statuses of every command (see the module docstring)."""

F = TypeVar("F", bound=Callable[..., Any])
T = TypeVar("T")
Decorator = Callable[[F], F]


class Cli(click.Group):
    """The top-level group: click's own usage errors as one line ``error: ...`` and exit 2."""

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True, **extra: Any) -> Any:
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as exc:  # a bare group: its help, as click prints it
            click.echo(exc.format_message(), err=True)
            sys.exit(EXIT_USAGE)
        except click.UsageError as exc:
            _exit_with(exc.format_message(), EXIT_USAGE)
        except click.ClickException as exc:
            _exit_with(exc.format_message(), exc.exit_code or EXIT_ERROR)
        except click.exceptions.Abort:
            _exit_with("interrupted", EXIT_ERROR)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else EXIT_OK)


def _exit_with(message: str, code: int) -> None:
    click.echo("error: " + " ".join(message.split()), err=True)
    sys.exit(code)


@contextlib.contextmanager
def usage_errors() -> Iterator[None]:
    """Turn the toolkit's errors raised while flags become a config into usage errors (exit 2)."""
    try:
        yield
    except GscError as exc:
        raise click.UsageError(str(exc)) from None


# ---------------------------------------------------------------------------------------------- value types

class SeedSet(click.ParamType):
    """``5``, ``0-19``, ``0,3,7``: a tuple of distinct sorted seeds."""

    name = "SET"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> tuple[int, ...]:
        if isinstance(value, tuple):
            return value
        try:
            return parse_seed_set(value)
        except GscError as exc:
            self.fail(str(exc), param, ctx)


CONSTRAINT_FORMS = (f"{', '.join(CONSTRAINTS)} (presets), ANGLE_PCT:VELOCITY_PCT (allowed increases over Wireless, "
                    "in percentage points) or rel:A:V (A % of Wireless's angle error, V % of its velocity error)")
"""Every form a constraint option takes, for its help and its errors."""


class ConstraintType(click.ParamType):
    """``strict``, ``relaxed`` or ``ANGLE_PCT:VELOCITY_PCT``."""

    name = "C"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Constraint:
        if isinstance(value, Constraint):
            return value
        try:
            return parse_constraint(value)
        except GscError as exc:
            self.fail(str(exc), param, ctx)


class ConstraintList(click.ParamType):
    """Comma-separated constraints (the comma separates constraints, the colon a constraint's two numbers)."""

    name = "C,C"

    def convert(self, value: Any, param: click.Parameter | None,
                ctx: click.Context | None) -> tuple[Constraint, ...]:
        if isinstance(value, tuple):
            return value
        try:
            out = tuple(parse_constraint(c) for c in split_constraints(value))
        except GscError as exc:
            self.fail(str(exc), param, ctx)
        if not out:
            self.fail(f"no constraint given; use {CONSTRAINT_FORMS}", param, ctx)
        return out


class TaskList(click.ParamType):
    """Comma-separated task names."""

    name = "T,T"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> tuple[str, ...]:
        if isinstance(value, tuple):
            return value
        out = tuple(t.strip() for t in value.split(",") if t.strip())
        for t in out:
            if t not in TASKS:
                self.fail(f"unknown task {t!r}; valid tasks: {', '.join(TASKS)}", param, ctx)
        if not out:
            self.fail(f"no task given; valid tasks: {', '.join(TASKS)}", param, ctx)
        return out


def _compose(*decorators: Decorator) -> Decorator:
    def apply(fn: F) -> F:
        for d in reversed(decorators):
            fn = d(fn)
        return fn
    return apply


# ---------------------------------------------------------------------------------------------- option groups
# Each group maps its parameter names to the dotted config paths they set (relative to where the group's
# config sits: ReplayConfig for channel and twin options, PPDQNConfig for the PPDQN ones).

_CH = ChannelConfig()
CHANNEL_PATHS = {"nakagami_m": "channel.nakagami_m", "omega": "channel.omega",
                 "path_loss_exp": "channel.path_loss_exp", "distance_m": "channel.distance_m",
                 "tx_power_dbm": "channel.tx_power_dbm", "noise_dbm": "channel.noise_dbm",
                 "snr_threshold_db": "channel.snr_threshold_db", "channel_model": "channel.model",
                 "ge_loss": "channel.ge_loss", "ge_burst": "channel.ge_burst", "speed_mps": "channel.speed_mps",
                 "carrier_ghz": "channel.carrier_ghz", "ack_loss": "channel.ack_loss",
                 "header_bytes": "header_bytes"}

channel_options: Decorator = _compose(
    click.option("--nakagami-m", type=float, default=_CH.nakagami_m, show_default=True, help="Nakagami shape m."),
    click.option("--omega", type=float, default=_CH.omega, show_default=True, help="Nakagami scale Omega."),
    click.option("--path-loss-exp", type=float, default=_CH.path_loss_exp, show_default=True,
                 help="Path-loss exponent alpha."),
    click.option("--distance-m", type=float, default=_CH.distance_m, show_default=True, help="Distance d (m)."),
    click.option("--tx-power-dbm", type=float, default=_CH.tx_power_dbm, show_default=True,
                 help="Transmit power P (dBm)."),
    click.option("--noise-dbm", type=float, default=_CH.noise_dbm, show_default=True, help="Noise power (dBm)."),
    click.option("--snr-threshold-db", type=float, default=_CH.snr_threshold_db, show_default=True,
                 help="Decoding threshold beta (dB)."),
    click.option("--channel-model", "channel_model", type=click.Choice(["nakagami", "gilbert_elliott", "jakes"]),
                 default=_CH.model, show_default=True,
                 help="Independent Nakagami-m fading (the paper), bursty Gilbert-Elliott losses, or "
                      "Jakes-correlated Rayleigh fading."),
    click.option("--ge-loss", type=float, default=_CH.ge_loss, show_default=True,
                 help="Gilbert-Elliott mean loss rate, in (0, 1)."),
    click.option("--ge-burst", type=float, default=_CH.ge_burst, show_default=True,
                 help="Gilbert-Elliott mean burst length (slots, >= 1)."),
    click.option("--speed-mps", type=float, default=_CH.speed_mps, show_default=True,
                 help="Speed for the Jakes Doppler frequency (m/s)."),
    click.option("--carrier-ghz", type=float, default=_CH.carrier_ghz, show_default=True,
                 help="Carrier frequency for the Jakes model (GHz)."),
    click.option("--ack-loss", type=float, default=_CH.ack_loss, show_default=True,
                 help="Probability that an ACK is lost on the downlink, in [0, 1)."),
    click.option("--header-bytes", type=click.IntRange(0, 65535), default=ReplayConfig().header_bytes,
                 show_default=True,
                 help="Per-packet overhead added to every transmission (0: the paper's payload-only accounting)."),
)
"""The wireless link: ChannelConfig's fields and the per-packet header (replay, train, sweep)."""

_TW = TwinConfig()
TWIN_PATHS = {"mass_error": "twin.mass_error", "viscous_friction": "twin.viscous_friction",
              "coulomb_friction": "twin.coulomb_friction", "fit_window_s": "twin.fit_window_s",
              "predictor": "twin.predictor", "omega_n": "twin.omega_n", "error_reference": "error_reference"}

twin_options: Decorator = _compose(
    click.option("--mass-error", type=float, default=_TW.mass_error, show_default=True,
                 help="Twin model mismatch: scale link masses and inertias of the twin's plant by 1 + this."),
    click.option("--viscous-friction", type=float, default=_TW.viscous_friction, show_default=True,
                 help="Twin model mismatch: viscous joint friction in the twin's plant (N m s/rad)."),
    click.option("--coulomb-friction", type=float, default=_TW.coulomb_friction, show_default=True,
                 help="Twin model mismatch: Coulomb joint friction in the twin's plant (N m)."),
    click.option("--fit-window-s", type=float, default=_TW.fit_window_s, show_default=True,
                 help="Twin: deliveries older than this (s) are not used for its velocity and acceleration estimate."),
    click.option("--predictor", type=click.Choice(["extrapolate", "hold"]), default=_TW.predictor,
                 show_default=True, help="How the twin carries the last delivered angles forward."),
    click.option("--omega-n", type=float, default=_TW.omega_n, show_default=True,
                 help="Twin tracking-loop natural frequency (rad/s)."),
    click.option("--error-reference", type=click.Choice(list(REFERENCES)), default=ReplayConfig().error_reference,
                 show_default=True,
                 help="What the twin's errors are measured against: auto (the log's truth topic, else the smoothed "
                      "readings), truth, smoothed (a non-causal smoother of the readings) or readings."),
)
"""The digital twin: TwinConfig's model mismatch, estimate window, predictor and tracking loop, and the reference
its errors are measured against."""

urdf_option: Decorator = click.option(
    "--urdf", default=None, metavar="FILE",
    help="The robot description of your arm, if not the Panda: a 7-joint arm (revolute joints in one chain) with a "
         "two-finger gripper (two prismatic joints), its joints named as you like. The twin's model is built from it "
         "and the log's joints are matched to its joints by their exact names (docs/own-bags.md) "
         "[default: the Panda of example-robot-data].")
"""``--urdf``: ReplayConfig.urdf (replay, evaluate)."""

_PP = PPDQNConfig()
PPDQN_PATHS = {"episodes": "episodes", "parallel": "parallel", "lr": "lr", "lagrangian": "lagrangian",
               "state_layout": "state", "train_seed": "seed"}
_STATE_HELP = ("Policy state: the paper's 15 inputs, or those and the slots since the last ACK (a departure, see "
               "PPDQNConfig.state).")

ppdqn_options: Decorator = _compose(
    click.option("--episodes", type=click.IntRange(min=1), default=_PP.episodes, show_default=True,
                 help="PPDQN training episodes per policy."),
    click.option("--parallel", type=click.IntRange(min=1), default=_PP.parallel, show_default=True,
                 help="Twins per training episode."),
    click.option("--lr", type=float, default=_PP.lr, show_default=True,
                 help="Learning rate (the paper's is 1e-5; see PPDQNConfig.lr)."),
    click.option("--lagrangian", type=click.Choice(["pid", "integral"]), default=_PP.lagrangian, show_default=True,
                 help="Multiplier update: Eq. (PID) or the classical integral rule."),
    click.option("--state", "state_layout", type=click.Choice(["paper", "staleness"]), default=_PP.state,
                 show_default=True, help=_STATE_HELP),
    click.option("--train-seed", type=click.IntRange(min=0), default=_PP.seed, show_default=True,
                 help="PPDQN training seed: the networks' initialisation, exploration and sampling."),
)
"""PPDQN's most used settings; every other PPDQNConfig field through ``--config`` (table ``ppdqn``)."""


def seeds_option(default: str, what: str) -> Decorator:
    """``--seeds SET``: the one seed-set option (``what`` says whose seeds they are)."""
    return click.option("--seeds", type=SeedSet(), default=default, show_default=True,
                        help=f"{what}: a seed set like 5, 0-19 or 0,3,7.")


def max_slots_option() -> Decorator:
    """``--max-slots N``: only the first N slots of the log (``sweep`` and ``evaluate`` spell it alike)."""
    return click.option("--max-slots", type=click.IntRange(min=10), default=None,
                        help="Use only the first N slots of the log [default: the whole log].")


def sensor_profile_option() -> Decorator:
    """``--sensor-profile NAME|FILE.json``: the joint sensor profile of recorded episodes."""
    return click.option("--sensor-profile", "sensor_profile", default="franka", show_default=True,
                        help="Joint sensor profile: franka (a real Panda's noise, filtered velocity, missing "
                             "samples), ideal (the simulator's true state), or a JSON file of the parameters "
                             "(see README, 'Sensor profiles').")


class SplitType(click.ParamType):
    """``NAME=SEEDS``: a named split of the recording seeds (``train=0-7``)."""

    name = "NAME=SET"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> tuple[str, tuple]:
        if isinstance(value, tuple):
            return value
        name, eq, seeds = str(value).partition("=")
        if not eq or not name.strip() or not name.strip().isidentifier():
            self.fail(f"{value!r} is not NAME=SEEDS (e.g. train=0-7)", param, ctx)
        try:
            return name.strip(), parse_seed_set(seeds)
        except GscError as exc:
            self.fail(f"{name}: {exc}", param, ctx)


def executor_options() -> Decorator:
    """``--executor local|ray`` and ``--address ADDR``: where the stages (``sweep``) or episodes (``dataset build``)
    run; they change no result. Read with :func:`executor_config`."""
    return _compose(
        click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True,
                     help="Where the stages run: local worker processes (--jobs), or tasks of one CPU each on a Ray "
                          "cluster (needs the cluster extra: pip install 'gsc-replay[cluster]')."),
        click.option("--address", default=None, metavar="ADDR",
                     help="With --executor ray: the cluster to join, auto (the one `ray start` runs on this "
                          "machine) or the head's HOST:PORT [default: start a local Ray with --jobs CPUs]."),
    )


def executor_config(executor: str, address: str | None) -> ExecutorConfig:
    """The :class:`gsc_replay.executors.ExecutorConfig` of :func:`executor_options` (a usage error for
    ``--address`` without ``--executor ray``)."""
    with usage_errors():
        return ExecutorConfig(executor, address)


def count_option(name: str, default: int, what: str) -> Decorator:
    """A count of seeds (``--eval-seeds N``, ``--study-seeds N``): seeds 0 .. N-1."""
    return click.option(name, type=click.IntRange(min=1), default=default, show_default=True,
                        help=f"Count: {what} (seeds 0 .. N-1).")


def task_option(help: str) -> Decorator:
    return click.option("--task", required=True, type=click.Choice(list(TASKS)), help=help)


def tasks_option() -> Decorator:
    return click.option("--tasks", type=TaskList(), default=",".join(TASKS), show_default=True,
                        help="Comma-separated tasks.")


def constraint_option() -> Decorator:
    return click.option("--constraint", type=ConstraintType(), default="strict", show_default=True,
                        help=f"One of: {CONSTRAINT_FORMS}.")


def constraints_option() -> Decorator:
    return click.option("--constraints", type=ConstraintList(), default="strict,relaxed", show_default=True,
                        help=f"Comma-separated, each one of: {CONSTRAINT_FORMS}.")


def config_option(what: str) -> Decorator:
    return click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
                        help=f"TOML or JSON file setting any field of {what} (a sweep's results.json works too); "
                             "flags given explicitly override it.")


# ---------------------------------------------------------------------------------------------- configs

@dataclass(frozen=True)
class TrainConfig:
    """What ``gsc-replay train`` runs besides the task and its run directory (``--config`` of train)."""

    constraint: Constraint = field(default_factory=lambda: parse_constraint("strict"))
    dataset: Path = Path("datasets/default")
    eval_seeds: int = 10
    """Held-out channel seeds 0 .. eval_seeds-1 per evaluation episode."""
    ppdqn: PPDQNConfig = field(default_factory=PPDQNConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)


def _seed_count(value: Any) -> Any:
    """A sweep's results store writes its evaluation seeds as ``[0, .., n-1]``; the config holds ``n``."""
    if isinstance(value, list):
        if value != list(range(len(value))) or not value:
            raise GscError(f"config key 'eval_seeds' = {value!r}: seeds must be 0 .. n-1 (or give the count n)")
        return len(value)
    return value


def _hooks() -> dict[str, Any]:
    return {"parsers": {Constraint: parse_constraint},
            "readers": {(SweepConfig, "eval_seeds"): _seed_count, (TrainConfig, "eval_seeds"): _seed_count},
            "derived": {TwinConfig: {"kp": lambda t: t.kp, "kd": lambda t: t.kd},
                        ReplayConfig: {"urdf_sha256": lambda r: r.as_dict().get("urdf_sha256")},
                        SweepConfig: {"train_channel_seeds_from": lambda s: TRAIN_SEED_BASE}}}


def replay_config_of_store(config: dict[str, Any], where: str) -> ReplayConfig:
    """The replay settings a results store's ``config`` records (a sweep's), as a :class:`ReplayConfig`.

    Raises:
        GscError: the stored settings are missing or not a replay configuration (one line naming ``where``).
    """
    data = config.get("replay")
    if not isinstance(data, dict):
        raise GscError(f"{where} records no replay settings (config/replay); is it a sweep's results store?")
    if "error_reference" not in data:  # a store made before the setting measured against the readings
        data = {**data, "error_reference": "readings"}
    try:
        return from_dict(ReplayConfig, data, **_hooks())
    except GscError as exc:
        raise GscError(f"{where}: config/replay: {exc}") from None


def read_config(path: Path) -> dict[str, Any]:
    """A ``--config`` file's table; a sweep's ``results.json`` gives its ``config`` entry."""
    data = load_config_file(path)
    if "format_version" in data and isinstance(data.get("config"), dict):
        return data["config"]
    return data


def build_config(cls: type[T], ctx: click.Context, paths: Mapping[str, str], config_file: Path | None,
                 check: Callable[[T], None] | None = None) -> T:
    """``cls`` from flag defaults, then ``config_file``, then the flags given explicitly (each wins over the last).

    Args:
        paths: parameter name -> dotted config path (``"replay.channel.distance_m"``) it sets.
        check: further checks of the built config (raising GscError), as its flags make them.

    Raises:
        click.UsageError: an unknown key, a wrong type or a value the config refuses (one line, exit 2).
    """
    defaults: dict[str, Any] = {}
    explicit: dict[str, Any] = {}
    for name, path in paths.items():
        value = ctx.params.get(name)
        if value is None:
            continue
        given = ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)
        set_path(explicit if given else defaults, path, value)
    with usage_errors():
        data = read_config(config_file) if config_file is not None else {}
        try:
            cfg = from_dict(cls, merge(merge(defaults, data), explicit), **_hooks())
            if check is not None:
                check(cfg)
            return cfg
        except GscError as exc:
            where = f"{config_file}: " if config_file is not None else ""
            raise GscError(f"{where}{exc}") from None


def prefixed(prefix: str, *maps: Mapping[str, str]) -> dict[str, str]:
    """Option-group paths placed under ``prefix`` (``"replay."``)."""
    return {k: prefix + v for m in maps for k, v in m.items()}
