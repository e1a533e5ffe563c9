"""gsc-replay: record, replay and compare goal-oriented semantic communication on robot-arm digital twins."""

from gsc_replay import numerics as _numerics

# Before anything of the package imports numpy or torch: their CPU dispatch fixed to portable code (and the
# same for every process started from here). gsc_replay.numerics says what and why.
_numerics.apply()

__version__ = "0.1.0"
