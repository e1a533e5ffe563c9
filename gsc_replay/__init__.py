"""gsc-replay: record, replay and compare goal-oriented semantic communication on robot-arm digital twins."""

__version__ = "0.1.0"
