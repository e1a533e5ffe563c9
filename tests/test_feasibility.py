"""Every seed records: a draw the arm cannot perform is drawn again from the seed, before anything is simulated,
and a seed whose own draw is feasible keeps it (and so the bytes of its episode)."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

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

ALL_SEEDS = range(1000)
"""The seeds every task must record: 0-999."""

PUSH_PULL_REDRAWN = (20, 22, 26, 28, 40, 44, 901)
"""push_pull seeds whose own draw is infeasible: an unreachable via point (20-44, 901) ..."""
PUSH_PULL_PULL_OUT_OF_REACH = 61
"""... and one whose pull comes too close to the arm's base for the Cartesian IK, after the grasp."""


def plan_seeds(task: str, seeds: list[int]) -> list[tuple[int, int, bool, bool, bool, int]]:
    """Plan (no simulation) each seed of ``task``: its seed, the draw used, whether the draw keeps the seed's hand
    flip and its elbow level (within 0.1 rad), whether the object starts within its documented range, and the
    plan's length in slots. A worker of :func:`test_every_seed_plans_a_feasible_episode`."""
    nominal = S.CUBE_A_M if task != "push_pull" else np.array([S.DRAWER_FRONT_X_M - S.HANDLE_STANDOFF_M, 0.0])
    out = []
    for seed in seeds:
        drawn = plan_episode(task, seed)
        own = draw_episode(task, seed)[2]
        out.append((seed, drawn.attempt, drawn.variation.hand_flip == own.hand_flip,
                    bool(abs(drawn.variation.elbow_rad - own.elbow_rad) <= 0.1 + 1e-12),
                    bool(np.all(np.abs(drawn.start_m[:2] - nominal[:2]) <= S.OBJECT_RANGE_M + 1e-12)),
                    drawn.plan.n_slots))
    return out


@pytest.mark.slow
def test_every_seed_plans_a_feasible_episode():
    """Plan only (no simulation) every seed 0-999 of every task, in two processes: each has a feasible draw within
    MAX_ATTEMPTS (an infeasible seed raises InfeasibleSeedError here), every redraw keeps the seed's discrete
    levels, and the object starts within its documented range. The redraws are the documented ones: 114 of
    push_pull's seeds, 2 of pick_toss's, none of pick_place's, none needing more than 5 draws, and push_pull's
    known infeasible seeds among them. (About 5 minutes of CPU: the Cartesian segments run the IK at every 1 ms
    slot.)"""
    chunks = [(task, list(ALL_SEEDS[k::8])) for task in TASKS for k in range(8)]
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn")) as pool:
        done = list(pool.map(plan_seeds, *zip(*chunks, strict=True)))
    by_task: dict[str, dict[int, tuple[int, bool, bool, bool, int]]] = {t: {} for t in TASKS}
    for (task, _), rows in zip(chunks, done, strict=True):
        for seed, *rest in rows:
            by_task[task][seed] = tuple(rest)  # type: ignore[assignment]
    for task, rows in by_task.items():
        assert sorted(rows) == list(ALL_SEEDS), task
        bad = [(seed, r) for seed, r in rows.items() if not (r[1] and r[2] and r[3] and r[4] > 0)]
        assert bad == [], (task, bad[:5])
    redrawn = {t: sorted(s for s, r in rows.items() if r[0] > 0) for t, rows in by_task.items()}
    assert {t: len(v) for t, v in redrawn.items()} == {"pick_place": 0, "pick_toss": 2, "push_pull": 114}
    assert max(r[0] for rows in by_task.values() for r in rows.values()) <= 4  # at most 5 draws
    assert set(PUSH_PULL_REDRAWN) | {PUSH_PULL_PULL_OUT_OF_REACH} <= set(redrawn["push_pull"])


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
