"""PID-based primal-dual DQN (PPDQN), paper Sec. IV-B, Algorithm "PID-based primal-dual Deep Q-Network".

A DQN at the robot decides in every slot whether to send FS's semantic
message. State S_t = (Q_t, Q_dot_t, delta^c_{t-1}): the joint angles and
velocities min-max normalised by the joint ranges, and whether the previous
slot's packet was sent and decoded (15 inputs). Action: send or drop (the
paper's action set; ``PPDQNConfig.actions = "full"`` adds a third action, the
full message).
Reward r_t = -L_t / L^th (L^th = 44 B). Cost C_t = lambda1 e_q + lambda2 e_dq.
The Q target is r_t - C_t + gamma max_a Q_target(S_{t+1}, a). The multipliers
are updated once per episode by a PID controller on the constraint violation
(Eq. PID: Delta_j = e_bar_j - C_bar, I_j = max(I_{j-1} + Delta_j, 0),
D_j = max(e_bar_j - e_bar_{j-1}, 0), lambda_j = max(Kp Delta + Ki I + Kd D, 0)),
or, as an option, by the classical integral-only rule.

Choices the paper leaves open (each a setting of :class:`PPDQNConfig`):

- Errors enter the cost and the PID in units of the allowed increase:
  e / Delta (Delta = 0.002 % or 0.005 % for the strict constraint). Our
  twin's errors are ~1e-7 while the reward is ~1 per slot, so raw errors would
  need multipliers of ~1e5; scaling the errors by 1/Delta is the same problem
  with lambda scaled by Delta, and lets one set of gains serve every constraint.
- The constraint per episode is the Wireless twin's average error under the
  same channel realisation plus Delta (Sec. V-A "Baselines"); the replay runs
  a Wireless twin beside each learning twin for it.
- K_P, K_I, K_D are not given in the paper: defaults 0.2, 0.1, 0.1 (in units of
  e / Delta; why: decision records 0021 and 0020, docs/decisions/).
- N_theta (target copy period) is not given: 500 gradient steps (4 000 slots).
- One gradient step every ``update_every`` = 8 slots on a mini-batch of
  8 x 32 samples: the same samples per slot as one step of 32 per slot, for an
  eighth of the steps (why: decision record 0015 (docs/decisions/)).
- epsilon decays linearly from 0.99 to 0.001 over ``eps_decay_fraction`` of the
  episodes, then stays.
- The action set (``actions``): the paper's two actions, drop or send FS's
  message (Sec. IV-B), or three: those and the full message (every feature,
  what Wireless sends), so that the sender can meet constraints FS's message
  alone breaks. The reward counts the bytes each action sends.
"""

from __future__ import annotations

import copy
import io
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gsc_replay.env import ACTION_FS, ACTION_SETS, ReplayConfig, ReplayEnv, RowSpec, SenderView, TemporalPolicy
from gsc_replay.errors import ConfigError, GscError
from gsc_replay.fsutil import atomic_write
from gsc_replay.loaders import check_regular_file, json_text, load_json
from gsc_replay.logs.trajectory import Trajectory
from gsc_replay.replay import replay, replay_episodes
from gsc_replay.results import EPISODE_SEED_STRIDE, Constraint, worst_share

# torch is an optional, heavy dependency (the ``learn`` extra): it is imported inside the functions that
# need it, so that importing this module (for the config, checkpoints' metadata, the CLI) does not load it.

