"""Render, with matplotlib, what the shipped Foxglove layout shows for a replay file (Foxglove cannot run here).

    gsc-replay replay datasets/default/push_pull_seed0.mcap --seeds 0 --threads 1 --mcap-out /tmp/replay.mcap
    python examples/foxglove_preview.py /tmp/replay.mcap reports/foxglove-preview.png

Left: one frame of the physical arm (the log's ``/joint_states``) and each twin (``/twin/<v>/joint_states``),
drawn from the same URDF model through its joint origins, at the slot where the Wireless twin's angle error
is largest. Right: the layout's plots (angle and velocity error, bytes per slot) and FS's phase, from the same
file's topics.
"""

from __future__ import annotations

import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pinocchio as pin
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from gsc_replay import robot

VARIANTS = ("wired", "wireless", "fs")
COLORS = {"wired": "#1f77b4", "wireless": "#d62728", "fs": "#2ca02c"}


def read(path: str) -> dict[str, list]:
    want = {"/joint_states", "/twin/fs/phase"} | {f"/twin/{v}/{s}" for v in VARIANTS
                                                  for s in ("joint_states", "error/angle", "error/velocity",
                                                            "sent/bytes")}
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for _, ch, msg, dec in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=sorted(want)):
            out[ch.topic].append((msg.log_time, dec))
    return out


def arm_points(model, data, q: np.ndarray) -> np.ndarray:
    """``(8, 3)``: the base and the seven joint origins of configuration ``q`` (rad)."""
    pin.forwardKinematics(model, data, q)
    return np.array([data.oMi[i].translation for i in range(model.njoints)])


def main(src: str, out: str) -> None:
    m = read(src)
    t0 = m["/twin/wired/joint_states"][0][0]
    t_s = {v: np.array([t for t, _ in m[f"/twin/{v}/error/angle"]]) / 1e9 - t0 / 1e9 for v in VARIANTS}
    err = {v: np.array([d.data for _, d in m[f"/twin/{v}/error/angle"]]) for v in VARIANTS}
    k = int(np.argmax(err["wireless"]))
    model = robot.load_model(with_fingers=False)
    data = model.createData()
    phys = {t: np.array(d.position[:7]) for t, d in m["/joint_states"]}
    t_k = m["/twin/wired/joint_states"][k][0]
    q_phys = phys.get(t_k, np.array(m["/joint_states"][0][1].position[:7]))

    fig = plt.figure(figsize=(11, 5.2), dpi=80)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    p = arm_points(model, data, q_phys)
    ax.plot(*p.T, "-o", color="0.3", lw=6, alpha=0.35, label="physical arm (log)")
    for v in VARIANTS:
        q = np.array(m[f"/twin/{v}/joint_states"][k][1].position[:7])
        ax.plot(*arm_points(model, data, q).T, "-o", color=COLORS[v], lw=1.5, ms=3, label=f"twin: {v}")
    ax.set_title(f"3D panel, t = {t_s['wired'][k]:.3f} s (largest Wireless angle error)", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.view_init(elev=25, azim=135)
    panels = [("joint-angle error (normalised)", "error/angle"), ("joint-velocity error (normalised)",
                                                                 "error/velocity"),
              ("load: bytes per 1 ms slot", "sent/bytes")]
    for i, (title, suffix) in enumerate(panels):
        a = fig.add_subplot(4, 2, 2 * i + 2)
        for v in VARIANTS:
            y = np.array([d.data for _, d in m[f"/twin/{v}/{suffix}"]], dtype=float)
            a.plot(t_s[v], y, color=COLORS[v], lw=0.8, label=v)
        if suffix.startswith("error"):
            a.set_yscale("symlog", linthresh=1e-9)
        a.axvline(t_s["wired"][k], color="0.5", lw=0.6, ls=":")
        a.set_title(title, fontsize=8, loc="left")
        a.tick_params(labelsize=7)
    a = fig.add_subplot(4, 2, 8)
    names = [d.data for _, d in m["/twin/fs/phase"]]
    order = list(dict.fromkeys(names))
    a.scatter(t_s["fs"], [order.index(n) for n in names], s=1, color=COLORS["fs"])
    a.set_yticks(range(len(order)), order, fontsize=7)
    a.set_title("FS's phase (/twin/fs/phase)", fontsize=8, loc="left")
    a.set_xlabel("log time (s)", fontsize=8)
    a.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
