"""MPC helper: split a plan into actions to execute and the next warm start; a closed loop on a toy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmvae.planning import CEMPlanner, MPCController, Plan, PlanProblem, RecedingHorizon, split_plan
from wmvae.planning.mpc import elites_for

from planning_toys import LinearToyModel


def _plan(actions_normalized: np.ndarray) -> Plan:
    t, a = actions_normalized.shape
    return Plan(
        actions=actions_normalized * 2.0,
        actions_normalized=actions_normalized,
        total_cost=0.0, goal_cost=0.0, novelty_cost=0.0, novelty=np.zeros(t, np.float32),
        iterations=1, stop_reason="iterations", wall_time_s=0.0, seed=0,
        final_mean=actions_normalized, final_std=np.ones((t, a), np.float32),
        elite_indices=np.zeros(1, np.int64), elite_costs=np.zeros(1),
    )


def test_split_plan_executes_the_head_and_shifts_the_rest_into_a_padded_warm_start():
    normalized = np.arange(10, dtype=np.float32).reshape(5, 2)
    step = split_plan(_plan(normalized), execute=2)
    np.testing.assert_array_equal(step.actions, normalized[:2] * 2.0)
    np.testing.assert_array_equal(step.actions_normalized, normalized[:2])
    np.testing.assert_array_equal(step.warm_start, np.concatenate([normalized[2:], np.zeros((2, 2), np.float32)]))
    assert split_plan(_plan(normalized), execute=5).warm_start.shape == (5, 2)
    assert not split_plan(_plan(normalized), execute=5).warm_start.any()
    np.testing.assert_array_equal(split_plan(_plan(normalized), execute=1, horizon=2).warm_start, normalized[1:3])


@pytest.mark.parametrize("execute", [0, 6])
def test_split_plan_rejects_an_impossible_execute_count(execute):
    with pytest.raises(ValueError, match="execute"):
        split_plan(_plan(np.zeros((5, 2), np.float32)), execute=execute)


def _recording(planner: CEMPlanner) -> tuple:
    """A plan function for MPCController that plans with ``planner`` and keeps every problem it got."""
    seen: list[PlanProblem] = []

    def plan_fn(problem: PlanProblem) -> Plan:
        seen.append(problem)
        return planner.plan([problem])[0]

    return plan_fn, seen


def test_mpc_closed_loop_reaches_the_goal_and_warm_starts_each_replan():
    model = LinearToyModel(torch.eye(2), latent_shape=(1, 2), action_low=-0.5, action_high=0.5)
    goal = torch.tensor([[1.5, -1.0]])
    plan_fn, seen = _recording(CEMPlanner(model))
    controller = MPCController(plan_fn, execute=2)
    z = torch.zeros(1, 2)
    for step in range(4):
        problem = PlanProblem(z, goal, horizon=4, samples=48, topk=6, iterations=8, seed=step)
        out = controller.act(problem)
        assert out.actions.shape == (2, 2) and np.all(np.abs(out.actions) <= np.float32(0.5))
        # The "environment" is the toy's own dynamics: execute the actions, observe.
        z = model.rollout(z[None], torch.as_tensor(out.actions_normalized)[None])[0, -1]
    assert float((z - goal).square().mean()) < 1e-2
    assert seen[0].warm_start is None
    assert all(p.warm_start is not None and p.warm_start.shape == (4, 2) for p in seen[1:])
    controller.reset()
    assert controller.warm_start is None


def test_mpc_controller_accepts_a_planner_directly():
    model = LinearToyModel(torch.eye(2), latent_shape=(1, 2), action_low=-1.0, action_high=1.0)
    controller = MPCController(CEMPlanner(model), execute=3)
    out = controller.act(PlanProblem(torch.zeros(1, 2), torch.ones(1, 2), horizon=2, samples=16, topk=4, iterations=3))
    assert out.actions.shape == (2, 2)  # execute is capped at the horizon
    assert controller.warm_start.shape == (2, 2) and not controller.warm_start.any()
    with pytest.raises(ValueError, match="execute"):
        MPCController(CEMPlanner(model), execute=0)


def test_receding_horizon_spends_the_budget_and_carries_the_unexecuted_remainder():
    schedule = RecedingHorizon(3, execute=2, budget=5)
    seen = []
    while not schedule.done:
        turn = schedule.turn()
        seen.append((turn.horizon, turn.execute, None if turn.warm_start is None else turn.warm_start[:, 0].tolist()))
        plan = np.arange(turn.horizon, dtype=np.float32)[:, None] + 10 * len(seen)  # (T, 1): row i holds 10 * n + i
        schedule.advance(plan, turn.execute)
    # 2 + 2 + 1 actions; each warm start is what the previous plan left unexecuted.
    assert seen == [(3, 2, None), (3, 2, [12.0]), (3, 1, [22.0])]
    assert schedule.executed == 5
    with pytest.raises(RuntimeError, match="budget"):
        schedule.turn()
    schedule.reset()
    assert not schedule.done and schedule.turn().warm_start is None


def test_a_shrinking_horizon_plans_only_as_far_as_the_budget_left():
    schedule = RecedingHorizon(3, execute=1, budget=4, shrink=True)
    horizons = []
    while not schedule.done:
        turn = schedule.turn()
        horizons.append(turn.horizon)
        schedule.advance(np.zeros((turn.horizon, 2), np.float32), turn.execute)
        if turn.warm_start is not None:
            assert len(turn.warm_start) <= turn.horizon  # the remainder is truncated to the horizon
    assert horizons == [3, 3, 2, 1]


@pytest.mark.parametrize(
    "kwargs, match",
    [({"horizon": 0}, "horizon"), ({"horizon": 2, "execute": 0}, "execute"), ({"horizon": 2, "budget": 0}, "budget"),
     ({"horizon": 2, "shrink": True}, "needs a budget")],
)
def test_receding_horizon_rejects_impossible_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RecedingHorizon(**kwargs)


def test_receding_horizon_rejects_an_executed_count_the_plan_does_not_have():
    schedule = RecedingHorizon(2, execute=1)
    with pytest.raises(ValueError, match="executed"):
        schedule.advance(np.zeros((2, 4), np.float32), 3)


def test_receding_horizon_shifts_the_elites_as_it_shifts_the_remainder():
    schedule = RecedingHorizon(3, execute=1, budget=3)
    turn = schedule.turn()
    assert turn.warm_elites is None
    elites = np.arange(12, dtype=np.float32).reshape(2, 3, 2)
    schedule.advance(np.zeros((3, 2), np.float32), 1, elites)
    np.testing.assert_array_equal(schedule.turn().warm_elites, elites[:, 1:])
    schedule.advance(np.zeros((3, 2), np.float32), 1)  # a plan without elites forgets them
    assert schedule.turn().warm_elites is None
    schedule.reset()
    assert schedule.elite_remainder is None
    with pytest.raises(ValueError, match="elites must be"):
        RecedingHorizon(3, execute=1).advance(np.zeros((3, 2), np.float32), 1, np.zeros((3, 2), np.float32))


def test_elites_for_keeps_at_most_samples_minus_one():
    elites = np.zeros((5, 2, 2), np.float32)
    assert elites_for(elites, 4).shape == (3, 2, 2)
    assert elites_for(elites, None) is elites and elites_for(elites, 1) is None and elites_for(None, 8) is None


def test_mpc_controller_carries_icem_elites_into_the_next_problem():
    model = LinearToyModel(torch.eye(2), latent_shape=(1, 2), action_low=-0.5, action_high=0.5)
    plan_fn, seen = _recording(CEMPlanner(model))
    controller = MPCController(plan_fn, execute=1)
    z = torch.zeros(1, 2)
    for step in range(3):
        out = controller.act(PlanProblem(z, torch.ones(1, 2), horizon=3, samples=16, topk=4, iterations=2, seed=step,
                                         planner="icem", options={"keep_elites": 0.5}))
        z = model.rollout(z[None], torch.as_tensor(out.actions_normalized)[None])[0, -1]
        np.testing.assert_array_equal(controller.warm_elites, out.plan.elites_normalized[:, 1:])
    assert seen[0].warm_elites is None
    assert all(p.warm_elites is not None and p.warm_elites.shape == (2, 2, 2) for p in seen[1:])
    controller.reset()
    assert controller.warm_elites is None