STATE_LAYOUTS = {
    "paper": "q_norm[7],dq_norm[7],delta_c_prev[1]",
    "staleness": "q_norm[7],dq_norm[7],delta_c_prev[1],since_delivery[1]",
}
"""The state layouts a policy can use: the paper's 15 inputs (Sec. IV-B), or those and the slots since the
last decoded packet (min(slots / 32, 1)), which the sender knows from the ACKs."""
STATE_DIMS = {"paper": 15, "staleness": 16}
STATE_DIM = STATE_DIMS["paper"]
N_ACTIONS = {name: len(codes) for name, codes in ACTION_SETS.items()}
"""The network's outputs (Q values, one per action code, :data:`gsc_replay.env.ACTIONS`) under each action set:
'paper' 2 (Sec. IV-B: drop, send FS's message), 'full' 3 (and the full message)."""
STATE_LAYOUT = STATE_LAYOUTS["paper"]
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class PPDQNConfig:
    """Hyperparameters; defaults from the paper's Table "Channel parameters and hyperparameters" where it gives them."""

    hidden: tuple[int, ...] = (128, 128)
    """Two hidden layers of 128 ReLU units (Sec. "Runtime Evaluation")."""
    memory: int = 40_000
    """Replay memory size D."""
    batch_size: int = 32
    """Mini-batch size (per slot; see update_every)."""
    gamma: float = 0.9
    """Discount gamma."""
    lr: float = 1e-4
    """RMSProp learning rate (the paper: 1e-5).

    Why this value: decision record 0022 (docs/decisions/)."""
    eps_start: float = 0.99
    eps_end: float = 0.001
    eps_decay_fraction: float = 0.4
    """Share of the episodes over which epsilon falls linearly from eps_start to eps_end (the paper gives the
    end points, not the schedule).

    Why this value: decision record 0023 (docs/decisions/)."""
    target_period: int = 500
    """N_theta: gradient steps between copies into the target network (not given by the paper).

    Why this value (and ``weight_average``): see ``update_every``."""
    update_every: int = 8
    """Slots between gradient steps, each on update_every x batch_size samples.

    Why this value: decision records 0015 and 0024 (docs/decisions/)."""
    episodes: int = 14
    """Training episodes (each runs ``parallel`` twins under different channel seeds, and ends with one PID
    update); the time of one training: ``benchmarks.run --only train``.

    Why this value (and ``parallel``): decision record 0018 (docs/decisions/),
    decision records 0019 and 0025 (docs/decisions/)."""
    parallel: int = 4
    """Twins trained side by side in one episode."""
    lagrangian: str = "pid"
    """'pid' (Eq. PID) or 'integral' (the classical rule)."""
    kp: float = 0.2
    ki: float = 0.1
    kd: float = 0.1
    """PID gains K_P, K_I, K_D of Eq. PID (errors in units of the allowed increase; not given by the paper).

    Why this value: decision records 0018, 0020 and 0021 (docs/decisions/)."""
    lambda_init: float = 0.0
    violation_clip: float = 3.0
    """Bound on the per-episode violation e_bar - C_bar (and the derivative term) before the PID sees it, in
    units of the allowed increase (the paper does not bound it; inf turns it off).

    Why this value: decision record 0026 (docs/decisions/)."""
    integral_max: float = float("inf")
    """Anti-windup bound on the PID's integral term I_j (the paper clips it at 0 only)."""
    target_margin: float = 0.6
    """The multipliers aim at this share of the allowed increase (1: the constraint itself, the paper), leaving
    room for episodes and channel seeds the training did not see, as the baselines' ``tune_margin`` does.

    Why this value: decision records 0018 and 0028 (docs/decisions/)."""
    p_smoothing: float = 0.5
    """Weight of the newest episode in an exponential moving average of the (bounded) violation that the P
    term sees, as PID Lagrangian methods smooth it (Stooke et al., 2020); 1: no smoothing (the paper).

    Why this value: decision record 0029 (docs/decisions/)."""
    normalise_objective: bool = True
    """Scale r - C by 1 / (1 + lambda1 + lambda2), as PID-Lagrangian methods do (Stooke et al., 2020), so that
    the Q targets keep one scale while the multipliers grow; the paper does not say."""
    state: str = "staleness"
    """State layout (:data:`STATE_LAYOUTS`): 'paper' (15 inputs, Sec. IV-B) or 'staleness' (those and the
    slots since the last decoded packet, which the sender knows from its ACKs; a departure from the paper).

    Why this value (and relabel_costs, loss): decision record 0033 (docs/decisions/)."""
    relabel_costs: bool = True
    """Form r - lambda . C of remembered transitions with the current multipliers (True) instead of those
    in force when they were stored (False, the paper's reading). Why this value: see ``state``."""
    loss: str = "huber"
    """TD loss: 'huber' (smooth L1, as in Mnih et al., 2015) or 'mse' (the paper's squared error).
    Why this value: see ``state``."""
    cost_clip: float = 100.0
    """Bound on each slot's cost term e / Delta (in units of the allowed increase) before the multipliers
    weigh it (the paper does not bound it; inf turns it off).

    Why this value: decision record 0032 (docs/decisions/)."""
    actions: str = "paper"
    """Action set (:data:`gsc_replay.env.ACTION_SETS`): 'paper', the paper's two actions (Sec. IV-B: drop, or
    send FS's message m*_t), or 'full', those and the full message (every feature, 44 B: what Wireless sends),
    so that the sender can meet constraints FS's message alone breaks (a departure from the paper). The
    network has one output per action; the reward -L_t / L^th counts the bytes the action sent."""
    select: str = "best_feasible"
    """Which network to keep: 'last' (the paper) or 'best_feasible' (of the networks at the end of the last
    ``select_last`` episodes, the one with the least load among those that meet the constraint on every
    selection run, replayed greedily on the selection episodes, the validation split in a sweep, under
    channel seeds of their own).

    Why this value: decision record 0031 (docs/decisions/)."""
    select_last: int = 6
    """The snapshots the selection tries: the networks at the end of the last this many episodes (why: see
    ``episodes``)."""
    select_seeds: int = 2
    select_margin: float = 0.8
    """A snapshot counts as meeting the constraint when its worst selection run's increase is at most this
    share of the allowed one.

    Why this value: decision record 0030 (docs/decisions/)."""
    weight_average: float = 0.999
    """Keep an exponential moving average of the online network's weights, updated after every gradient step
    with this weight on the old average (0: off, the paper); the snapshots (and the kept network) are then the
    average's, not the online network's, which still acts and learns (a departure from the paper: Polyak
    averaging of the evaluated weights). The average starts at the initial weights: with 0.999, a training of
    fewer than a few thousand gradient steps (a test's tiny budget) keeps a network close to them; use 0 there.

    Why this value: decision records 0015 and 0016 (docs/decisions/): the same time constant in slots
    (1 000 steps of 8 slots, 2 000 of 4)."""
    seed: int = 0
    """Seeds the network initialisation, exploration and replay sampling."""

    def __post_init__(self) -> None:
        if self.lagrangian not in ("pid", "integral"):
            raise ConfigError(f"lagrangian must be 'pid' or 'integral', got {self.lagrangian!r}")
        if self.loss not in ("mse", "huber"):
            raise ConfigError(f"loss must be 'mse' or 'huber', got {self.loss!r}")
        if not 0 < self.target_margin <= 1:
            raise ConfigError(f"target_margin must be in (0, 1], got {self.target_margin!r}")
        if not 0 < self.p_smoothing <= 1:
            raise ConfigError(f"p_smoothing must be in (0, 1], got {self.p_smoothing!r}")
        if not self.cost_clip > 0:
            raise ConfigError("cost_clip must be > 0")
        if self.select not in ("last", "best_feasible"):
            raise ConfigError(f"select must be 'last' or 'best_feasible', got {self.select!r}")
        if not 0 <= self.weight_average < 1:
            raise ConfigError(f"weight_average must be in [0, 1), got {self.weight_average!r}")
        if self.select_last < 1 or self.select_seeds < 1:
            raise ConfigError("select_last and select_seeds must be >= 1")
        if self.state not in STATE_LAYOUTS:
            raise ConfigError(f"state layout must be one of {', '.join(STATE_LAYOUTS)}, got {self.state!r}")
        if self.actions not in ACTION_SETS:
            raise ConfigError(f"action set must be one of {', '.join(ACTION_SETS)}, got {self.actions!r}")
        for name in ("memory", "batch_size", "target_period", "update_every", "episodes", "parallel"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"PPDQN {name} must be >= 1")
        if not (0 < self.gamma < 1 and self.lr > 0 and 0 <= self.eps_end <= self.eps_start <= 1):
            raise ConfigError("PPDQN needs 0 < gamma < 1, lr > 0 and 0 <= eps_end <= eps_start <= 1")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def epsilon(cfg: PPDQNConfig, episode: int) -> float:
    """Exploration rate of an episode (0-based): linear from eps_start to eps_end, then flat."""
    span = max(1, round(cfg.eps_decay_fraction * cfg.episodes) - 1)
    frac = min(1.0, episode / span)
    return cfg.eps_start + (cfg.eps_end - cfg.eps_start) * frac


