"""gsc-replay: record, replay and compare goal-oriented semantic communication on robot-arm digital twins."""

import os

__version__ = "0.1.0"

# Pinocchio's parallel algorithms (the twins' RNEA and ABA, ``ReplayConfig.threads``) run OpenMP regions of
# microseconds each slot. OpenMP's default waiting policy spins between them; on cores shared with other work a
# spinning thread holds a core that the thread being waited for needs, and a replay ran 17x slower than on one
# thread (docs/notebook.md, 'Replay: `OMP_WAIT_POLICY` = passive'). Passive waiting sleeps instead; it must be set
# before the OpenMP runtime loads (with the first import of pinocchio or torch), and a value the user set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")
