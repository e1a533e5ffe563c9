"""Reconstruction error and load metrics (paper Sec. II-C, Eq. error; Table "Overall performance comparison").

e_q_t = (1/N_j) sum_k |q_t^k - q_hat_t^k| / (q_max^k - q_min^k), and likewise
e_dq_t with the velocity range q_dot_max - q_dot_min = 2 v_max. The paper's
formula is a signed mean, in which errors of opposite sign cancel; we take
absolute values (the mean absolute normalised error).

"Increase (%)" is the absolute difference from the Traditional Wireless
baseline under the same channel realisation, times 100, as in the paper's
table (1.926e-3 - 1.909e-3 -> 0.0017).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from gsc_replay import robot


def error_scales(desc: robot.RobotDescription | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joint position ranges (rad) and velocity ranges (rad/s) of the 7 arm joints, from the URDF (the Panda's,
    or the ``--urdf`` robot's ``desc``)."""
    lim = robot.arm_limits(desc)
    return lim["q_max"] - lim["q_min"], 2 * lim["v_max"]


# Student t quantiles t_{0.975, n-1} for small n; larger n use the normal quantile.
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
         10: 2.228, 11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110,
         18: 2.101, 19: 2.093, 20: 2.086, 24: 2.064, 29: 2.045, 39: 2.023, 49: 2.010, 99: 1.984}


def t_quantile_975(dof: int) -> float:
    if dof <= 0:
        return math.nan
    if dof in _T975:
        return _T975[dof]
    keys = sorted(_T975)
    for a, b in itertools.pairwise(keys):
        if a < dof < b:  # interpolate in 1/dof, accurate to ~1e-3
            wa, wb = 1 / a, 1 / b
            return _T975[a] + (_T975[b] - _T975[a]) * (1 / dof - wa) / (wb - wa)
    return 1.959964 + 2.4 / dof  # large dof


def mean_ci95(values) -> dict:
    """Mean and half-width of the 95 % confidence interval (Student t) over seeds."""
    x = np.asarray(values, dtype=float)
    n = x.size
    if n == 0:
        return {"mean": math.nan, "ci95": math.nan, "n": 0}
    if n == 1 or np.all(x == x[0]):
        return {"mean": float(x[0]), "ci95": 0.0, "n": int(n)}
    sd = float(x.std(ddof=1))
    return {"mean": float(x.mean()), "ci95": t_quantile_975(n - 1) * sd / math.sqrt(n), "n": int(n)}


def clustered_mean_ci95(values, clusters) -> dict:
    """Mean and 95 % interval half-width of runs that are grouped in clusters (e.g. channel seeds of episodes).

    Runs of one episode share its trajectory, so they are not independent draws of what a policy does on
    unseen episodes. The variance of the mean is the cluster-robust one (CR1),
    ``G / (G - 1) * sum_g (sum_{i in g} (x_i - mean))^2 / N^2``, with a Student t quantile on G - 1 degrees
    of freedom; with equal cluster sizes this is the t-interval over the G cluster means. With one cluster it
    falls back to :func:`mean_ci95` over the runs (an interval over channel seeds for that one episode).
    """
    x = np.asarray(values, dtype=float)
    g = np.asarray(list(clusters), dtype=object)
    if x.size != g.size:
        raise ValueError("values and clusters differ in length")
    labels = list(dict.fromkeys(g.tolist()))
    if len(labels) < 2:
        return {**mean_ci95(x), "clusters": len(labels)}
    n, G = x.size, len(labels)
    m = float(x.mean())
    sums = np.array([float((x[g == lab] - m).sum()) for lab in labels])
    var = G / (G - 1) * float((sums ** 2).sum()) / n ** 2
    return {"mean": m, "ci95": t_quantile_975(G - 1) * math.sqrt(var), "n": int(n), "clusters": G}