class PIDLagrangian:
    """Two multipliers (angle, velocity) updated once per episode (Eq. PID or the classical rule)."""

    def __init__(self, cfg: PPDQNConfig):
        self.cfg = cfg
        self.lam = np.full(2, float(cfg.lambda_init))
        self.integral = np.zeros(2)
        self.prev_error: np.ndarray | None = None
        self.smooth: np.ndarray | None = None

    def update(self, mean_error: np.ndarray, bound: np.ndarray) -> np.ndarray:
        """One episode's average errors and constraint bounds (same units) -> new lambdas."""
        e = np.asarray(mean_error, float)
        c = np.asarray(bound, float)
        vc = self.cfg.violation_clip
        delta = np.clip(e - c, -vc, vc)
        if self.cfg.lagrangian == "integral":
            self.lam = np.maximum(self.lam + delta, 0.0)
        else:
            self.integral = np.clip(self.integral + delta, 0.0, self.cfg.integral_max)
            # the P term sees the bounded violation averaged over episodes (the episode's own with p_smoothing 1)
            a = self.cfg.p_smoothing
            prop = delta if self.smooth is None else a * delta + (1 - a) * self.smooth
            self.smooth = prop
            deriv = np.clip(e - self.prev_error, 0.0, vc) if self.prev_error is not None else np.zeros(2)
            self.lam = np.maximum(self.cfg.kp * prop + self.cfg.ki * self.integral + self.cfg.kd * deriv, 0.0)
        self.prev_error = e
        return self.lam.copy()


class ReplayMemory:
    """Ring buffer of transitions (s, a, reward, costs, lambdas at the time, s').

    The reward and the two costs (in units of the allowed increase) are kept apart so that the objective
    r - lambda . C can be formed with the multipliers of the slot (the paper) or the current ones
    (``PPDQNConfig.relabel_costs``)."""

    def __init__(self, size: int, rng: np.random.Generator, dim: int = STATE_DIM):
        self.s = np.zeros((size, dim), np.float32)
        self.s2 = np.zeros((size, dim), np.float32)
        self.a = np.zeros(size, np.int64)
        self.r = np.zeros((size, 3), np.float32)
        self.lam = np.zeros((size, 2), np.float32)
        self.size, self.n, self.pos, self.rng = size, 0, 0, rng

    def add(self, s, a, r, s2, costs=None, lam=None) -> None:
        """``r``: rewards (k,); ``costs``: (k, 2) or None; ``lam``: the multipliers in force (2,)."""
        k = len(a)
        # a slice unless the ring wraps (the same rows as the modular index, without building it)
        idx: slice | np.ndarray = (slice(self.pos, self.pos + k) if self.pos + k <= self.size
                                   else (self.pos + np.arange(k)) % self.size)
        self.s[idx], self.a[idx], self.s2[idx] = s, a, s2
        self.r[idx, 0] = r
        self.r[idx, 1:] = 0.0 if costs is None else costs
        self.lam[idx] = 0.0 if lam is None else lam
        self.pos = int((self.pos + k) % self.size)
        self.n = min(self.size, self.n + k)

    def sample(self, k: int, lam=None, normalise: bool = False):
        """``(s, a, objective, s')`` for k random transitions; ``lam`` replaces the stored multipliers."""
        idx = self.rng.integers(0, self.n, k)
        lm = self.lam[idx] if lam is None else np.broadcast_to(np.asarray(lam, np.float32), (k, 2))
        rc = self.r[idx]  # reward and costs, one gather
        obj = rc[:, 0] - (lm * rc[:, 1:]).sum(axis=1)
        if normalise:
            obj = obj / (1.0 + lm.sum(axis=1))
        return self.s[idx], self.a[idx], obj.astype(np.float32), self.s2[idx]


def make_network(cfg: PPDQNConfig):
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    layers, width = [], STATE_DIMS[cfg.state]
    for h in cfg.hidden:
        layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
        width = h
    layers.append(torch.nn.Linear(width, N_ACTIONS[cfg.actions]))
    net = torch.nn.Sequential(*layers)
    net.action_codes = ACTION_SETS[cfg.actions]  # type: ignore[assignment]  # output index -> code (DQNPolicy)
    return net


def action_codes(net: Any) -> np.ndarray:
    """The action code of each of a network's outputs (``int8``): its action set's, as :func:`make_network`
    recorded it; a network built elsewhere with 2 or 3 outputs has the 'paper' or 'full' set."""
    codes = getattr(net, "action_codes", None)
    if codes is None:
        n = int(net[-1].out_features)
        codes = ACTION_SETS["paper" if n == 2 else "full"]
    return np.asarray(codes, dtype=np.int8)


