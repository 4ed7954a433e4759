"""The Levenberg-Marquardt planner: a linear toy's optimum in one step, bounds, the novelty
residuals, seeding, batching and chunking, row accounting, stopping and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmvae.planning import PlanProblem, plan_rows, widest_step
from wmvae.planning.gauss_newton import LMOptions, LMPlanner

from planning_toys import LinearToyModel, nearest_neighbour_novelty, slot_toy, upper_arc

pytestmark = pytest.mark.unit

GOAL = torch.tensor([[0.5, -0.4], [1.0, 0.3], [-0.8, 1.2]])


def _problem(**kwargs) -> PlanProblem:
    fields = dict(z_start=torch.zeros(1, 3, 2), z_goal=GOAL, horizon=3, samples=2, topk=2, iterations=3, seed=0, planner="lm")
    return PlanProblem(**{**fields, **kwargs})


def test_a_linear_model_is_solved_by_one_gauss_newton_step():
    planner = LMPlanner(slot_toy())
    plan = planner.plan([_problem(iterations=1, options={"damping": 1e-6})])[0]
    np.testing.assert_allclose(plan.actions, GOAL.numpy(), atol=1e-4)
    assert plan.total_cost == pytest.approx(plan.goal_cost) and plan.total_cost < 1e-8
    assert plan.iterations == 1 and plan.stop_reason == "iterations"
    # Rows: each restart itself, its P = 6 perturbed copies, and 3 damping trials.
    assert planner.stats.rows == 2 * (1 + 6 + 3) == plan_rows("lm", 2, 2, 1, LMOptions(damping=1e-6), parameters=6)
    assert planner.stats.backward_rows == 0


def test_later_iterations_cost_the_jacobian_and_the_trials_alone():
    planner = LMPlanner(slot_toy())
    state = planner.start(_problem(samples=3, iterations=4))
    assert state.next_step_rows == 3 * (1 + 6 + 3)
    planner.step([state])
    assert state.next_step_rows == 3 * (6 + 3)
    while not state.done:
        planner.step([state])
    assert planner.stats.rows == plan_rows("lm", 3, 2, 4, state.problem.options, parameters=6) == 3 * (1 + 4 * 9)
    assert widest_step(3, state.problem.options, parameters=6) == 3 * 7
    assert widest_step(3, LMOptions(seed_samples=64), parameters=6) == 64


def test_actions_stay_within_the_bounds_and_the_bound_is_reached():
    plan = LMPlanner(slot_toy()).plan([_problem(z_goal=GOAL * 10, iterations=6)])[0]  # beyond the bounds of 1.5
    assert np.all(np.abs(plan.actions) <= 1.5 + 1e-6)
    np.testing.assert_allclose(np.abs(plan.actions), 1.5, atol=1e-4)


def test_a_restart_on_the_upper_bound_differences_backwards():
    model = slot_toy()
    planner = LMPlanner(model)
    warm = torch.full((3, 2), 1.5)  # every number at the upper bound: forward steps would leave it
    plan = planner.plan([_problem(samples=1, topk=1, iterations=1, warm_start=warm, options={"damping": 1e-6})])[0]
    np.testing.assert_allclose(plan.actions, GOAL.numpy(), atol=1e-4)


def test_the_novelty_residuals_bend_the_route():
    start, goal = torch.zeros(1, 2), torch.tensor([[2.0, 0.0]])
    model = LinearToyModel(torch.eye(2), latent_shape=(1, 2), action_low=-1.5, action_high=1.5,
                           novelty_fn=nearest_neighbour_novelty(upper_arc()))
    planner = LMPlanner(model)

    def plan(w: float):
        problem = PlanProblem(start, goal, horizon=2, samples=8, topk=1, iterations=15, seed=1, novelty_weight=w,
                              planner="lm", init_std=0.3)
        return planner.plan([problem])[0]

    straight, bent = plan(0.0), plan(2.0)
    assert bent.actions[0, 1] > straight.actions[0, 1] + 0.2
    assert bent.novelty_cost > 0 and bent.total_cost == pytest.approx(bent.goal_cost + bent.novelty_cost)
    assert straight.novelty_cost == 0.0


def test_seed_samples_score_candidates_once_and_start_the_restarts_from_the_best():
    planner = LMPlanner(slot_toy())
    state = planner.start(_problem(samples=4, options={"seed_samples": 64}))
    assert state.actions.shape[0] == 64 and not state.seeded and state.next_step_rows == 64
    candidates = state.actions.clone()
    costs = ((candidates - GOAL).pow(2).sum(dim=(1, 2))) / 6  # the slot toy's eq. 4 cost
    planner.step([state])
    assert state.seeded and state.iteration == 0 and state.actions.shape[0] == 4
    torch.testing.assert_close(state.actions, candidates[torch.sort(costs, stable=True).indices[:4]])
    assert state.best_cost == pytest.approx(float(costs.min()), rel=1e-5)
    assert planner.stats.rows == 64
    planner.step([state])
    assert state.iteration == 1 and planner.stats.rows == 64 + 4 * (1 + 6 + 3)


def test_a_seeding_cem_hands_its_best_and_its_mean_to_the_restarts():
    from wmvae.planning import CEMPlanner

    options = {"seed_samples": 32, "seed_iterations": 3, "seed_topk": 4}
    problem = _problem(samples=3, iterations=2, options=options, z_goal=GOAL * 3)  # beyond the bounds: no exact solution
    cem = CEMPlanner(slot_toy()).plan([_problem(samples=32, topk=4, iterations=3, planner="cem", z_goal=GOAL * 3)])[0]
    planner = LMPlanner(slot_toy())
    state = planner.start(problem)
    rows = []
    for _ in range(3):  # the CEM's three iterations
        assert state.seeder is not None and not state.seeded
        rows.append(state.next_step_rows)
        planner.step([state])
    assert state.seeded and state.seeder is None and state.iteration == 0 and rows == [32, 32, 32]
    np.testing.assert_allclose(state.actions[0].numpy(), cem.actions_normalized, atol=1e-6)
    np.testing.assert_allclose(state.actions[1].numpy(), cem.final_mean, atol=1e-6)
    assert state.best_cost == pytest.approx(cem.total_cost)
    while not state.done:
        planner.step([state])
    assert state.result().total_cost <= cem.total_cost
    assert planner.stats.rows == plan_rows("lm", 3, 2, 2, problem.options, parameters=6) == 3 * 32 + 3 * (1 + 2 * 9)
    with pytest.raises(ValueError, match="seed_topk must be at most seed_samples = 4"):
        _problem(options={"seed_samples": 4, "seed_iterations": 2, "seed_topk": 8})


@pytest.mark.parametrize("chunk", [None, 5])
@pytest.mark.parametrize("seed_samples, seed_iterations", [(0, 1), (16, 1), (16, 2)])
def test_batched_and_chunked_plans_match_solo_plans(chunk, seed_samples, seed_iterations):
    options = {"seed_samples": seed_samples, "seed_iterations": seed_iterations, "seed_topk": 4}
    problems = [_problem(seed=s, samples=n, iterations=3, options=options, z_goal=GOAL * (1 + s)) for s, n in ((0, 4), (1, 6), (2, 3))]
    solo = [LMPlanner(slot_toy()).plan([p])[0] for p in problems]
    model = slot_toy()
    batched = LMPlanner(model, chunk=chunk).plan(problems)
    for a, b in zip(solo, batched):
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-6)
        assert a.total_cost == pytest.approx(b.total_cost, rel=1e-6, abs=1e-12)
    if chunk:
        assert max(model.rollout_rows) <= chunk


def test_a_lost_step_keeps_the_sequence_and_raises_its_damping():
    planner = LMPlanner(slot_toy())
    # Started on the optimum (cost 0): no trial can be lower, so each step is lost.
    state = planner.start(_problem(samples=1, topk=1, iterations=5, warm_start=GOAL, options={"damping": 1e-3}))
    planner.step([state])
    torch.testing.assert_close(state.actions, GOAL[None])
    assert float(state.damping[0]) == pytest.approx(1e-2)
    planner.step([state])
    assert float(state.damping[0]) == pytest.approx(1e-1) and state.result().total_cost == 0.0


def test_patience_stops_once_the_cost_stops_falling_and_cancel_stops_at_once():
    plan = LMPlanner(slot_toy()).plan([_problem(iterations=50, patience=2, min_improvement=1e-6)])[0]
    assert plan.stop_reason == "patience" and plan.iterations < 50
    planner = LMPlanner(slot_toy())
    state = planner.start(_problem())
    planner.step([state])
    state.cancel()
    assert state.done and state.result().stop_reason == "cancelled" and state.result().iterations == 1
    for options in ({"seed_samples": 16}, {"seed_samples": 16, "seed_iterations": 3, "seed_topk": 4}):
        seeding = planner.start(_problem(options=options))
        planner.step([seeding])  # the seeds alone (or the seeding CEM's first iteration)
        seeding.cancel()
        plan = seeding.result()  # the best seed, no elites yet
        assert plan.stop_reason == "cancelled" and plan.iterations == 0 and np.isfinite(plan.total_cost)
        assert plan.elite_costs.shape == (0,)


def test_misuse_and_bad_options_raise_value_errors():
    planner = LMPlanner(slot_toy())
    with pytest.raises(ValueError, match="not planned by Levenberg-Marquardt"):
        planner.start(_problem(planner="cem", options=None))
    with pytest.raises(ValueError, match=r"options.fd_step must be in \[1e-6, 1\]"):
        _problem(options={"fd_step": 0.0})
    with pytest.raises(ValueError, match=r"options.damping must be in \[1e-8, 1e6\]"):
        _problem(options={"damping": -1.0})
    with pytest.raises(ValueError, match=r"options.trials must be in \[1, 9\]"):
        _problem(options={"trials": 0})
    with pytest.raises(ValueError, match="options.trials must be an integer"):
        _problem(options={"trials": 2.5})
    with pytest.raises(ValueError, match="PlanProblem.options.seed_samples must be 0 or at least samples = 2"):
        _problem(options={"seed_samples": 1})
    with pytest.raises(RuntimeError, match="no iteration has run"):
        planner.start(_problem()).result()
    state = LMPlanner(slot_toy()).start(_problem())
    with pytest.raises(ValueError, match="did not start"):
        planner.step([state])
