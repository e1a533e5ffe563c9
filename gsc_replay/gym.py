"""The paper's C-POMDP (Sec. IV-B) as a Gymnasium environment, ``gsc_replay/TemporalSelection-v0``.

One agent decides in every 1 ms slot whether the robot sends FS's semantic message m*_t (action 1) or drops
it (0), the paper's action set (Sec. IV-B); with ``actions="full"`` it may also send the full message (action 2:
every feature, what Wireless sends; :data:`gsc_replay.env.ACTION_SETS`). The observation is the state
S_t = (Q_t, Q_dot_t, delta^c_{t-1}) of :meth:`ReplayEnv.observation` (layout 'paper', 15 inputs; 'staleness'
adds the slots since the last ACK, 16), the reward r_t = -L_t / L^th (L_t: the bytes the action sent; L^th: the
full message, 44 B, plus any header, as :func:`gsc_replay.policies.ppdqn.train` computes it), and
the cost is reported as safe-RL environments report it, in ``info`` (``cost`` and its parts, see
:data:`INFO_KEYS`). An episode is one pass over the log under one channel seed; a Wireless twin runs beside
the learning twin under the same channel realisation, since its errors define the constraint of the episode
(Sec. V-A): mean(e_q) <= mean(e_q^Wireless) + Delta_q, and the same for velocities.

Two classes, one engine: :class:`TemporalSelectionEnv` (a ``gymnasium.Env``, one learning row) and
:class:`TemporalSelectionVectorEnv` (a ``gymnasium.vector.VectorEnv``, ``num_envs`` learning rows in ONE
:class:`~gsc_replay.env.ReplayEnv`, each under its own channel seed, with their Wireless rows). Both drive
:meth:`ReplayEnv.step`; this module has no slot logic of its own.

Registration: Gymnasium 1.x has no plugin entry points (``gymnasium.envs`` entry points were removed in 1.0),
so importing this module registers the id. Either ``import gsc_replay.gym`` before ``gymnasium.make``, or let
``make`` import it: ``gymnasium.make("gsc_replay.gym:gsc_replay/TemporalSelection-v0", log=...)``.
``gymnasium.make_vec(ENV_ID, num_envs=64, ...)`` builds the vector env (its ``vector_entry_point``).

This module sits in the env layer: it must not import the policies or the study layer, nor touch the file
system beyond reading the log it is given.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any, SupportsFloat

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("gsc_replay.gym needs gymnasium: pip install 'gsc-replay[gym]'") from exc

from gsc_replay.configio import from_dict
from gsc_replay.env import ACTION_FS, ACTION_FULL, ACTION_NOTHING, ACTION_SETS, ReplayConfig, ReplayEnv, RowSpec
from gsc_replay.errors import ConfigError, GscError
from gsc_replay.logs.trajectory import Trajectory, load_trajectory
from gsc_replay.results import Constraint, parse_constraint
from gsc_replay.sim.channel import ChannelConfig

ENV_ID = "gsc_replay/TemporalSelection-v0"
STATE_DIMS = {"paper": 15, "staleness": 16}
"""Observation widths of the state layouts (the same as ``gsc_replay.policies.ppdqn.STATE_DIMS``)."""
DROP, SEND, SEND_FULL = ACTION_NOTHING, ACTION_FS, ACTION_FULL
"""The actions: drop, send FS's message, send the full message (the last with ``actions="full"`` only)."""
INFO_KEYS = ("cost", "cost_angle", "cost_velocity", "e_q", "e_dq", "wireless_e_q", "wireless_e_dq",
             "cost_angle_limit", "cost_velocity_limit", "bytes", "sent", "delivered")
"""Per-slot ``info`` entries: ``cost`` = cost_angle + cost_velocity (the paper's C_t with lambda = (1, 1));
``cost_angle`` = e_q / Delta_q and ``cost_velocity`` = e_dq / Delta_dq (errors in units of the allowed
increase, as PPDQN's cost); ``wireless_e_*``: the Wireless twin's errors under the same channel seed;
``cost_*_limit`` = wireless_e / Delta + 1, so the episode's constraint reads sum(cost_angle) <=
sum(cost_angle_limit) (and the same for velocities); ``bytes`` L_t, ``sent``, ``delivered`` (decoded)."""

LogLike = str | os.PathLike[str] | Trajectory