def forward(x, layers):
    """The network's Q values for ``x`` from its ``(weight, bias)`` tensors: the same operations as calling the
    ``torch.nn.Sequential`` (linear, ReLU, ..., linear) without the modules' per-call overhead."""
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    last = len(layers) - 1
    for k, (w, b) in enumerate(layers):
        x = torch.nn.functional.linear(x, w, b)
        if k < last:
            x = torch.relu(x)
    return x


class RMSprop:
    """RMSProp with torch's defaults (alpha 0.99, eps 1e-8; no momentum, not centred): the tensor operations
    of ``torch.optim.RMSprop``'s single-tensor path in the same order, without the optimiser's per-step
    machinery (about a fifth of a gradient step of this small network on one core), each operation applied to
    every tensor in one ``torch._foreach_*`` call. Gives torch's weights bit for bit (``tests/test_ppdqn.py``)."""

    def __init__(self, params, lr: float, alpha: float = 0.99, eps: float = 1e-8):
        import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

        self.params = list(params)
        self.lr, self.alpha, self.eps = float(lr), float(alpha), float(eps)
        self.square_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]

    def step(self, grads) -> None:
        """One update with the gradients of ``params`` (in their order)."""
        import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

        grads = list(grads)
        if len(grads) != len(self.params):
            raise GscError(f"RMSprop.step got {len(grads)} gradients for {len(self.params)} parameters")
        with torch.no_grad():
            # the single-tensor path's operations, each over all tensors in one call (the same arithmetic)
            sq = self.square_avg
            torch._foreach_mul_(sq, self.alpha)
            torch._foreach_addcmul_(sq, grads, grads, value=1 - self.alpha)
            denom = torch._foreach_sqrt(sq)
            torch._foreach_add_(denom, self.eps)
            torch._foreach_addcdiv_(self.params, grads, denom, value=-self.lr)


def td_gradients(s, a, y, layers, huber: bool = True) -> list:
    """Gradients of the TD loss mean(L(Q(s)[a] - y)) with respect to the network's ``(weight, bias)`` tensors
    ``layers`` (linear, ReLU, ..., linear), in the order of ``net.parameters()``.

    L is the Huber loss (smooth L1, beta 1) or the squared error. Written out as the operations torch's
    autograd runs for this network (the loss's and ReLU's backward kernels, ``grad.t() @ input`` for a
    weight, ``grad.sum(0)`` for a bias, ``grad @ weight`` for a layer's input), without building a graph:
    the same gradients bit for bit (``tests/test_ppdqn.py``) at about two thirds of the cost.
    """
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    with torch.no_grad():
        acts = [s]  # each layer's input, then the Q values
        x = s
        last = len(layers) - 1
        for k, (w, b) in enumerate(layers):
            x = torch.nn.functional.linear(x, w, b)
            if k < last:
                x = torch.relu(x)
            acts.append(x)
        idx = a[:, None]
        d = x.gather(1, idx).squeeze(1) - y
        n = d.numel()
        # dL/dq of the mean: smooth L1's backward, clamp(d, -1, 1) / n, or the squared error's, 2 d / n
        g_q = torch.clamp(d, -1.0, 1.0) * (1.0 / n) if huber else d * (2.0 / n)
        g = torch.zeros_like(x).scatter_(1, idx, g_q[:, None])  # gather's backward
        grads: list = []
        for k in range(last, -1, -1):
            w, _ = layers[k]
            grads[:0] = [g.t().mm(acts[k]), g.sum(0)]
            if k > 0:
                g = torch.ops.aten.threshold_backward(g.mm(w), acts[k], 0.0)  # through linear, then ReLU
        return grads


def td_targets(r, s2, gamma: float, target_net):
    """r + gamma max_a Q_target(s', a) (the cost is already in r), for a batch."""
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    with torch.no_grad():
        return r + gamma * target_net(s2).max(dim=1).values


