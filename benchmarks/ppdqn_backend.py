"""One PPDQN training with the written-out gradient step against stock torch (autograd and torch.optim), in one run.

    python -m benchmarks.ppdqn_backend [--slots 2000] [--episodes 3] [--repeats 3] [--json FILE]

The training loop's gradient step is ``RMSprop(params).step(td_gradients(...))``: the TD loss's backward written
out, and RMSProp's single-tensor arithmetic applied with ``torch._foreach_*`` calls. The stock path computes the
same gradients with ``torch.autograd.grad`` and steps ``torch.optim.RMSprop`` (``tests/test_ppdqn.py`` shows
that both give the same weights bit for bit). Each repeat trains one policy both ways, alternately, on the first
``--slots`` slots of a default-dataset episode, in this process (one thread). Prints JSON: the median wall
seconds of each, their ratio and the share of a training the written-out path saves.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from benchmarks import emit

EPISODE = Path(__file__).resolve().parent.parent / "datasets" / "default" / "pick_place_seed0.mcap"


class StockRMSprop:
    """``torch.optim.RMSprop`` behind the written-out optimiser's interface (``step(grads)``)."""

    def __init__(self, params, lr: float, alpha: float = 0.99, eps: float = 1e-8):
        import torch

        self.params = list(params)
        self.opt = torch.optim.RMSprop(self.params, lr=lr, alpha=alpha, eps=eps)

    def step(self, grads) -> None:
        for p, g in zip(self.params, grads, strict=True):
            p.grad = g
        self.opt.step()


def stock_td_gradients(s, a, y, layers, huber: bool = True) -> list:
    """The TD loss's gradients by autograd."""
    import torch

    from gsc_replay.policies.ppdqn import forward

    params = [t for wb in layers for t in wb]
    q = forward(s, layers).gather(1, a[:, None]).squeeze(1)
    loss = (torch.nn.functional.smooth_l1_loss(q, y) if huber else torch.nn.functional.mse_loss(q, y))
    return list(torch.autograd.grad(loss, params))


@contextmanager
def stock() -> Iterator[None]:
    from gsc_replay.policies import ppdqn as P

    saved = P.RMSprop, P.td_gradients
    P.RMSprop, P.td_gradients = StockRMSprop, stock_td_gradients  # type: ignore[misc, assignment]
    try:
        yield
    finally:
        P.RMSprop, P.td_gradients = saved  # type: ignore[misc]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--slots", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    a = ap.parse_args(argv)
    import torch

    from gsc_replay.logs.trajectory import load_trajectory
    from gsc_replay.policies import ppdqn as P
    from gsc_replay.replay import ReplayConfig
    from gsc_replay.results import CONSTRAINTS

    torch.set_num_threads(1)
    traj = load_trajectory(EPISODE).head(a.slots)
    cfg = P.PPDQNConfig(episodes=a.episodes, parallel=4, memory=20_000, select="last")
    rcfg = ReplayConfig(threads=1)

    def one() -> tuple[float, list]:
        t = time.perf_counter()
        res = P.train([traj], CONSTRAINTS["relaxed"], cfg, rcfg, channel_seeds=iter(range(10_000, 20_000)))
        return time.perf_counter() - t, [p.detach().clone() for p in res.net.parameters()]

    times: dict[str, list[float]] = {"written_out": [], "stock": []}
    same = True
    for _ in range(a.repeats):
        t_ours, w_ours = one()
        with stock():
            t_stock, w_stock = one()
        times["written_out"].append(t_ours)
        times["stock"].append(t_stock)
        same = same and all(torch.equal(x, y) for x, y in zip(w_ours, w_stock, strict=True))
    med = {k: statistics.median(v) for k, v in times.items()}
    emit("benchmarks.ppdqn_backend", argv,
         {"slots": a.slots, "episodes": a.episodes, "repeats": a.repeats, "median_wall_s": med,
          "stock_over_written_out": med["stock"] / med["written_out"],
          "share_saved": 1 - med["written_out"] / med["stock"], "same_weights": same, "runs_s": times}, a.json)


if __name__ == "__main__":
    main()
