"""The gradient-descent planner: the optimum of a linear toy, bounds, the novelty term's
gradient, batching, chunked backward passes, stopping and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmvae.planning import PlanProblem
from wmvae.planning.gradient import GDOptions, GradientPlanner, annealed_lr

from planning_toys import LinearToyModel, nearest_neighbour_novelty, slot_toy, upper_arc

pytestmark = pytest.mark.unit

GOAL = torch.tensor([[0.5, -0.4], [1.0, 0.3], [-0.8, 1.2]])


def _problem(**kwargs) -> PlanProblem:
    fields = dict(z_start=torch.zeros(1, 3, 2), z_goal=GOAL, horizon=3, samples=4, topk=2, iterations=80, seed=0,
                  planner="gd", options={"lr": 0.1})
    return PlanProblem(**{**fields, **kwargs})


def test_reaches_the_unique_optimum_and_reports_it_as_eq4_costs():
    plan = GradientPlanner(slot_toy()).plan([_problem(iterations=150)])[0]
    np.testing.assert_allclose(plan.actions, GOAL.numpy(), atol=0.01)
    assert plan.total_cost == pytest.approx(plan.goal_cost) and plan.total_cost < 1e-4
    assert plan.iterations == 150 and plan.stop_reason == "iterations" and len(plan.cost_history) == 150
    assert plan.elite_costs.shape == (2,) and plan.elite_costs[0] <= plan.elite_costs[1]


def test_actions_stay_within_the_bounds():
    far = GOAL * 10  # beyond the bounds of 1.5
    plan = GradientPlanner(slot_toy()).plan([_problem(z_goal=far)])[0]
    assert np.all(np.abs(plan.actions) <= 1.5 + 1e-6)
    np.testing.assert_allclose(np.abs(plan.actions), 1.5, atol=1e-3)


def test_the_novelty_gradient_bends_the_route():
    start, goal = torch.zeros(1, 2), torch.tensor([[2.0, 0.0]])
    model = LinearToyModel(torch.eye(2), latent_shape=(1, 2), action_low=-1.5, action_high=1.5,
                           novelty_fn=nearest_neighbour_novelty(upper_arc()))
    planner = GradientPlanner(model)

    def midpoint_height(w: float) -> float:
        problem = PlanProblem(start, goal, horizon=2, samples=8, topk=1, iterations=150, seed=1, novelty_weight=w,
                              planner="gd", options={"lr": 0.05}, init_std=0.3)
        return float(planner.plan([problem])[0].actions[0, 1])

    assert midpoint_height(2.0) > midpoint_height(0.0) + 0.2


def test_without_the_novelty_gradient_the_steps_follow_the_goal_cost_and_eq4_still_picks():
    start, goal = torch.zeros(1, 2), torch.tensor([[2.0, 0.0]])
    model = LinearToyModel(torch.eye(2), latent_shape=(1, 2), action_low=-1.5, action_high=1.5,
                           novelty_fn=nearest_neighbour_novelty(upper_arc()))
    planner = GradientPlanner(model)

    def plan(w: float, share: float):
        problem = PlanProblem(start, goal, horizon=2, samples=8, topk=1, iterations=150, seed=1, novelty_weight=w,
                              planner="gd", options={"lr": 0.05, "novelty_gradient": share}, init_std=0.3)
        return planner.plan([problem])[0]

    straight, undescended, bent = plan(0.0, 1.0), plan(2.0, 0.0), plan(2.0, 1.0)
    # The same descent as w = 0: restart 0 ends where it ends there ...
    np.testing.assert_allclose(undescended.final_mean, straight.final_mean, atol=1e-6)
    # ... while the plan's cost is eq. 4's, the term included, and only the full gradient bends the route.
    assert undescended.novelty_cost > 0 and undescended.total_cost == pytest.approx(undescended.goal_cost + undescended.novelty_cost)
    assert bent.actions[0, 1] > undescended.actions[0, 1] + 0.2


def test_the_cosine_schedule_runs_from_lr_to_lr_final_and_settles_nearer_the_optimum():
    options = GDOptions(lr=0.2, lr_final=0.05)
    assert annealed_lr(options, 1, 40) == pytest.approx(0.2)
    assert annealed_lr(options, 39, 40) == pytest.approx(0.01)  # the last step that is scored
    assert annealed_lr(options, 40, 40) == pytest.approx(0.01)
    assert annealed_lr(options, 10, 40) > annealed_lr(options, 20, 40) > annealed_lr(options, 30, 40)
    assert annealed_lr(GDOptions(lr=0.2), 30, 40) == 0.2
    planner = GradientPlanner(slot_toy())
    # A step size too large for the bowl: at a constant lr Adam circles the optimum.
    constant, annealed = (planner.plan([_problem(iterations=60, options={"lr": 1.0, "lr_final": f})])[0] for f in (1.0, 0.01))
    assert annealed.total_cost < constant.total_cost / 1.5


def test_seed_samples_score_candidates_once_and_start_the_restarts_from_the_best():
    planner = GradientPlanner(slot_toy())
    state = planner.start(_problem(samples=4, options={"lr": 0.1, "seed_samples": 64}))
    assert state.actions.shape[0] == 64 and not state.seeded
    candidates = state.actions.clone()
    costs = ((candidates - GOAL).pow(2).sum(dim=(1, 2))) / 6  # the slot toy's eq. 4 cost
    planner.step([state])
    assert state.seeded and state.iteration == 0 and state.actions.shape[0] == 4
    torch.testing.assert_close(state.actions, candidates[torch.sort(costs, stable=True).indices[:4]])
    assert state.best_cost == pytest.approx(float(costs.min()), rel=1e-5)
    assert planner.stats.rows == 64 and planner.stats.backward_rows == 0
    planner.step([state])
    assert state.iteration == 1 and planner.stats.rows == 68 and planner.stats.backward_rows == 4
    assert state.result().total_cost <= float(costs.min()) + 1e-9
    cancelled = planner.start(_problem(samples=4, options={"seed_samples": 64}))
    planner.step([cancelled])
    cancelled.cancel()  # after the seeding step alone: the best candidate is the plan
    plan = cancelled.result()
    assert plan.iterations == 0 and plan.stop_reason == "cancelled" and plan.total_cost == pytest.approx(float(costs.min()), rel=1e-5)


@pytest.mark.parametrize("chunk", [None, 4])
@pytest.mark.parametrize("seed_samples", [0, 16])
def test_batched_and_chunked_plans_match_solo_plans(chunk, seed_samples):
    options = {"lr": 0.1, "seed_samples": seed_samples, "lr_final": 0.2 if seed_samples else 1.0}
    problems = [_problem(seed=s, samples=n, iterations=20, options=options) for s, n in ((0, 4), (1, 6), (2, 3))]
    solo = [GradientPlanner(slot_toy()).plan([p])[0] for p in problems]
    model = slot_toy()
    batched = GradientPlanner(model, chunk=chunk).plan(problems)
    for a, b in zip(solo, batched):
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-6)
    if chunk:
        # chunk 4 / 4: one row per backward pass; the seeds' forward-only passes take the whole chunk
        assert max(model.rollout_rows) <= (4 if seed_samples else 1)


def test_patience_stops_once_the_cost_stops_falling_and_cancel_stops_at_once():
    plan = GradientPlanner(slot_toy()).plan([_problem(iterations=500, patience=3, min_improvement=1e-3)])[0]
    assert plan.stop_reason == "patience" and plan.iterations < 500
    planner = GradientPlanner(slot_toy())
    state = planner.start(_problem())
    planner.step([state])
    state.cancel()
    assert state.done and state.result().stop_reason == "cancelled" and state.result().iterations == 1


def test_misuse_and_bad_options_raise_value_errors():
    planner = GradientPlanner(slot_toy())
    with pytest.raises(ValueError, match="not planned by gradient descent"):
        planner.start(_problem(planner="cem", options=None))
    with pytest.raises(ValueError, match=r"options.lr must be in \(0, 10\]"):
        _problem(options={"lr": 0.0})
    with pytest.raises(ValueError, match=r"options.lr_final must be in \[0, 1\]"):
        _problem(options={"lr_final": 1.5})
    with pytest.raises(ValueError, match=r"options.novelty_gradient must be in \[0, 1\]"):
        _problem(options={"novelty_gradient": -0.5})
    with pytest.raises(ValueError, match="options.seed_samples must be an integer"):
        _problem(options={"seed_samples": 2.5})
    with pytest.raises(ValueError, match="PlanProblem.options.seed_samples must be 0 or at least samples = 4"):
        _problem(options={"seed_samples": 3})
    with pytest.raises(RuntimeError, match="no gradient step"):
        planner.start(_problem()).result()


def test_keep_elites_answers_the_last_evaluated_sequences_lowest_cost_first():
    plan = GradientPlanner(slot_toy()).plan([_problem(samples=4, topk=4, iterations=5, options={"keep_elites": 0.5})])[0]
    assert plan.elites.shape == plan.elites_normalized.shape == (2, 3, 2)
    assert plan.total_cost <= plan.elite_costs[0] <= plan.elite_costs[1]  # the best of any iteration, then the last's
    model = slot_toy()
    z = model.rollout(torch.zeros(2, 1, 3, 2), torch.as_tensor(plan.elites_normalized))[:, -1]
    np.testing.assert_allclose((z - GOAL).square().mean(dim=(1, 2)).numpy(), plan.elite_costs[:2], rtol=1e-5)  # as evaluated
    assert GradientPlanner(slot_toy()).plan([_problem(samples=4, topk=4, iterations=5)])[0].elites is None  # off by default
    with pytest.raises(ValueError, match="keep_elites"):
        _problem(options={"keep_elites": 1.5})