class DQNPolicy(TemporalPolicy):
    """The policy of a network (greedy, or epsilon-greedy for training), as a temporal policy of the env.

    ``decide`` reads the view's state (Sec. IV-B: ``observation`` columns 0-14, and 15 with the staleness
    layout) and keeps it and the action taken in ``last_obs`` and ``last_action`` for the replay memory.
    The network's outputs tell its action set (2: the paper's, ``decide`` returns the send mask, True:
    :data:`~gsc_replay.env.ACTION_FS`; 3: 'full', ``decide`` returns the action codes, ``int8``).
    """

    name = "ppdqn"

    def __init__(self, net: Any, epsilon: float = 0.0, rng: np.random.Generator | None = None,
                 state: str | None = None):
        import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

        self.net = net
        # The network's input width tells its state layout (15: paper, 16: staleness).
        self.dim = STATE_DIMS[state] if state is not None else int(net[0].in_features)
        self.n_actions = int(net[-1].out_features)
        if self.n_actions not in N_ACTIONS.values():
            raise GscError(f"a DQN policy's network has one output per action (2 or 3), not {self.n_actions}")
        self.codes = action_codes(net)
        # the paper's set gates by a send mask (True: FS's message); the others by the env's action codes
        self.mask = tuple(self.codes) == ACTION_SETS["paper"]
        self.epsilon = epsilon
        self.rng = rng or np.random.default_rng(0)
        self.last_obs: np.ndarray | None = None
        self.last_action: np.ndarray | None = None
        # NumPy views of the weights (they share memory with the parameters, so they follow every optimiser
        # step): a forward pass of a few rows costs ~10 us instead of torch's ~60 us of call overhead.
        self._layers = [(m.weight.detach().numpy(), m.bias.detach().numpy())
                        for m in net if isinstance(m, torch.nn.Linear)]

    def reset(self, view: SenderView, rows: np.ndarray) -> None:
        self.last_obs = self.last_action = None

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs[:, :self.dim], dtype=np.float32)
        last = len(self._layers) - 1
        for k, (w, b) in enumerate(self._layers):
            x = x @ w.T
            x += b
            if k < last:
                np.maximum(x, 0.0, out=x)
        return x

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        obs = view.observation(rows)[:, :self.dim]
        action = self.act(obs)
        self.last_obs, self.last_action = obs, action
        return action == ACTION_FS if self.mask else self.codes[action]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions as indices into the network's action set (with 'paper' and 'full' the index is the code: 0
        drop, 1 FS's message, 2 the full message; with 'no_fs' 1 is the full message), ``int (k,)``, for the
        states ``obs`` ``(k, >= dim)`` (training hands in the state it already built for the replay memory;
        ``decide`` reads it from the view)."""
        if self.epsilon > 0:
            # exploration: one uniform draw per row, then one random action per row (this draw order is
            # part of a training run's seed)
            k = len(obs)
            explore = self.rng.random(k) < self.epsilon
            random = self.rng.integers(0, self.n_actions, k)
            if np.count_nonzero(explore) == k:  # every row explores: no greedy action is taken
                return random
            return np.where(explore, random, self.q_values(obs).argmax(axis=1))
        return self.q_values(obs).argmax(axis=1)


class DQNBank:
    """Several networks of one architecture run greedily side by side in one replay, each on its own rows: the
    members (:attr:`members`, one :class:`~gsc_replay.env.TemporalPolicy` a network, in order) share one forward
    pass per slot over the stacked weights.

    ``np.matmul`` over ``(networks, rows, width)`` stacks makes, for each network, the BLAS call that
    :meth:`DQNPolicy.q_values` makes for its rows (the same shapes, strides and transposition), and the bias
    and ReLU are elementwise: the decisions are those of a :class:`DQNPolicy` per network, bit for bit
    (``tests/test_ppdqn.py``), for one forward pass a slot instead of one per network. The weights are copied
    when the bank is made (later changes to the networks do not reach it). All members run in the same
    replays: each is reset before the first slot, and the bank's pass covers the rows every member was last
    reset with.
    """

    def __init__(self, nets: Sequence[Any], state: str | None = None):
        pols = [DQNPolicy(n, state=state) for n in nets]
        if not pols:
            raise GscError("a DQN bank needs at least one network")
        shapes = [[w.shape for w, _ in p._layers] for p in pols]
        if any(sh != shapes[0] for sh in shapes) or any(p.dim != pols[0].dim for p in pols):
            raise GscError("the networks of a DQN bank must have one architecture and state layout")
        self.dim = pols[0].dim
        if any(tuple(p.codes) != tuple(pols[0].codes) for p in pols):
            raise GscError("the networks of a DQN bank must have one action set")
        self.mask, self.action_codes = pols[0].mask, pols[0].codes  # see DQNPolicy
        n_layers = len(pols[0]._layers)
        # (networks, out, in) stacks, read transposed: each network's slice has the strides of its ``w.T``
        self._wt = [np.stack([p._layers[k][0] for p in pols]).transpose(0, 2, 1) for k in range(n_layers)]
        self._b = [np.stack([p._layers[k][1] for p in pols])[:, None, :] for k in range(n_layers)]
        self._single = pols  # for members whose row counts differ (no common stack)
        self._rows: list[np.ndarray] = [np.zeros(0, np.intp) for _ in pols]
        self._all_rows = np.zeros(0, np.intp)
        self._t: int | None = None
        self._actions: list[np.ndarray] = []
        self._flat: np.ndarray = np.zeros(0, dtype=bool)
        self._flat_t: int | None = None
        self.members: list[TemporalPolicy] = [_BankMember(self, i) for i in range(len(pols))]

    def _reset(self, i: int, rows: np.ndarray) -> None:
        self._rows[i] = np.asarray(rows)
        self._all_rows = np.concatenate(self._rows)
        self._t = self._flat_t = None

    @property
    def all_rows(self) -> np.ndarray:
        """The rows the members were last reset with, member after member: those of :meth:`decide_all`."""
        return self._all_rows

    def decide_all(self, view: SenderView) -> np.ndarray:
        """Every member's decisions in this slot, member after member (for :attr:`all_rows`): one call in
        place of one ``decide`` per member (see :func:`gsc_replay.replay.replay_episodes`)."""
        self._decide(view, 0)
        if self._flat_t != self._t:
            self._flat = np.concatenate(self._actions)
            self._flat_t = self._t
        return self._flat

    def _decide(self, view: SenderView, i: int) -> np.ndarray:
        if self._t != view.t:
            rows = self._rows
            k = len(rows[0])
            if all(len(r) == k for r in rows):
                obs = view.observation(self._all_rows)[:, :self.dim]
                x = np.asarray(obs, dtype=np.float32).reshape(len(rows), k, self.dim)
                last = len(self._wt) - 1
                for j, (wt, b) in enumerate(zip(self._wt, self._b, strict=True)):
                    x = np.matmul(x, wt)
                    x += b
                    if j < last:
                        np.maximum(x, 0.0, out=x)
                best = x.argmax(axis=2)
                self._actions = list(best == ACTION_FS if self.mask else self.action_codes[best])
            else:
                best_rows = [p.q_values(view.observation(r)).argmax(axis=1) for p, r in zip(self._single, rows,
                                                                                           strict=True)]
                self._actions = [b == ACTION_FS if self.mask else self.action_codes[b] for b in best_rows]
            self._t = view.t
        return self._actions[i]


class _BankMember(TemporalPolicy):
    """One network of a :class:`DQNBank`: a greedy temporal policy whose decisions the bank makes."""

    name = "ppdqn"

    def __init__(self, bank: DQNBank, index: int):
        self.bank, self.index = bank, index

    @property
    def shared_decider(self) -> DQNBank:
        """The bank that decides for all its members at once (:meth:`DQNBank.decide_all`)."""
        return self.bank

    def reset(self, view: SenderView, rows: np.ndarray) -> None:
        self.bank._reset(self.index, rows)

    def decide(self, view: SenderView, rows: np.ndarray) -> np.ndarray:
        return self.bank._decide(view, self.index)


@dataclass
class TrainResult:
    net: Any
    curves: list[dict] = field(default_factory=list)
    lambdas: np.ndarray | None = None
    selection: dict | None = None
    """With ``select = 'best_feasible'``: the snapshots tried on the selection runs and which was kept."""


def train(trajs: Sequence[Trajectory], constraint: Constraint, cfg: PPDQNConfig = PPDQNConfig(),
          replay_cfg: ReplayConfig | None = None, channel_seeds: Iterable[int] | None = None,
          progress: Callable[[dict], object] | None = None,
          select_trajs: Sequence[Trajectory] | None = None) -> TrainResult:
    """Train a PPDQN policy on training episodes under training channel seeds.

    Args:
        trajs: training trajectories (cycled through, one per episode).
        constraint: the allowed error increase over Wireless.
        cfg: hyperparameters.
        replay_cfg: channel, FS and twin settings (:class:`gsc_replay.env.ReplayConfig`).
        channel_seeds: iterator of channel seeds for training (must not overlap evaluation seeds).
        progress: called with each episode's curve record.
        select_trajs: the episodes the snapshot selection replays (the validation split); None: ``trajs``.

    A relative constraint (:attr:`Constraint.relative`) allows a share of the Wireless twin's own error: the
    costs are then in units of that share of each training episode's Wireless error (measured once, before
    training, under one channel seed of the training seeds), and each episode's bound is its Wireless twins'
    errors times (1 + target_margin x the share).

    Returns:
        The trained network and per-episode curves (lambda1, lambda2, cumulative load, average errors, return).
    """
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    if not trajs:
        raise GscError("no training episodes")
    replay_cfg = replay_cfg or ReplayConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 0xD9])
    net, target = make_network(cfg), make_network(cfg)
    target.load_state_dict(net.state_dict())
    params = list(net.parameters())
    opt = RMSprop(params, lr=cfg.lr)
    averaged = [x.detach().clone() for x in params] if cfg.weight_average > 0 else None
    layers = [(m.weight, m.bias) for m in net if isinstance(m, torch.nn.Linear)]
    target_layers = [(m.weight, m.bias) for m in target if isinstance(m, torch.nn.Linear)]

    def target_q(x):  # load_state_dict copies into these tensors, so they follow every target update
        return forward(x, target_layers)

    huber = cfg.loss == "huber"
    batch_n = cfg.batch_size * cfg.update_every
    dim = STATE_DIMS[cfg.state]
    memory = ReplayMemory(cfg.memory, rng, dim)
    pid = PIDLagrangian(cfg)
    seeds_iter = iter(channel_seeds) if channel_seeds is not None else iter(range(10_000, 10**9))
    share = np.array([constraint.delta_q, constraint.delta_dq])
    if constraint.relative:
        ref_seed = next(seeds_iter)
        scales = [share * _wireless_errors(t, ref_seed, replay_cfg) for t in trajs]
    else:
        scales = [share] * len(trajs)
    steps = 0
    result = TrainResult(net)
    P = cfg.parallel
    snapshots: list[tuple[int, dict]] = []
    for ep in range(cfg.episodes):
        traj = trajs[ep % len(trajs)]
        scale = scales[ep % len(trajs)]
        seeds = [next(seeds_iter) for _ in range(P)]
        rows = [RowSpec("ppdqn", s, k, "fs", gated=True) for k, s in enumerate(seeds)] + [
            RowSpec("wireless", s, k, "wireless") for k, s in enumerate(seeds)]
        env = ReplayEnv(traj, rows, seeds, replay_cfg)
        view = env.reset()
        learners = np.arange(P)  # the learning rows; rows P..2P-1 are their Wireless twins (the constraint)
        eps = epsilon(cfg, ep)
        policy = DQNPolicy(net, eps, rng, cfg.state)
        policy.reset(view, learners)
        lam = pid.lam.copy()
        sum_e = np.zeros((2 * P, 2))
        load = np.zeros(P)
        ret = np.zeros(P)
        full = env.full_bytes + env.header_bytes
        # the paper's set gates by a send mask; the 'full' set by the env's action codes (int8)
        codes = cfg.actions != "paper"
        code_of = np.asarray(ACTION_SETS[cfg.actions], dtype=np.int8)  # output index -> action code
        send = np.ones(2 * P, dtype=np.int8 if codes else bool)
        scale_q, scale_dq = float(scale[0]), float(scale[1])
        # S_t (Sec. IV-B): the learners are the env's first P rows; the env's own observation (what the view
        # hands out as copies) is read directly, since the loop drives the env
        obs = env.observation()[:P, :dim].astype(np.float32)
        for t in range(env.n):
            action = policy.act(obs)  # decide() on the state already built for the memory
            send[:P] = code_of[action] if codes else action == ACTION_FS
            step = env.step(send)
            nbytes, e_q, e_dq = step.nbytes, step.e_q, step.e_dq
            sum_e[:, 0] += e_q
            sum_e[:, 1] += e_dq
            reward = -nbytes[:P] / full  # -L_t / L^th (44 B, plus any header): the bytes the action sent
            costs = np.empty((P, 2))
            costs[:, 0] = e_q[:P] / scale_q  # errors in units of Delta
            costs[:, 1] = e_dq[:P] / scale_dq
            load += nbytes[:P]
            ret += reward - costs @ lam  # C_t = lambda1 e_q + lambda2 e_dq
            # S_{t+1}: the view is at slot t + 1 now (after the last slot, the log's last sample stands in)
            nxt = env.observation()[:P, :dim].astype(np.float32)
            if cfg.cost_clip < float("inf"):
                costs = np.minimum(costs, cfg.cost_clip)
            memory.add(obs, action, reward, nxt, costs, lam)
            obs = nxt
            if t % cfg.update_every == 0 and memory.n >= batch_n:
                batch = memory.sample(batch_n, lam if cfg.relabel_costs else None, cfg.normalise_objective)
                s, a, r, s2 = (torch.from_numpy(x) for x in batch)  # as_tensor's tensors (shared memory)
                y = td_targets(r, s2, cfg.gamma, target_q)
                opt.step(td_gradients(s, a, y, layers, huber))  # autograd's gradients of the TD loss
                if averaged is not None:
                    with torch.no_grad():
                        torch._foreach_lerp_(averaged, params, 1.0 - cfg.weight_average)
                steps += 1
                if steps % cfg.target_period == 0:
                    target.load_state_dict(net.state_dict())
        mean_e = sum_e / env.n  # (2P, 2)
        learn, wl = mean_e[:P], mean_e[P:]
        # the constraint the PID aims at, in units of Delta: Wireless plus target_margin x the allowed increase
        allowed = share * wl if constraint.relative else scale
        bound = (wl + cfg.target_margin * allowed) / scale
        avg = (learn / scale).mean(axis=0)
        lam_new = pid.update(avg, bound.mean(axis=0))
        rec = {
            "episode": ep,
            "epsilon": eps,
            "lambda1": float(lam[0]),
            "lambda2": float(lam[1]),
            "lambda1_next": float(lam_new[0]),
            "lambda2_next": float(lam_new[1]),
            "cumulative_load_bytes": float(load.mean()),
            "load_reduction_pct": float(100 * (1 - load.mean() / (full * env.n))),
            "mean_angle_error": float(learn[:, 0].mean()),
            "mean_velocity_error": float(learn[:, 1].mean()),
            "angle_increase_pct": float(100 * (learn[:, 0] - wl[:, 0]).mean()),
            "velocity_increase_pct": float(100 * (learn[:, 1] - wl[:, 1]).mean()),
            "return": float(ret.mean()),
            "gradient_steps": steps,
            "log": traj.source.get("path"),
            "channel_seeds": seeds,
        }
        result.curves.append(rec)
        if progress is not None:
            progress(rec)
        if cfg.select == "best_feasible" and ep >= cfg.episodes - cfg.select_last:
            snapshots.append((ep, _weights(net, averaged)))
    result.lambdas = pid.lam.copy()
    if averaged is not None:
        net.load_state_dict(_weights(net, averaged))  # the kept network is the average's (selection may pick another)
    if cfg.select == "best_feasible" and snapshots:
        result.selection = _select_snapshot(net, snapshots, select_trajs or trajs, constraint, cfg, replay_cfg)
    return result


def _weights(net: Any, averaged: list | None) -> dict:
    """A copy of ``net``'s state dict, or of the averaged weights in its layout (the parameters in their order)."""
    state = net.state_dict()
    if averaged is None:
        return {k: v.detach().clone() for k, v in state.items()}
    return {k: a.clone() for k, a in zip(state, averaged, strict=True)}  # strict: one tensor per entry


