"""iCEM, MPPI and the planner registry: coloured noise, the shrinking population, kept elites,
weighted refits, batching with CEM, option errors, and the Planner protocol."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmvae.planning import PLANNERS, CEMPlanner, ICEMOptions, MPPIOptions, PlanProblem, parse_options
from wmvae.planning.protocol import Planner
from wmvae.planning.sampling import OptionError, colored_noise

from planning_toys import slot_toy

pytestmark = pytest.mark.unit


def _lag1_correlation(x: torch.Tensor) -> float:
    """Mean correlation of consecutive steps of (S, T, A) noise."""
    a, b = x[:, :-1].reshape(-1), x[:, 1:].reshape(-1)
    return float(torch.corrcoef(torch.stack([a, b]))[0, 1])


@pytest.mark.parametrize("horizon", [1, 2, 5, 8])
def test_colored_noise_has_unit_variance_and_more_correlation_with_beta(horizon):
    g = torch.Generator().manual_seed(0)
    white = colored_noise(20_000, horizon, 2, 0.0, g)
    pink = colored_noise(20_000, horizon, 2, 2.0, g)
    assert white.shape == pink.shape == (20_000, horizon, 2)
    assert abs(float(pink.var(dim=0).mean()) - 1.0) < 0.05
    if horizon >= 5:
        assert _lag1_correlation(white) < 0.05 < 0.3 < _lag1_correlation(pink)


def test_population_shrinks_to_twice_topk_and_elites_are_kept():
    options = ICEMOptions(population_decay=2.0, keep_elites=0.5)
    assert [options.population(64, 4, i) for i in range(5)] == [64, 32, 16, 8, 8]
    assert options.kept_elites(8) == 4
    cem = parse_options("cem", None)
    assert cem.population(64, 4, 3) == 64 and cem.kept_elites(8) == 0


def test_icem_rolls_out_fewer_rows_and_still_reaches_the_optimum():
    goal = torch.tensor([[0.5, -0.4], [1.0, 0.3], [-0.8, 1.2]])
    rows = {}
    plans = {}
    for name, options in (("cem", None), ("icem", {"population_decay": 1.5})):
        model = slot_toy()
        planner = CEMPlanner(model)
        problem = PlanProblem(torch.zeros(1, 3, 2), goal, horizon=3, samples=200, topk=20, iterations=12, seed=3,
                              planner=name, options=options)
        plans[name] = planner.plan([problem])[0]
        rows[name] = sum(model.rollout_rows)
    assert rows["icem"] < 0.5 * rows["cem"]
    for plan in plans.values():
        np.testing.assert_allclose(plan.actions, goal.numpy(), atol=0.05)


def test_kept_elites_join_the_next_iteration():
    model = slot_toy()
    planner = CEMPlanner(model)
    problem = PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=32, topk=8, iterations=3,
                          planner="icem", options={"keep_elites": 0.5, "population_decay": 1.0})
    state = planner.start(problem)
    planner.step([state])
    kept = state.kept_elites.clone()
    best_first = state.best_actions.clone()
    assert kept.shape == (4, 3, 2)
    torch.testing.assert_close(kept[0], best_first)  # the elites are kept best first
    planner.step([state])
    # The best of the second iteration can only be as good as the kept best of the first or better.
    assert state.cost_history[1] <= state.cost_history[0]


def test_mppi_weights_favour_low_costs_and_ignore_diverged_samples():
    options = MPPIOptions(temperature=0.1)
    w = options.elite_weights(torch.tensor([0.3, 0.1, 0.2, float("inf")], dtype=torch.float64))
    assert float(w.sum()) == pytest.approx(1.0) and w[3] == 0 and w[1] > w[2] > w[0]
    wide = MPPIOptions(temperature=100.0).elite_weights(torch.tensor([0.3, 0.1, 0.2], dtype=torch.float64))
    torch.testing.assert_close(wide, torch.full((3,), 1 / 3, dtype=torch.float64), atol=0.01, rtol=0)
    assert not options.refit_std and MPPIOptions(adapt_std=1).refit_std


def test_mppi_reaches_the_optimum_and_keeps_its_std_unless_asked():
    goal = torch.tensor([[0.5, -0.4], [1.0, 0.3], [-0.8, 1.2]])
    planner = CEMPlanner(slot_toy())
    fixed = planner.start(PlanProblem(torch.zeros(1, 3, 2), goal, horizon=3, samples=200, topk=200, iterations=15,
                                      seed=4, planner="mppi", init_std=0.5))
    adaptive = planner.start(PlanProblem(torch.zeros(1, 3, 2), goal, horizon=3, samples=200, topk=50, iterations=15,
                                         seed=4, planner="mppi", options={"adapt_std": 1}))
    while not (fixed.done and adaptive.done):
        planner.step([fixed, adaptive])
    torch.testing.assert_close(fixed.std, torch.full((3, 2), 0.5))
    assert float(adaptive.std.max()) < 0.5
    for state in (fixed, adaptive):
        np.testing.assert_allclose(state.result().actions, goal.numpy(), atol=0.1)


def test_cem_icem_and_mppi_problems_in_one_batch_match_their_solo_runs():
    goal = torch.tensor([[0.5, -0.4], [1.0, 0.3], [-0.8, 1.2]])
    problems = [
        PlanProblem(torch.zeros(1, 3, 2), goal, horizon=3, samples=40, topk=5, iterations=5, seed=1),
        PlanProblem(torch.zeros(1, 3, 2), goal, horizon=2, samples=50, topk=6, iterations=6, seed=2, planner="icem"),
        PlanProblem(torch.zeros(1, 3, 2), goal, horizon=3, samples=30, topk=4, iterations=4, seed=3, planner="icem",
                    options={"noise_beta": 1.0, "keep_elites": 1.0}),
        PlanProblem(torch.zeros(1, 3, 2), goal, horizon=3, samples=30, topk=30, iterations=5, seed=4, planner="mppi"),
    ]
    solo = [CEMPlanner(slot_toy()).plan([p])[0] for p in problems]
    model = slot_toy()
    batched = CEMPlanner(model).plan(problems)
    for a, b in zip(solo, batched):
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.total_cost == b.total_cost and a.iterations == b.iterations
    assert model.rollout_calls == 6  # one call per iteration for all four problems


@pytest.mark.parametrize(
    "planner, options, match",
    [
        ("bfgs", None, "planner must be one of cem, icem, mppi, gd"),
        ("mppi", {"temperature": 0.0}, r"options.temperature must be in \[1e-4, 100\]"),
        ("mppi", {"adapt_std": 0.5}, "options.adapt_std must be an integer"),
        ("mppi", {"adapt_std": 2}, "options.adapt_std must be 0 or 1"),
        ("icem", {"noise_beta": -1}, r"options.noise_beta must be in \[0, 4\]"),
        ("icem", {"keep_elites": float("inf")}, "options.keep_elites must be a finite number"),
        ("icem", {"population_decay": True}, "options.population_decay must be a finite number"),
        ("icem", {"beta": 2.0}, "options.beta is not an option of planner 'icem'"),
        ("cem", {"noise_beta": 2.0}, "it takes: no options"),
        ("icem", [("noise_beta", 2.0)], "must be a map"),
    ],
)
def test_bad_planners_and_options_raise_value_errors_naming_them(planner, options, match):
    with pytest.raises(ValueError, match=match):
        PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), planner=planner, options=options)


def test_option_errors_carry_the_option_name():
    with pytest.raises(OptionError) as info:
        parse_options("icem", {"keep_elites": 3})
    assert info.value.option == "keep_elites"


def test_every_registered_planner_satisfies_the_protocol_and_plans():
    for name, spec in PLANNERS.items():
        planner = spec.planner_class(slot_toy())
        assert isinstance(planner, Planner)
        problem = PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=16, topk=4, iterations=2,
                              planner=name)
        plan = planner.plan([problem])[0]
        assert plan.actions.shape == (3, 2) and plan.iterations == 2


@pytest.mark.parametrize("planner, samples, iterations", [("gd", 3, 5), ("lm", 2, 3)])
def test_restart_planners_plan_a_tiny_world_model_with_its_novelty(tiny_model, planner, samples, iterations):
    """gd (through autograd) and lm (through finite differences) on a real, if tiny, world model."""
    n, d = tiny_model.latent_shape
    g = torch.Generator().manual_seed(1)
    z0, zg = torch.randn(1, n, d, generator=g), torch.randn(n, d, generator=g)
    problem = PlanProblem(z0, zg, horizon=2, samples=samples, topk=2, iterations=iterations, novelty_weight=0.5, seed=0,
                          planner=planner)
    plan = PLANNERS[planner].planner_class(tiny_model).plan([problem])[0]
    assert plan.actions.shape == (2, 4) and np.isfinite(plan.total_cost)
    assert plan.cost_history[-1] <= plan.cost_history[0]
    assert plan.novelty.shape == (2,) and plan.novelty_cost > 0


def test_warm_elites_join_the_first_iteration_and_icem_returns_its_kept_elites():
    goal = torch.tensor([[0.5, -0.4], [1.0, 0.3], [-0.8, 1.2]])
    model = slot_toy()
    optimum = model.normalize_actions(goal)  # the slot toy's optimal sequence, normalised
    problem = dict(z_start=torch.zeros(1, 3, 2), z_goal=goal, horizon=3, samples=32, topk=8, iterations=1, seed=5)
    for planner_name in ("cem", "icem", "gd"):
        planner = PLANNERS[planner_name].planner_class(model)
        cold = planner.plan([PlanProblem(**problem, planner=planner_name)])[0]
        warm = planner.plan([PlanProblem(**problem, planner=planner_name, warm_elites=optimum[None])])[0]
        # With the optimum among the first candidates, the first iteration already ends at it.
        assert warm.total_cost < 1e-6 < cold.total_cost, planner_name
    plan = CEMPlanner(model).plan([PlanProblem(**problem, planner="icem", options={"keep_elites": 0.5})])[0]
    assert plan.elites_normalized.shape == (4, 3, 2) and plan.elites.shape == (4, 3, 2)
    np.testing.assert_allclose(plan.elites_normalized[0], plan.actions_normalized)  # best first
    np.testing.assert_allclose(plan.elites[0], plan.actions, atol=1e-6)  # scene units
    assert CEMPlanner(model).plan([PlanProblem(**problem)])[0].elites is None  # CEM keeps none


def test_warm_elites_are_padded_truncated_and_bounded_by_the_samples():
    model = slot_toy()
    state = CEMPlanner(model).start(PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=4, topk=2,
                                                warm_elites=torch.ones(2, 1, 2)))
    torch.testing.assert_close(state.kept_elites, torch.tensor([[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]]).expand(2, 3, 2))
    with pytest.raises(ValueError, match="warm_elites may hold at most samples - 1 = 3"):
        PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=4, topk=2, warm_elites=torch.ones(4, 3, 2))
    with pytest.raises(ValueError, match=r"warm_elites must be \(E, T', A\)"):
        PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=4, topk=2, warm_elites=torch.ones(3, 2))
    with pytest.raises(ValueError, match="warm_elites must have A = 2 columns"):
        CEMPlanner(model).start(PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=4, topk=2,
                                            warm_elites=torch.ones(1, 3, 5)))
    with pytest.raises(ValueError, match="warm_elites contains"):
        PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=4, topk=2,
                    warm_elites=torch.full((1, 3, 2), float("nan")))


def test_icem_with_warm_elites_batched_equals_solo():
    model = slot_toy()
    elites = torch.linspace(-1, 1, 18).reshape(3, 3, 2)
    problems = [
        PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2) * (i + 1) / 3, horizon=3, samples=24, topk=6, iterations=3,
                    seed=i, planner="icem", warm_elites=elites[: i + 1])
        for i in range(3)
    ]
    solo = [CEMPlanner(model).plan([p])[0] for p in problems]
    batched = CEMPlanner(model).plan(problems)
    for s, b in zip(solo, batched):
        np.testing.assert_array_equal(s.actions, b.actions)
        np.testing.assert_array_equal(s.elites, b.elites)


@pytest.mark.parametrize(
    "planner, samples, topk, iterations, options, expected",
    [
        ("cem", 32, 8, 4, None, 32 * 4),
        ("icem", 32, 4, 4, {"population_decay": 2.0}, 32 + 16 + 8 + 8),
        ("mppi", 32, 32, 3, None, 32 * 3),
        ("gd", 4, 1, 5, None, 4 * 5 * 3),  # forward and back: 1 + BACKWARD_COST rollouts a restart
        ("gd", 4, 1, 5, {"seed_samples": 40}, 40 + 4 * 5 * 3),
        ("lm", 2, 1, 3, None, 2 * (1 + 3 * (6 + 3))),  # each restart, then P = T * A = 6 perturbed rollouts and 3 trials
        ("lm", 2, 1, 3, {"seed_samples": 40, "trials": 1}, 40 + 2 * (1 + 3 * (6 + 1))),
    ],
)
def test_plan_rows_are_what_the_planner_counts_step_by_step(planner, samples, topk, iterations, options, expected):
    from wmvae.planning import plan_rows
    from wmvae.planning.cem import BACKWARD_COST

    model = slot_toy()
    problem = PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=samples, topk=topk, iterations=iterations,
                          planner=planner, options=options)
    assert plan_rows(planner, samples, topk, iterations, problem.options, parameters=3 * 2) == expected
    solver = PLANNERS[planner].planner_class(model)
    state = solver.start(problem)
    announced = 0
    while not state.done:
        announced += state.next_step_rows
        solver.step([state])
    assert announced == expected == solver.stats.rows + BACKWARD_COST * solver.stats.backward_rows


@pytest.mark.parametrize("horizon", [2, 3])
def test_colored_noise_of_a_short_horizon_is_white(horizon):
    # One non-zero frequency, which the zero frequency copies: nothing to shape.
    pink = colored_noise(16, horizon, 2, 2.0, torch.Generator().manual_seed(0))
    white = colored_noise(16, horizon, 2, 0.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(pink, white)