def resolve_config(channel: ChannelConfig | Mapping[str, Any] | None = None,
                   replay: ReplayConfig | Mapping[str, Any] | None = None) -> ReplayConfig:
    """The replay config from a :class:`ReplayConfig` or its dict, with ``channel`` (config or dict) over it.

    Raises:
        ConfigError: an unknown key or a bad value.
    """
    cfg = replay if isinstance(replay, ReplayConfig) else from_dict(ReplayConfig, dict(replay or {}))
    if channel is not None:
        chan = channel if isinstance(channel, ChannelConfig) else from_dict(ChannelConfig, dict(channel),
                                                                            where="channel")
        cfg = replace(cfg, channel=chan)
    return cfg


def _resolve(log: LogLike, constraint: str | Constraint, state: str,
             actions: str = "paper") -> tuple[Trajectory, Constraint]:
    if state not in STATE_DIMS:
        raise ConfigError(f"state layout must be one of {', '.join(STATE_DIMS)}, got {state!r}")
    if actions not in ACTION_SETS:
        raise ConfigError(f"action set must be one of {', '.join(ACTION_SETS)}, got {actions!r}")
    traj = log if isinstance(log, Trajectory) else load_trajectory(log)
    con = constraint if isinstance(constraint, Constraint) else parse_constraint(str(constraint))
    return traj, con


def _observation_space(state: str) -> spaces.Box:
    """Min-max normalised angles and velocities, then delta^c_{t-1} (and the staleness) in [0, 1].

    Within the joints' limits the normalised entries lie in [0, 1]; the box allows one range either side
    (-1 to 2), for a log that leaves the nominal ranges (the bundled logs stay within 0.03..0.96)."""
    dim = STATE_DIMS[state]
    low = np.full(dim, -1.0, dtype=np.float32)
    high = np.full(dim, 2.0, dtype=np.float32)
    low[14:], high[14:] = 0.0, 1.0
    return spaces.Box(low, high, dtype=np.float32)


class _Rollout:
    """``n`` learning rows (0..n-1) and their Wireless rows (n..2n-1) in one :class:`ReplayEnv`, one episode."""

    def __init__(self, traj: Trajectory, cfg: ReplayConfig, constraint: Constraint, state: str,
                 max_slots: int | None, seeds: Sequence[int], actions: str = "paper"):
        self.n = n = len(seeds)
        rows = [RowSpec("agent", int(s), k, "fs", gated=True) for k, s in enumerate(seeds)] + [
            RowSpec("wireless", int(s), k, "wireless") for k, s in enumerate(seeds)]
        self.env = ReplayEnv(traj, rows, seeds, cfg)
        self.view = self.env.reset()
        self.learners = np.arange(n)
        self.dim = STATE_DIMS[state]
        self.slots = self.env.n if max_slots is None else min(int(max_slots), self.env.n)
        self.full = float(self.env.full_bytes + self.env.header_bytes)  # L^th (Sec. IV-B), as ppdqn.train
        self.delta = np.array([constraint.delta_q, constraint.delta_dq])
        # the paper's set gates by a send mask, the others by the env's action codes
        self.codes = actions != "paper"
        self.code_of = np.asarray(ACTION_SETS[actions], dtype=np.int8)  # action index -> action code
        self.send = np.ones(2 * n, dtype=np.int8 if self.codes else bool)
        self.sum_e = np.zeros((2 * n, 2))
        self.load = np.zeros(n)
        self.delivered = np.zeros(n, dtype=np.int64)

    def observation(self) -> np.ndarray:
        """``float32 (n, dim)``: S_t of the learning rows."""
        return np.asarray(self.view.observation(self.learners)[:, :self.dim], dtype=np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, bool, bool, dict[str, np.ndarray]]:
        """One slot: ``actions`` ``(n,)`` of indices into the action set (0/1, 0/1/2 with 'full') -> rewards
        ``(n,)``, terminated, truncated, per-row info."""
        n = self.n
        a = np.asarray(actions).reshape(n)
        if self.codes:
            if a.dtype.kind not in "iu" or a.min() < 0 or a.max() >= len(self.code_of):
                raise GscError(f"actions must be integers in 0..{len(self.code_of) - 1} (the action set's "
                               f"indices), got {a.dtype} in {a.min()}..{a.max()}")
            self.send[:n] = self.code_of[a]
        else:
            self.send[:n] = a == SEND
        res = self.env.step(self.send)
        e_q, e_dq = res.e_q, res.e_dq
        self.sum_e[:, 0] += e_q
        self.sum_e[:, 1] += e_dq
        nbytes = res.nbytes[:n]
        self.load += nbytes
        self.delivered += res.delivered[:n]
        rewards = -nbytes / self.full  # r_t = -L_t / L^th
        c_q, c_dq = e_q[:n] / self.delta[0], e_dq[:n] / self.delta[1]
        info = {"cost": c_q + c_dq, "cost_angle": c_q, "cost_velocity": c_dq, "e_q": e_q[:n].copy(),
                "e_dq": e_dq[:n].copy(), "wireless_e_q": e_q[n:].copy(), "wireless_e_dq": e_dq[n:].copy(),
                "cost_angle_limit": e_q[n:] / self.delta[0] + 1.0,
                "cost_velocity_limit": e_dq[n:] / self.delta[1] + 1.0,
                "bytes": nbytes.astype(np.int64), "sent": res.sent[:n].copy(), "delivered": res.delivered[:n].copy()}
        t = self.env.t
        terminated = t >= self.env.n
        truncated = not terminated and t >= self.slots
        return rewards, terminated, truncated, info

    def summary(self) -> dict[str, np.ndarray]:
        """Per learning row, over the slots so far: the replay's per-seed metrics and whether the constraint held."""
        n, t = self.n, max(self.env.t, 1)
        mean = self.sum_e / t
        inc = 100.0 * (mean[:n] - mean[n:])
        return {"cumulative_load_bytes": self.load.copy(), "packets_delivered": self.delivered.astype(float),
                "load_reduction_pct": 100.0 * (1 - self.load / (self.full * t)),
                "mean_angle_error": mean[:n, 0], "mean_velocity_error": mean[:n, 1],
                "wireless_mean_angle_error": mean[n:, 0], "wireless_mean_velocity_error": mean[n:, 1],
                "angle_error_increase_pct": inc[:, 0], "velocity_error_increase_pct": inc[:, 1],
                "constraint_met": (inc[:, 0] <= 100 * self.delta[0]) & (inc[:, 1] <= 100 * self.delta[1])}