def _wireless_errors(traj: Trajectory, seed: int, replay_cfg: ReplayConfig) -> np.ndarray:
    """The Wireless twin's mean angle and velocity errors on one episode under one channel seed."""
    rec = replay(traj, ("wireless",), [seed], replay_cfg)["variants"]["wireless"]["per_seed"][0]
    return np.array([rec["mean_angle_error"], rec["mean_velocity_error"]])


SELECT_SEED_BASE = 500_000
"""Channel seeds of the snapshot-selection runs (disjoint from evaluation, 0 up, training, 10 000 up, and
baseline tuning, 600 000 up); the k-th selection episode adds k x
:data:`gsc_replay.results.EPISODE_SEED_STRIDE`, so that every (episode, seed) pair has its own channel."""

def _select_snapshot(net: Any, snapshots: list[tuple[int, dict]], trajs: Sequence[Trajectory], constraint: Constraint,
                     cfg: PPDQNConfig, replay_cfg: ReplayConfig) -> dict:
    """Keep the snapshot with the least load among those meeting the constraint on every selection run.

    Each snapshot (the network at the end of one of the last ``select_last`` episodes) is replayed greedily,
    with no learning, on every selection episode (the validation split in a sweep) under ``select_seeds``
    channel seeds of their own. If none
    meets the constraint on every run, the one with the smallest worst violation is kept and the record says so.
    Loads ``net`` with the kept weights.
    """
    seeds = list(range(SELECT_SEED_BASE, SELECT_SEED_BASE + cfg.select_seeds))
    nets = []
    for _, state in snapshots:
        n = copy.deepcopy(net)
        n.load_state_dict(state)
        nets.append(n)
    names = [f"ep{ep}" for ep, _ in snapshots]
    # per episode, one forward pass a slot for all snapshots (the decisions of one DQNPolicy each, bit for bit);
    # the episodes side by side, one twin batch for all (the records of one replay() each)
    pols: list[dict[str, TemporalPolicy]] = [dict(zip(names, DQNBank(nets, cfg.state).members, strict=True))
                                             for _ in trajs]
    recs = replay_episodes(trajs, ("wireless", *names),
                           [[s + i * EPISODE_SEED_STRIDE for s in seeds] for i in range(len(trajs))], replay_cfg, pols)
    runs: dict[str, list[dict]] = {k: [x for r in recs for x in r[k]] for k in names}
    rows: list[dict[str, Any]] = []
    for (ep, _), k in zip(snapshots, names, strict=True):  # one policy per snapshot
        worst = max(worst_share(x, constraint) for x in runs[k])
        rows.append({"episode": ep, "load_reduction_pct": float(np.mean([x["load_reduction_pct"] for x in runs[k]])),
                     "worst_increase_over_allowed": float(worst), "feasible": bool(worst <= cfg.select_margin)})
    feasible = [r for r in rows if r["feasible"]]
    kept = max(feasible, key=lambda r: r["load_reduction_pct"]) if feasible else min(
        rows, key=lambda r: r["worst_increase_over_allowed"])
    net.load_state_dict(dict(snapshots)[kept["episode"]])
    return {"kept_episode": kept["episode"], "any_feasible": bool(feasible), "channel_seeds": seeds,
            "episodes": [t.source.get("path") for t in trajs], "episode_seed_stride": EPISODE_SEED_STRIDE,
            "candidates": rows}


