"""Train Stable-Baselines3's DQN on the C-POMDP (``gsc_replay/TemporalSelection-v0``) and report what it learned.

    pip install 'gsc-replay[gym,rl]'
    python examples/sb3_dqn.py --steps 20000          # a few passes over the default pick-and-place log

SB3 maximises one reward, so the constraint enters as a fixed Lagrangian penalty: r_t - lambda * C_t with
C_t = info["cost"] (errors in units of the allowed increase). PPDQN (``gsc-replay train``) adapts lambda by
its PID controller instead. Training uses channel seeds from 10 000 up; the evaluation replays the log
greedily under channel seed 0, beside its Wireless twin, and prints the load reduction and the errors.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from stable_baselines3 import DQN
from stable_baselines3.common.logger import Logger

import gsc_replay.gym  # noqa: F401 - registers gsc_replay/TemporalSelection-v0
from gsc_replay.logs.trajectory import load_trajectory

LOG = Path(__file__).resolve().parent.parent / "datasets" / "default" / "pick_place_seed0.mcap"


class LagrangianReward(gymnasium.Wrapper[np.ndarray, np.int64, np.ndarray, np.int64]):
    """r_t - lambda * C_t, the cost read from ``info`` as a safe-RL environment reports it."""

    def __init__(self, env: gymnasium.Env[np.ndarray, np.int64], lam: float):
        super().__init__(env)
        self.lam = lam

    def step(self, action: np.int64) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) - self.lam * info["cost"], terminated, truncated, info


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, default=LOG)
    ap.add_argument("--constraint", default="strict")
    ap.add_argument("--steps", type=int, default=20_000, help="SB3 training steps (1 step = one 1 ms slot)")
    ap.add_argument("--slots", type=int, default=None, help="use only the log's first SLOTS slots")
    ap.add_argument("--lam", type=float, default=1.0, help="fixed multiplier of the cost")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    traj = load_trajectory(args.log).head(args.slots)
    env = gymnasium.make("gsc_replay/TemporalSelection-v0", log=traj, constraint=args.constraint)
    env.reset(seed=10_000)  # training channel seeds 10 000, 10 001, ...
    model = DQN("MlpPolicy", LagrangianReward(env, args.lam), learning_starts=200, buffer_size=50_000,
                exploration_fraction=0.3, train_freq=4, gamma=0.9, seed=args.seed, verbose=0)
    # a logger without outputs: SB3's default one makes an empty SB3-<time> directory in the temporary folder
    # on every learn(), even with verbose=0
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=args.steps)

    obs, _ = env.reset(seed=0)  # evaluation: channel seed 0, greedy
    done, info = False, dict[str, Any]()
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    m = info["episode_metrics"]
    print(f"{traj.n_slots} slots, channel seed 0, {args.constraint} constraint, {args.steps} training steps")
    print(f"load reduction {m['load_reduction_pct']:.1f} % against Wireless ({m['cumulative_load_bytes']:.0f} B)")
    print(f"angle error {m['mean_angle_error']:.3e} (Wireless {m['wireless_mean_angle_error']:.3e}, "
          f"increase {m['angle_error_increase_pct']:.5f} %)")
    print(f"velocity error {m['mean_velocity_error']:.3e} (Wireless {m['wireless_mean_velocity_error']:.3e}, "
          f"increase {m['velocity_error_increase_pct']:.5f} %)")
    print(f"constraint met: {m['constraint_met']}")
    return dict(m)


if __name__ == "__main__":
    main()
