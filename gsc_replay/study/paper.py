"""The paper's published figures (Table "Overall performance comparison", simulations), for reference only.

These are the numbers printed in the paper (Chen et al., Goal-oriented Semantic Communication for Robot Arm
Reconstruction in Digital Twin: Feature and Temporal Selections; CITATION.cff); reports show them beside ours,
labelled as the paper's. Nothing in gsc-replay computes with them.
"""

from __future__ import annotations

# method -> (cumulative load B, load reduction %, avg angle error, angle incr. %, avg velocity error, vel. incr. %)
PAPER_TABLE = {
    "pick_place": {
        "Wired": (35112, None, 9.341e-6, None, 1.775e-6, None),
        "Wireless": (35112, 0.0, 1.909e-3, 0.0, 7.020e-3, 0.0),
        "FS": (22052, 37.2, 1.909e-3, 0.0, 7.021e-3, 0.0001),
        "FS&PPDQN(SC)": (14200, 59.5, 1.926e-3, 0.0017, 7.052e-3, 0.0032),
        "FS&PPDQN(RC)": (7176, 79.6, 2.108e-3, 0.0199, 7.506e-3, 0.0486),
    },
    "pick_toss": {
        "Wired": (29392, None, 3.013e-5, None, 7.479e-7, None),
        "Wireless": (29392, 0.0, 1.480e-3, 0.0, 5.978e-3, 0.0),
        "FS": (14476, 50.8, 1.481e-3, 0.0001, 5.980e-3, 0.0002),
        "FS&PPDQN(SC)": (8712, 70.4, 1.505e-3, 0.0025, 6.129e-3, 0.0051),
        "FS&PPDQN(RC)": (4060, 86.2, 1.687e-3, 0.0207, 6.501e-3, 0.0523),
    },
    "push_pull": {
        "Wired": (40700, None, 6.405e-5, None, 2.157e-6, None),
        "Wireless": (40700, 0.0, 1.279e-3, 0.0, 5.218e-3, 0.0),
        "FS": (25688, 36.8, 1.276e-3, -0.0003, 5.215e-3, -0.0003),
        "FS&PPDQN(SC)": (15760, 61.3, 1.295e-3, 0.0016, 5.270e-3, 0.0052),
        "FS&PPDQN(RC)": (7524, 81.5, 1.499e-3, 0.022, 5.718e-3, 0.05),
    },
}
PAPER_COLUMNS = ("Cumulative load (B)", "Load reduction (%)", "Avg angle error", "Angle err. incr. (%)",
                 "Avg velocity error", "Vel. err. incr. (%)")
