"""Intervals, tests and aggregates for results with two random factors: training seeds and test episodes.

A learned sender's figure on a test split depends on which training seeds were drawn and on which episodes
were recorded; a reader wants it to hold for other seeds and other episodes. Each (training seed, episode)
cell holds the mean over that episode's channel seeds, and:

- :func:`two_way` resamples training seeds and episodes independently, with replacement (the *pigeonhole*
  bootstrap of a crossed design, Owen 2007, "The pigeonhole bootstrap", Ann. Appl. Stat. 1(2)). Its variance
  carries both factors' variance and their interaction, so a policy that only one training seed makes good, or
  that only one episode flatters, gets a wide interval. With one training seed (a baseline, or ``--train-seeds
  1``) it is the bootstrap over episodes. Small designs are enumerated exactly (every resample once, each with
  its probability), so hand-computed cases can check it.
- the p-value of a paired difference is the two-sided percentile-bootstrap one (twice the smaller share of
  resampled means on either side of zero), adjusted across the cells of a table by :func:`holm`.
- :func:`iqm_interval` and :func:`performance_profile` are the aggregates of Agarwal et al. 2021 ("Deep
  Reinforcement Learning at the Edge of the Statistical Precipice", NeurIPS; the ``rliable`` library): the
  interquartile mean over every run of every task, with a stratified bootstrap (runs resampled within each
  task), and the share of runs above each score threshold.

Why these and not t-intervals across seed means: docs/decisions/0041-two-way-intervals.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

N_BOOT = 2000
"""Resamples of every bootstrap (a design with at most this many distinct resamples is enumerated exactly)."""
LEVEL = 0.95
ALPHA = 0.05
"""Family-wise error rate of a table's verdicts (Holm)."""
BOOT_SEED = 20_061
"""Seed of every bootstrap's resampling (the figures are a function of the stored runs alone)."""


@dataclass(frozen=True)
class Interval:
    """A mean with its two-way bootstrap distribution's percentile interval and two-sided p-value (H0: 0)."""

    mean: float
    lo: float
    hi: float
    p: float
    rows: int
    """Training seeds (1 for a sender without)."""
    cols: int
    """Episodes."""
    exact: bool
    """Whether every resample was enumerated (else :data:`N_BOOT` drawn with :data:`BOOT_SEED`)."""

    @property
    def half_width(self) -> float:
        return (self.hi - self.lo) / 2

    def to_json(self) -> dict[str, float | int | bool]:
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi, "p": self.p, "seeds": self.rows,
                "episodes": self.cols, "exact": self.exact}


def _weights(n: int, draws: np.ndarray) -> np.ndarray:
    """Resample counts / n per draw: ``draws`` is (B, n) indices -> (B, n) weights summing to 1."""
    w = np.zeros((draws.shape[0], n))
    np.add.at(w, (np.arange(draws.shape[0])[:, None], draws), 1.0)
    return w / n


def pigeonhole_distribution(x: np.ndarray, n_boot: int = N_BOOT, seed: int = BOOT_SEED
                            ) -> tuple[np.ndarray, np.ndarray, bool]:
    """The bootstrap distribution of the mean of ``x`` (rows x columns, every cell present) when rows and
    columns are resampled independently with replacement: (means, probabilities, exact).

    Exact (every ordered resample of rows and of columns, each of probability ``1 / (R^R C^C)``) when there
    are at most ``n_boot`` of them; else ``n_boot`` draws, each of probability ``1 / n_boot``.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError("a two-way bootstrap needs a finite rows x columns array with every cell present")
    r, c = x.shape
    if r ** r * c ** c <= n_boot:
        rows = np.array(list(itertools.product(range(r), repeat=r)))
        cols = np.array(list(itertools.product(range(c), repeat=c)))
        wr, wc = _weights(r, rows), _weights(c, cols)
        means = np.einsum("ar,rc,bc->ab", wr, x, wc).ravel()
        return means, np.full(means.size, 1.0 / means.size), True
    rng = np.random.default_rng(seed)
    wr = _weights(r, rng.integers(0, r, size=(n_boot, r)))
    wc = _weights(c, rng.integers(0, c, size=(n_boot, c)))
    means = np.einsum("br,rc,bc->b", wr, x, wc)
    return means, np.full(n_boot, 1.0 / n_boot), False


def weighted_quantile(values: np.ndarray, probs: np.ndarray, q: float) -> float:
    """The smallest value whose cumulative probability reaches ``q`` (the inverse CDF; numpy's
    ``inverted_cdf`` for equal weights)."""
    order = np.argsort(values, kind="stable")
    v, cum = values[order], np.cumsum(probs[order])
    i = int(np.searchsorted(cum, q - 1e-12, side="left"))
    return float(v[min(i, v.size - 1)])


def two_way(x: np.ndarray, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Interval:
    """The mean of ``x`` (training seeds x episodes) with the pigeonhole bootstrap's percentile interval and
    the two-sided p-value of H0 "the mean is 0" (:func:`p_value`)."""
    x = np.asarray(x, dtype=float)
    means, probs, exact = pigeonhole_distribution(x, n_boot, seed)
    a = (1 - level) / 2
    return Interval(mean=float(x.mean()), lo=weighted_quantile(means, probs, a),
                    hi=weighted_quantile(means, probs, 1 - a), p=p_value(means, probs, exact), rows=x.shape[0],
                    cols=x.shape[1], exact=exact)


def p_value(means: np.ndarray, probs: np.ndarray, exact: bool = True) -> float:
    """Two-sided percentile-bootstrap p-value of H0 "0": twice the smaller probability of a resampled mean at
    or below 0 and at or above 0, at most 1 (a distribution all at 0 gives 1). Of ``B`` drawn resamples (not
    ``exact``) each side's share is ``(1 + count) / (B + 1)`` (Davison and Hinkley 1997, eq. 4.11), so that a
    finite number of draws never claims p = 0: at least ``2 / (B + 1)``."""
    below, above = means <= 0, means >= 0
    if exact:
        return min(1.0, 2 * min(float(probs[below].sum()), float(probs[above].sum())))
    b = means.size
    return min(1.0, 2 * min((1 + int(below.sum())) / (b + 1), (1 + int(above.sum())) / (b + 1)))


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjustment of a family of p-values (None: not tested, left out of the family).

    The i-th smallest of m p-values becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``; rejecting where the
    adjusted value is below alpha keeps the family-wise error rate at alpha (Holm 1979)."""
    idx = [i for i, p in enumerate(pvalues) if p is not None and not math.isnan(p)]
    m = len(idx)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda k: (pvalues[k], k))):
        p = pvalues[i]
        assert p is not None
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


