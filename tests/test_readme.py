"""The README documents what the code declares."""

from __future__ import annotations

from gsc_replay.config import TASKS
from gsc_replay.logs import topics as T
from tests.conftest import REPO

README = (REPO / "README.md").read_text()


def test_every_topic_and_type_is_documented():
    for topic, msgtype in T.TOPIC_TYPES.items():
        assert f"| `{topic}` | `{msgtype}` |" in README


def test_ci_runs_the_readme_test_command():
    ci = (REPO / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert f"\n{ci}\n" in README


def test_every_task_and_phase_is_documented():
    for spec in TASKS.values():
        assert f"| `{spec.name}` | {', '.join(spec.phases)} |" in README