class TemporalSelectionEnv(gymnasium.Env[np.ndarray, np.int64]):
    """The C-POMDP of one twin: send or drop FS's message in every slot of the log (see the module docstring).

    Args:
        log: a log's path (MCAP or bag) or a :class:`Trajectory`.
        constraint: ``strict``, ``relaxed``, ``ANGLE_PCT:VELOCITY_PCT`` or a :class:`Constraint`.
        channel: a :class:`ChannelConfig` or its dict (over ``replay``'s channel); None: ``replay``'s.
        replay: a :class:`ReplayConfig` or its dict (FS, twin, header bytes); None: the defaults.
        state: ``paper`` (15 inputs, Sec. IV-B) or ``staleness`` (16).
        max_slots: cut each episode after this many slots (``truncated``); None: the whole log.
        actions: ``paper`` (``Discrete(2)``: drop, send FS's message; Sec. IV-B), ``full`` (``Discrete(3)``:
            and send the full message, 44 B) or ``no_fs`` (``Discrete(2)``: drop, send the full message).

    Seeds: ``reset(seed=s)`` replays the log under channel seed s (the seed ``replay(seeds=[s])`` uses); each
    later ``reset()`` without a seed takes the next channel seed (s + 1, s + 2, ...). ``terminated`` at the
    log's end; the last step's ``info["episode_metrics"]`` holds the episode's per-seed metrics.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's class attribute

    def __init__(self, log: LogLike, constraint: str | Constraint = "strict",
                 channel: ChannelConfig | Mapping[str, Any] | None = None,
                 replay: ReplayConfig | Mapping[str, Any] | None = None, state: str = "paper",
                 max_slots: int | None = None, render_mode: str | None = None, actions: str = "paper"):
        self.traj, self.constraint = _resolve(log, constraint, state, actions)
        self.cfg = resolve_config(channel, replay)
        self.state, self.max_slots, self.render_mode, self.actions = state, max_slots, render_mode, actions
        self.observation_space = _observation_space(state)
        self.action_space = spaces.Discrete(len(ACTION_SETS[actions]))
        self.channel_seed: int | None = None
        self._run: _Rollout | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.channel_seed = int(seed)
        elif self.channel_seed is None:
            self.channel_seed = int(self.np_random.integers(0, 2**31 - 1))
        else:
            self.channel_seed += 1
        self._run = _Rollout(self.traj, self.cfg, self.constraint, self.state, self.max_slots, [self.channel_seed],
                             self.actions)
        return self._run.observation()[0], {"channel_seed": self.channel_seed}

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        run = self._run
        if run is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        rewards, terminated, truncated, info = run.step(np.array([int(action)]))
        out: dict[str, Any] = {k: v[0].item() for k, v in info.items()}
        if terminated or truncated:
            out["episode_metrics"] = {k: v[0].item() for k, v in run.summary().items()}
            out["episode_metrics"]["seed"] = self.channel_seed
            self._run = None if terminated else run
        return run.observation()[0], float(rewards[0]), terminated, truncated, out


class TemporalSelectionVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` C-POMDP twins in one :class:`ReplayEnv`, each under its own channel seed.

    ``reset(seed=s)`` gives row i channel seed s + i (a list of seeds gives them explicitly), so row i's
    figures equal ``replay(seeds=range(s, s + num_envs))``'s record of seed s + i. All rows end together
    (one log); autoreset follows Gymnasium's next-step mode (``metadata["autoreset_mode"]``): the step after
    the one that terminated (or truncated) starts the next episode, under the next ``num_envs`` channel seeds,
    ignores its actions and returns the new first observations with zero rewards. Per-slot ``info`` entries
    are arrays with Gymnasium's ``_key`` masks; the last step of an episode adds ``episode_metrics``.
    Arguments as :class:`TemporalSelectionEnv`.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}  # noqa: RUF012

    def __init__(self, log: LogLike, num_envs: int = 1, constraint: str | Constraint = "strict",
                 channel: ChannelConfig | Mapping[str, Any] | None = None,
                 replay: ReplayConfig | Mapping[str, Any] | None = None, state: str = "paper",
                 max_slots: int | None = None, render_mode: str | None = None, actions: str = "paper"):
        if int(num_envs) < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs!r}")
        self.traj, self.constraint = _resolve(log, constraint, state, actions)
        self.cfg = resolve_config(channel, replay)
        self.num_envs, self.state, self.max_slots, self.render_mode = int(num_envs), state, max_slots, render_mode
        self.actions = actions
        self.single_observation_space = _observation_space(state)
        self.single_action_space = spaces.Discrete(len(ACTION_SETS[actions]))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.channel_seeds: list[int] = []
        self._run: _Rollout | None = None
        self._autoreset = False

    def _start(self, seeds: list[int]) -> tuple[np.ndarray, dict[str, Any]]:
        self.channel_seeds = seeds
        self._run = _Rollout(self.traj, self.cfg, self.constraint, self.state, self.max_slots, seeds, self.actions)
        self._autoreset = False
        seeds_arr = np.array(seeds, dtype=np.int64)
        return self._run.observation(), {"channel_seed": seeds_arr, "_channel_seed": np.ones(self.num_envs, bool)}

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed[0] if isinstance(seed, list) else seed)
        if isinstance(seed, list):
            if len(seed) != self.num_envs:
                raise ConfigError(f"{len(seed)} seeds for {self.num_envs} environments")
            seeds = [int(s) for s in seed]
        else:
            base = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
            seeds = list(range(base, base + self.num_envs))
        return self._start(seeds)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._run is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        n = self.num_envs
        if self._autoreset:
            nxt = max(self.channel_seeds) + 1
            obs, first = self._start(list(range(nxt, nxt + n)))
            return obs, np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), first
        run = self._run
        rewards, terminated, truncated, per_row = run.step(np.asarray(actions))
        mask = np.ones(n, dtype=bool)
        info: dict[str, Any] = {}
        for k, v in per_row.items():
            info[k], info[f"_{k}"] = v, mask
        if terminated or truncated:
            info["episode_metrics"] = {**run.summary(), "seed": np.array(self.channel_seeds)}
            info["_episode_metrics"] = mask
            self._autoreset = True
        return (run.observation(), rewards, np.full(n, terminated), np.full(n, truncated), info)


gymnasium.register(id=ENV_ID, entry_point="gsc_replay.gym:TemporalSelectionEnv",
                   vector_entry_point="gsc_replay.gym:TemporalSelectionVectorEnv")