def verdict(diff: float, p_adjusted: float | None, alpha: float = ALPHA, higher_is_better: bool = True) -> str:
    """``better`` / ``worse`` where the adjusted p-value is below ``alpha`` (by the sign of ``diff``), else
    ``level``; ``untested`` without a p-value."""
    if p_adjusted is None or math.isnan(p_adjusted):
        return "untested"
    if p_adjusted >= alpha or diff == 0:
        return "level"
    return "better" if (diff > 0) == higher_is_better else "worse"


def cell_matrix(cells: Mapping[tuple[int, str], float]) -> tuple[np.ndarray, list[int], list[str]]:
    """(training seed, episode) -> value as a seeds x episodes array (rows and columns sorted).

    Raises:
        ValueError: a cell of the crossed design is missing.
    """
    rows = sorted({k[0] for k in cells})
    cols = sorted({k[1] for k in cells})
    x = np.full((len(rows), len(cols)), np.nan)
    for (r, c), v in cells.items():
        x[rows.index(r), cols.index(c)] = v
    if np.isnan(x).any():
        raise ValueError("every training seed needs a value on every episode for a two-way interval")
    return x, rows, cols


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the values left after cutting ``floor(n / 4)`` from each end of the
    sorted values (``scipy.stats.trim_mean(x, 0.25)``, which rliable's ``aggregate_iqm`` is)."""
    v = np.sort(np.asarray(x, dtype=float).ravel())
    k = int(0.25 * v.size)
    return float(v[k:v.size - k].mean())


def iqm_interval(by_task: Sequence[np.ndarray], level: float = LEVEL, n_boot: int = N_BOOT,
                 seed: int = BOOT_SEED) -> tuple[float, float, float]:
    """The IQM over every run of every task, with a stratified-bootstrap percentile interval (each task's runs
    resampled with replacement within the task): (iqm, lo, hi)."""
    tasks = [np.asarray(t, dtype=float).ravel() for t in by_task]
    point = iqm(np.concatenate(tasks))
    rng = np.random.default_rng(seed)
    boots = np.empty(n_boot)
    for b in range(n_boot):
        boots[b] = iqm(np.concatenate([t[rng.integers(0, t.size, t.size)] for t in tasks]))
    a = (1 - level) / 2
    probs = np.full(n_boot, 1.0 / n_boot)
    return point, weighted_quantile(boots, probs, a), weighted_quantile(boots, probs, 1 - a)


def performance_profile(by_task: Sequence[np.ndarray], taus: Sequence[float]) -> np.ndarray:
    """Share of runs scoring above each threshold tau, each task weighted equally (rliable's run-score
    distribution: the mean over tasks of each task's share)."""
    tasks = [np.asarray(t, dtype=float).ravel() for t in by_task]
    return np.array([np.mean([np.mean(t > tau) for t in tasks]) for tau in taus])


__all__ = ["ALPHA", "BOOT_SEED", "LEVEL", "N_BOOT", "Interval", "cell_matrix", "holm", "iqm", "iqm_interval",
           "p_value", "performance_profile", "pigeonhole_distribution", "two_way", "verdict", "weighted_quantile"]
