from __future__ import annotations

from pathlib import Path

import pytest

from gsc_replay import numerics
from gsc_replay.logs.writer import write_episode
from tests.fixtures.episodes import make_episode


def pytest_configure(config: pytest.Config) -> None:
    """The suite runs as the gsc-replay command does: under the portable numerics' switches, so that the recorded
    episodes match the manifest on any x86-64 CPU. Started without them, pytest starts itself again here, with
    its output capture stopped first (the new process writes to the terminal, not to this one's capture files)."""
    if numerics.needs_reexec():
        capture = config.pluginmanager.getplugin("capturemanager")
        if capture is not None:
            capture.stop_global_capturing()
        numerics.reexec_if_needed()

REPO = Path(__file__).resolve().parent.parent
DEFAULT_DATASET = REPO / "datasets" / "default"
BUNDLED_DATASET = REPO / "datasets" / "bundled"
"""The bundled part of the default dataset (train seeds 0-2, validation 10, test 16 of each task): the sweeps and
training runs of the tests use it."""


@pytest.fixture
def synthetic_log(tmp_path):
    """A written synthetic episode and the data it was written from."""
    ep = make_episode(n_slots=75, seed=3)
    path = write_episode(tmp_path / "synthetic.mcap", ep)
    return path, ep


@pytest.fixture(scope="session")
def recorded_push_pull(tmp_path_factory):
    """A real recorded push_pull episode (seed 1) and its in-memory data."""
    pytest.importorskip("pybullet")
    from gsc_replay.recorders.record import record_episode  # noqa: PLC0415 - optional: the sim extra (PyBullet); skipped without it

    ep, outcome = record_episode("push_pull", 1)
    path = write_episode(tmp_path_factory.mktemp("rec") / "push_pull_seed1.mcap", ep)
    return path, ep, outcome


@pytest.fixture(scope="session", autouse=True)
def complete_default_dataset():
    """Record the default dataset's unbundled episodes once (about 30 s on two cores), as `gsc-replay sweep` does
    on first use; each is checked against the manifest's sha256."""
    try:
        from gsc_replay.recorders.build import complete_dataset  # noqa: PLC0415 - optional: the sim extra (PyBullet)
    except ImportError:
        return
    complete_dataset(DEFAULT_DATASET)