def save_checkpoint(path: str | Path, net, meta: dict) -> None:
    """State dict to ``path`` and a JSON sidecar ``path.json`` (task, state layout, config with its action set,
    constraint, ...)."""
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(net.state_dict(), buf)
    atomic_write(path, lambda f: f.write(buf.getvalue()))
    state = meta.get("config", {}).get("state", "paper")
    side = {"checkpoint_version": CHECKPOINT_VERSION, "state_layout": STATE_LAYOUTS[state],
            "state_dim": STATE_DIMS[state], **meta}
    # standard JSON: the config's unbounded integral_max (inf) is null
    atomic_write(path.with_suffix(path.suffix + ".json"), lambda f: f.write(json_text(side) + "\n"),
                 binary=False)


def load_checkpoint(path: str | Path, task: str | None = None, state: str | None = None,
                    actions: str | None = None):
    """Load a checkpoint (``torch.load(weights_only=True)``); refuse another task, state layout or action set.

    The sidecar's ``state`` names the layout the network reads (``sidecar["state"]``), ``actions`` its action
    set (``config.actions``; a sidecar without it, written before the setting existed, is the paper's).

    Returns:
        ``(net, sidecar)``.

    Raises:
        GscError: missing, corrupt or mismatched checkpoint.
    """
    import torch  # noqa: PLC0415 - optional heavy dependency (the learn extra), see the module imports

    path = Path(path)
    side_path = path.with_suffix(path.suffix + ".json")
    if not path.exists() or not side_path.exists():
        raise GscError(f"checkpoint {path} or its sidecar {side_path.name} is missing")
    side = load_json(side_path, "checkpoint sidecar", error=GscError)
    check_regular_file(path, "checkpoint", error=GscError)  # torch.load would block on a FIFO
    if not isinstance(side, dict) or not isinstance(side.get("config", {}), dict):
        raise GscError(f"checkpoint sidecar {side_path}: expected an object with a 'config' object, found "
                       f"{type(side).__name__}")
    layouts = {v: k for k, v in STATE_LAYOUTS.items()}
    if side.get("checkpoint_version") != CHECKPOINT_VERSION or side.get("state_layout") not in layouts:
        raise GscError(f"checkpoint {path.name} has state layout {side.get('state_layout')!r}; "
                       f"this gsc-replay knows {' or '.join(repr(x) for x in STATE_LAYOUTS.values())}")
    if state is not None and layouts[side["state_layout"]] != state:
        raise GscError(f"checkpoint {path.name} uses the {layouts[side['state_layout']]!r} state layout, "
                       f"not {state!r}")
    if task is not None and side.get("task") != task:
        raise GscError(f"checkpoint {path.name} was trained on task {side.get('task')!r}, not {task!r}")
    action_set = side.get("config", {}).get("actions", "paper")
    if action_set not in ACTION_SETS:
        raise GscError(f"checkpoint sidecar {side_path}: field config.actions is {action_set!r}; expected "
                       f"{' or '.join(repr(x) for x in ACTION_SETS)}")
    if actions is not None and action_set != actions:
        raise GscError(f"checkpoint {path.name} uses the {action_set!r} action set, not {actions!r}")
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a damaged file
        raise GscError(f"checkpoint {path} cannot be read ({type(exc).__name__}); train it again") from None
    hidden = side.get("config", {}).get("hidden", [128, 128])
    if (not isinstance(hidden, list) or not 1 <= len(hidden) <= 8
            or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096 for h in hidden)):
        raise GscError(f"checkpoint sidecar {side_path}: field config.hidden is {hidden!r}; expected 1 to 8 layer "
                       "sizes, whole numbers from 1 to 4096")
    # the weights' shapes must be the sidecar's before a network is built: no allocation the file does not hold
    width = STATE_DIMS[layouts[side["state_layout"]]]
    for k, h in enumerate([*hidden, N_ACTIONS[action_set]]):
        w = state.get(f"{2 * k}.weight") if isinstance(state, dict) else None
        if getattr(w, "shape", None) != (h, width):
            raise GscError(f"checkpoint {path} does not fit its sidecar's config.hidden {hidden} (layer {k + 1}: "
                           f"weights {tuple(getattr(w, 'shape', ())) or 'missing'}, expected {(h, width)})")
        width = h
    cfg = PPDQNConfig(hidden=tuple(hidden), state=layouts[side["state_layout"]], actions=action_set)
    net = make_network(cfg)
    try:
        net.load_state_dict(state)
    except Exception as exc:  # noqa: BLE001
        raise GscError(f"checkpoint {path} does not fit the network ({exc})") from None
    side["state"] = layouts[side["state_layout"]]
    side["actions"] = action_set
    return net, side
