"""Every seed records: a draw the arm cannot perform is drawn again from the seed, before anything is simulated,
and a seed whose own draw is feasible keeps it (and so the bytes of its episode)."""

from __future__ import annotations

import numpy as np
import pytest

from gsc_replay.config import TASKS
from gsc_replay.errors import InfeasibleSeedError
from gsc_replay.logs import mcap_reader as R
from tests.test_cli import one_line_error, run

pytest.importorskip("pybullet")
from gsc_replay.recorders import scene as S
from gsc_replay.recorders import tasks
from gsc_replay.recorders.planner import PlanError
from gsc_replay.recorders.tasks import MAX_ATTEMPTS, draw_episode, plan_episode

SPREAD_SEEDS = range(0, 1000, 17)
"""59 seeds spread over 0-999 (a step prime to 16, so that every combination of the discrete levels that
``seed % 16`` sets comes up)."""

PUSH_PULL_REDRAWN = (20, 22, 26, 28, 40, 44, 901)
"""push_pull seeds whose own draw is infeasible: an unreachable via point (20-44, 901) ..."""
PUSH_PULL_PULL_OUT_OF_REACH = 61
"""... and one whose pull comes too close to the arm's base for the Cartesian IK, after the grasp."""


@pytest.mark.parametrize("task", list(TASKS))
def test_every_seed_plans_a_feasible_episode(task):
    """Plan only (no simulation) 59 seeds spread over 0-999 of the task: each has a feasible draw within
    MAX_ATTEMPTS, every redraw keeps the seed's discrete levels, and the object starts within its documented range.

    Planning all of 0-999 of every task takes 4.5 to 6 minutes on one core (the Cartesian segments run the IK at
    every 1 ms slot: 0.04 s a pick_toss plan, 0.09 s pick_place, 0.13 s push_pull), so this test plans a fixed
    spread of 59 seeds per task instead (about 15 s for the three tasks on an idle core). All 3000 were planned
    once, the same way, when the redraw was written: 116 needed a redraw (push_pull 114, pick_toss 2, pick_place
    0), and none needed more than 5 draws.
    """
    nominal = S.CUBE_A_M if task != "push_pull" else np.array([S.DRAWER_FRONT_X_M - S.HANDLE_STANDOFF_M, 0.0])
    for seed in SPREAD_SEEDS:
        drawn = plan_episode(task, seed)
        own = draw_episode(task, seed)[2]
        assert drawn.variation.hand_flip == own.hand_flip
        assert abs(drawn.variation.elbow_rad - own.elbow_rad) <= 0.1 + 1e-12
        assert np.all(np.abs(drawn.start_m[:2] - nominal[:2]) <= S.OBJECT_RANGE_M + 1e-12)
        assert drawn.plan.n_slots > 0


@pytest.mark.parametrize("task", list(TASKS))
def test_default_dataset_seeds_keep_their_own_draw(task):
    """Seeds 0-15 (the default dataset, pinned by sha256) are feasible at their own draw, so they keep it."""
    for seed in range(16):
        drawn = plan_episode(task, seed)
        start, yaw, _var = draw_episode(task, seed)
        assert drawn.attempt == 0, (task, seed)
        assert drawn.start_m.tobytes() == start.tobytes() and drawn.yaw == yaw


def test_infeasible_draws_are_drawn_again():
    """A seed whose own draw is infeasible gets the first feasible redraw, the same one every time; redraws
    differ from the seed's own draw in the object's start and the script's continuous factors."""
    for seed in PUSH_PULL_REDRAWN:
        start, _yaw, var = draw_episode("push_pull", seed)
        with pytest.raises(PlanError, match="IK did not converge"):
            tasks.plan_task("push_pull", start, var)
        drawn = plan_episode("push_pull", seed)
        assert drawn.attempt >= 1
        again = draw_episode("push_pull", seed, drawn.attempt)
        assert again[0].tobytes() == drawn.start_m.tobytes() and again[2] == drawn.variation
        assert not np.array_equal(drawn.start_m, start) and drawn.variation.via_m != var.via_m
    start, _yaw, var = draw_episode("push_pull", PUSH_PULL_PULL_OUT_OF_REACH)
    with pytest.raises(PlanError, match=r"target \[0\.27"):
        tasks.plan_task("push_pull", start, var)
    assert plan_episode("push_pull", PUSH_PULL_PULL_OUT_OF_REACH).attempt >= 1


def test_a_seed_without_a_feasible_draw_is_one_line_error(tmp_path, monkeypatch):
    """After MAX_ATTEMPTS infeasible draws the recorder gives up with its own error, which names the task, the
    seed and why; the command prints it on one line (no traceback) and writes nothing."""
    calls = []

    def unreachable(task, start_m, var=None, yaw=0.0):
        calls.append(start_m)
        raise PlanError("IK did not converge for target [9.0, 9.0, 9.0]")

    monkeypatch.setattr(tasks, "plan_task", unreachable)
    with pytest.raises(InfeasibleSeedError, match=r"^push_pull seed 901: none of 64 draws .* IK did not converge"):
        plan_episode("push_pull", 901)
    assert len(calls) == MAX_ATTEMPTS == 64
    assert len({c.tobytes() for c in calls}) == MAX_ATTEMPTS  # every draw another start
    out = tmp_path / "x.mcap"
    line = one_line_error(run("record", "--task", "pick_toss", "--seed", 7, "--out", out))
    assert line.startswith("error: pick_toss seed 7: none of 64 draws") and not out.exists()


def test_previously_infeasible_seed_records_and_succeeds(tmp_path):
    """push_pull seed 901's own draw has an unreachable via point; it records its first redraw, and the task
    succeeds (``record`` exits 0, not 3). The file says which draw it is; the seeds' own draws say nothing."""
    out = tmp_path / "push_pull_seed901.mcap"
    result = run("record", "--task", "push_pull", "--seed", 901, "--out", out)
    assert result.exit_code == 0, result.output
    assert "task succeeded" in result.output
    meta = R.episode_metadata(R.read_index(out))
    assert meta["success"] == "true" and meta["variation_attempt"] == "1"
    start = draw_episode("push_pull", 901, 1)[0]
    assert meta["object_start_m"] == ",".join(f"{v:.6f}" for v in start)
