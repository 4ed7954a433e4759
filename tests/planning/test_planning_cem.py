"""CEM planner: optimum on linear toys, the eq. 4 novelty term, batching, stopping, bounds, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from wmvae.planning import CEMPlanner, PlanProblem

from planning_toys import FusedToyModel, LinearToyModel, nearest_neighbour_novelty, slot_toy, upper_arc

GOAL = torch.tensor([[2.0, 0.0]])
START = torch.zeros(1, 2)


def _matrix_toy(**kwargs) -> tuple[LinearToyModel, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One-step toy with an invertible B: the optimum a* = B^-1 (g - z0) is unique."""
    b = torch.tensor([[1.0, 0.5], [-0.3, 1.2]])
    model = LinearToyModel(b, latent_shape=(1, 2), action_low=-2.0, action_high=2.0, **kwargs)
    z0, goal = torch.tensor([[0.2, -0.1]]), torch.tensor([[1.0, 0.7]])
    a_star = torch.linalg.solve(b, (goal - z0).reshape(2))
    return model, z0, goal, a_star


def _arc_toy(points: torch.Tensor | None = None) -> LinearToyModel:
    """z_{t+1} = z_t + a_t in 2-D with a novelty detector fitted on the upper arc from START to GOAL."""
    points = upper_arc() if points is None else points
    return LinearToyModel(
        torch.eye(2), latent_shape=(1, 2), action_low=-1.5, action_high=1.5, novelty_fn=nearest_neighbour_novelty(points)
    )


def _mixed_problems(model: LinearToyModel) -> list[PlanProblem]:
    """Problems that differ in everything the batch stacks: horizon, samples, top-k, w, warm start."""
    n, d = model.latent_shape
    g = torch.Generator().manual_seed(7)
    settings = [
        dict(horizon=3, samples=16, topk=4, iterations=6, novelty_weight=0.0),
        dict(horizon=5, samples=40, topk=8, iterations=4, novelty_weight=0.5),
        dict(horizon=1, samples=7, topk=1, iterations=8, novelty_weight=2.0),
        dict(horizon=4, samples=40, topk=5, iterations=5, novelty_weight=0.1, warm_start=torch.randn(2, 2, generator=g)),
        dict(horizon=5, samples=40, topk=8, iterations=6, novelty_weight=0.5, patience=1, min_improvement=10.0),
    ]
    return [
        PlanProblem(torch.randn(1, n, d, generator=g), torch.randn(n, d, generator=g), seed=10 + i, **kw)
        for i, kw in enumerate(settings)
    ]


def _assert_same_plan(a, b) -> None:
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.actions_normalized, b.actions_normalized)
    np.testing.assert_array_equal(a.final_mean, b.final_mean)
    np.testing.assert_array_equal(a.final_std, b.final_std)
    np.testing.assert_array_equal(a.novelty, b.novelty)
    assert (a.total_cost, a.goal_cost, a.iterations, a.stop_reason) == (b.total_cost, b.goal_cost, b.iterations, b.stop_reason)
    assert a.cost_history == b.cost_history


# --- the CEM finds known optima -------------------------------------------------------------
def test_reaches_the_unique_optimum_of_a_one_step_linear_model():
    model, z0, goal, a_star = _matrix_toy()
    plans = CEMPlanner(model).plan(
        [PlanProblem(z0, goal, horizon=1, samples=64, topk=8, iterations=15, seed=s) for s in range(3)]
    )
    for plan in plans:
        np.testing.assert_allclose(plan.actions[0], a_star.numpy(), atol=1e-3)
        assert plan.goal_cost < 1e-6
        assert plan.iterations == 15 and plan.stop_reason == "iterations" and not plan.converged


def test_reaches_the_optimal_sequence_over_several_steps():
    model = slot_toy()
    z0 = torch.zeros(1, 3, 2)
    a_star = torch.tensor([[0.5, -1.0], [1.2, 0.3], [-0.7, 0.9]])
    goal = z0[0] + a_star  # token t is moved by action t alone
    plan = CEMPlanner(model).plan([PlanProblem(z0, goal, horizon=3, samples=128, topk=12, iterations=25, seed=0)])[0]
    np.testing.assert_allclose(plan.actions, a_star.numpy(), atol=2e-2)
    assert plan.actions.shape == (3, 2) and plan.actions.dtype == np.float32
    assert plan.goal_cost < 1e-4
    assert plan.cost_history[-1] <= plan.cost_history[0]
    assert plan.predicted_latents.shape == (3, 3, 2)


def test_goal_cost_is_the_mse_of_the_last_predicted_latent_and_sample_zero_is_the_mean():
    model, z0, goal, _ = _matrix_toy()
    plan = CEMPlanner(model).plan([PlanProblem(z0, goal, horizon=2, samples=8, topk=2, iterations=3)])[0]
    z = model.rollout(z0[None], torch.as_tensor(plan.actions_normalized)[None])
    assert plan.goal_cost == pytest.approx(float((z[0, -1] - goal).square().mean()), rel=1e-6, abs=1e-9)
    torch.testing.assert_close(z[0], plan.predicted_latents)


# --- the novelty term of eq. 4 ----------------------------------------------------------------
def _route_plans(model: LinearToyModel, weight: float, seeds: range):
    problems = [
        PlanProblem(START, GOAL, horizon=2, samples=128, topk=16, iterations=30, novelty_weight=weight, seed=s) for s in seeds
    ]
    return CEMPlanner(model).plan(problems)


def test_novelty_weight_picks_the_in_distribution_route_and_w0_does_not():
    """Every route START -> z_1 -> GOAL has zero goal cost; the detector knows only the upper arc.

    With w > 0 every seed routes z_1 over the arc; with w = 0 the route ignores the detector:
    its plans are bitwise the same with the detector's region mirrored below the axis, and
    most seeds leave the arc.
    """
    seeds = range(12)
    model = _arc_toy()
    mirrored = _arc_toy(upper_arc() * torch.tensor([1.0, -1.0]))
    weighted = _route_plans(model, 1.0, seeds)
    weighted_mirrored = _route_plans(mirrored, 1.0, seeds)
    unweighted = _route_plans(model, 0.0, seeds)
    unweighted_mirrored = _route_plans(mirrored, 0.0, seeds)

    for plan in weighted:
        assert plan.goal_cost < 2e-2  # the novelty term does not give up the goal
        assert plan.novelty[0] < 2e-2 and plan.actions[0, 1] > 0.5  # z_1 = a_1 lies on the upper arc
    for plan in weighted_mirrored:
        assert plan.novelty[0] < 2e-2 and plan.actions[0, 1] < -0.5  # ... and follows the region
    for plan, plan_m in zip(unweighted, unweighted_mirrored):
        assert plan.goal_cost < 1e-3 and plan.novelty_cost == 0.0
        np.testing.assert_array_equal(plan.actions, plan_m.actions)
    in_region = sum(p.novelty[0] < 2e-2 for p in unweighted)
    assert in_region <= len(seeds) // 2, in_region
    assert np.mean([p.novelty[0] for p in unweighted]) > 10 * np.mean([p.novelty[0] for p in weighted])


def test_total_cost_is_goal_cost_plus_weighted_novelty_sum():
    model = _arc_toy()
    plan = CEMPlanner(model).plan([PlanProblem(START, GOAL, horizon=3, samples=16, topk=4, iterations=3, novelty_weight=0.7)])[0]
    assert plan.novelty.shape == (3,)
    assert plan.novelty_cost == pytest.approx(0.7 * float(plan.novelty.astype(np.float64).sum()), rel=1e-6)
    assert plan.total_cost == pytest.approx(plan.goal_cost + plan.novelty_cost, rel=1e-12)


def test_normalized_novelty_divides_by_the_training_mean():
    model = _arc_toy()
    model.novelty_train_mean = 2.0
    planner = CEMPlanner(model)
    base = dict(horizon=2, samples=32, topk=4, iterations=5, seed=3)
    normalized = planner.plan([PlanProblem(START, GOAL, novelty_weight=1.0, novelty_scale="train_mean", **base)])[0]
    halved = planner.plan([PlanProblem(START, GOAL, novelty_weight=0.5, **base)])[0]
    np.testing.assert_array_equal(normalized.actions, halved.actions)
    assert normalized.novelty_cost == halved.novelty_cost


def test_calibrated_novelty_weighs_by_the_start_goal_cost_per_step_of_typical_novelty():
    model = _arc_toy()
    model.novelty_train_mean = 2.0
    planner = CEMPlanner(model)
    base = dict(horizon=2, samples=32, topk=4, iterations=5, seed=3)
    g0 = float((torch.as_tensor(START, dtype=torch.float32).reshape(-1, *GOAL.shape)[-1] - torch.as_tensor(GOAL)).pow(2).mean())
    assert g0 > 0
    calibrated = planner.plan([PlanProblem(START, GOAL, novelty_weight=0.5, novelty_scale="calibrated", **base)])[0]
    raw = planner.plan([PlanProblem(START, GOAL, novelty_weight=0.5 * g0 / (2 * 2.0), **base)])[0]
    np.testing.assert_allclose(calibrated.actions, raw.actions, rtol=1e-6)
    assert calibrated.novelty_cost == pytest.approx(raw.novelty_cost, rel=1e-6)
    # A start that is its goal has nothing to trade: no novelty term.
    same = planner.plan([PlanProblem(GOAL, GOAL, novelty_weight=0.5, novelty_scale="calibrated", **base)])[0]
    assert same.novelty_cost == 0.0
    with pytest.raises(ValueError, match="novelty_scale must be one of raw, train_mean, calibrated, got 'bogus'"):
        PlanProblem(START, GOAL, novelty_scale="bogus", **base)


# --- batching ---------------------------------------------------------------------------------
@pytest.mark.parametrize("group_by_horizon", [False, True])
def test_a_problem_gives_identical_actions_alone_and_in_a_mixed_batch(group_by_horizon):
    model = slot_toy()
    model.novelty_fn = nearest_neighbour_novelty(torch.randn(20, 6, generator=torch.Generator().manual_seed(0)))
    planner = CEMPlanner(model, group_by_horizon=group_by_horizon)
    problems = _mixed_problems(model)
    together = planner.plan(problems)
    for problem, batched in zip(problems, together):
        _assert_same_plan(planner.plan([problem])[0], batched)
    assert together[4].stop_reason == "patience"


def test_states_started_at_different_times_match_their_solo_runs():
    model = slot_toy()
    model.novelty_fn = nearest_neighbour_novelty(torch.randn(20, 6, generator=torch.Generator().manual_seed(0)))
    planner = CEMPlanner(model)
    p0, p1, p2 = _mixed_problems(model)[:3]
    s0 = planner.start(p0)
    planner.step([s0])
    planner.step([s0])
    s1 = planner.start(p1)
    planner.step([s1, s0])
    s2 = planner.start(p2)
    states = [s2, s0, s1]
    while not all(s.done for s in states):
        planner.step(states)  # finished states are skipped
        assert all(s.iteration <= s.problem.iterations for s in states)
    for problem, state in zip((p0, p1, p2), (s0, s1, s2)):
        assert state.done and state.iteration == problem.iterations
        _assert_same_plan(planner.plan([problem])[0], state.result())


def test_one_rollout_and_one_novelty_call_per_iteration_for_all_problems():
    model = slot_toy()
    model.novelty_fn = nearest_neighbour_novelty(torch.zeros(1, 6))
    problems = [
        PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=h, samples=s, topk=2, iterations=4, novelty_weight=w, seed=i)
        for i, (h, s, w) in enumerate([(3, 10, 0.5), (2, 12, 0.0), (3, 10, 1.0), (1, 5, 0.0)])
    ]
    CEMPlanner(model).plan(problems)
    assert model.rollout_calls == 4
    assert model.rollout_rows == [37] * 4  # only real samples are rolled out
    # 4 batched calls + one call per w = 0 plan at result time for its reported novelty.
    assert model.novelty_calls == 4 + 2


@pytest.mark.parametrize("chunk", [1, 7, 16, 40])
def test_chunked_steps_give_the_same_plans_with_calls_of_at_most_chunk_rows(chunk):
    """Rows are rolled out and costed a chunk at a time (chunks cross problem boundaries):
    the plans, best latents included, are those of one call over every row."""
    model = slot_toy()
    model.novelty_fn = nearest_neighbour_novelty(torch.randn(20, 6, generator=torch.Generator().manual_seed(0)))
    problems = _mixed_problems(model)
    whole = CEMPlanner(model).plan(problems)
    model.rollout_rows.clear()
    chunked = CEMPlanner(model, chunk=chunk).plan(problems)
    assert max(model.rollout_rows) <= chunk
    for a, b in zip(whole, chunked):
        _assert_same_plan(a, b)
        torch.testing.assert_close(a.predicted_latents, b.predicted_latents, rtol=0, atol=0)


def test_the_chunk_defaults_to_the_models_inference_chunk():
    model = slot_toy()
    model.inference_chunk = 5
    CEMPlanner(model).plan([PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=12, topk=2, iterations=2)])
    assert model.rollout_rows == [5, 5, 2] * 2
    with pytest.raises(ValueError, match="chunk"):
        CEMPlanner(model, chunk=0)


def test_unweighted_problems_skip_the_novelty_call_and_fused_models_are_used():
    model = slot_toy()
    planner = CEMPlanner(model)
    planner.plan([PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=8, topk=2, iterations=3)])
    assert (model.rollout_calls, model.novelty_calls) == (3, 1)

    fused = FusedToyModel(slot_toy().b, latent_shape=(3, 2), novelty_fn=nearest_neighbour_novelty(torch.zeros(1, 6)))
    plan = CEMPlanner(fused).plan(
        [PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=8, topk=2, iterations=3, novelty_weight=1.0)]
    )[0]
    assert fused.fused_calls == 3 and plan.novelty_cost > 0


def test_planner_stats_split_model_time_from_the_rest():
    model = slot_toy()
    planner = CEMPlanner(model)
    planner.plan([PlanProblem(torch.zeros(1, 3, 2), torch.ones(3, 2), horizon=3, samples=8, topk=2, iterations=3)] * 2)
    stats = planner.stats
    assert (stats.steps, stats.state_iterations, stats.rows) == (3, 6, 48)
    assert 0 < stats.model_time_s <= stats.step_time_s and 0 < stats.model_share <= 1
    stats.reset()
    assert stats.steps == 0 and stats.step_time_s == 0.0


def test_tiny_world_model_gives_the_same_actions_alone_and_batched(tiny_model):
    """The real facade with dense matmuls: costs may differ in the last float32 bits with the
    batch size; the elite sets, and so the actions, come out identical."""
    n, d = tiny_model.latent_shape
    g = torch.Generator().manual_seed(1)
    problems = [
        PlanProblem(torch.randn(1, n, d, generator=g), torch.randn(n, d, generator=g), horizon=h, samples=s, topk=3,
                    iterations=3, novelty_weight=w, seed=i)
        for i, (h, s, w) in enumerate([(3, 6, 0.0), (2, 16, 0.5), (3, 9, 1.0)])
    ]
    planner = CEMPlanner(tiny_model)
    together = planner.plan(problems)
    for problem, batched in zip(problems, together):
        alone = planner.plan([problem])[0]
        np.testing.assert_array_equal(alone.actions, batched.actions)
        assert alone.total_cost == pytest.approx(batched.total_cost, rel=1e-6)


# --- warm start and convergence -------------------------------------------------------------
def test_warm_start_lowers_the_iterations_needed_with_patience_on():
    model = slot_toy()
    z0 = torch.zeros(1, 3, 2)
    goal = torch.tensor([[0.5, -1.0], [1.2, 0.3], [-0.7, 0.9]])
    base = dict(horizon=3, samples=64, topk=8, iterations=60, patience=3, min_improvement=1e-4)
    planner = CEMPlanner(model)
    cold = [planner.plan([PlanProblem(z0, goal, seed=s, **base)])[0] for s in range(3)]
    warm_start = torch.as_tensor(cold[0].actions_normalized)
    warm = [planner.plan([PlanProblem(z0, goal, seed=s, warm_start=warm_start, **base)])[0] for s in range(3)]
    assert all(p.stop_reason == "patience" and p.converged for p in cold + warm)
    assert max(p.iterations for p in warm) < min(p.iterations for p in cold)
    # Sample 0 of the first iteration is the warm start itself: never worse than where it came from.
    assert all(p.total_cost <= cold[0].total_cost for p in warm)


def test_short_warm_start_is_padded_with_the_prior_mean_and_long_one_truncated():
    model = slot_toy()
    planner = CEMPlanner(model)
    base = dict(z_start=torch.zeros(1, 3, 2), z_goal=torch.ones(3, 2), horizon=3, samples=4, topk=2, iterations=1)
    state = planner.start(PlanProblem(warm_start=torch.tensor([[0.3, -0.2]]), **base))
    torch.testing.assert_close(state.mean, torch.tensor([[0.3, -0.2], [0.0, 0.0], [0.0, 0.0]]))
    state = planner.start(PlanProblem(warm_start=torch.full((5, 2), 0.25), **base))
    torch.testing.assert_close(state.mean, torch.full((3, 2), 0.25))


def test_std_tolerance_stops_early():
    model, z0, goal, _ = _matrix_toy()
    plan = CEMPlanner(model).plan([PlanProblem(z0, goal, horizon=1, samples=64, topk=8, iterations=100, std_tol=1e-3)])[0]
    assert plan.stop_reason == "std_tol" and plan.iterations < 100
    assert plan.final_std.max() < 1e-3


def test_default_runs_every_iteration():
    model, z0, goal, _ = _matrix_toy()
    plan = CEMPlanner(model).plan([PlanProblem(z0, goal, horizon=1, samples=16, topk=4, iterations=12)])[0]
    assert plan.iterations == 12 and len(plan.cost_history) == 12
    assert plan.elite_indices.shape == (4,) and np.all(np.diff(plan.elite_costs) >= 0)


# --- bounds ------------------------------------------------------------------------------------
@pytest.mark.parametrize("clip_samples", [True, False])
def test_actions_are_within_scene_bounds_with_normalisation_and_frameskip(clip_samples):
    # frameskip 2: A = 4, bounds given per environment action (2 numbers) and tiled.
    b = torch.cat([torch.eye(2), torch.eye(2)], dim=1)  # (2, 4): both sub-actions move z
    model = LinearToyModel(
        b, latent_shape=(1, 2), action_mean=torch.tensor([0.1, -0.2, 0.1, -0.2]), action_std=torch.tensor([0.5, 2.0, 0.5, 2.0]),
        action_low=torch.tensor([-0.3, -0.4]), action_high=torch.tensor([0.3, 0.2]),
    )
    far_goal = torch.tensor([[10.0, -10.0]])  # beyond reach: the best actions sit on the bounds
    plan = CEMPlanner(model).plan(
        [PlanProblem(torch.zeros(1, 2), far_goal, horizon=3, samples=64, topk=8, iterations=15, clip_samples=clip_samples)]
    )[0]
    low = np.array([-0.3, -0.4, -0.3, -0.4], dtype=np.float32)
    high = np.array([0.3, 0.2, 0.3, 0.2], dtype=np.float32)
    assert plan.actions.shape == (3, 4)
    assert np.all(plan.actions >= low) and np.all(plan.actions <= high)
    if clip_samples:
        np.testing.assert_allclose(plan.actions[:, [0, 2]], 0.3, atol=3e-2)
        np.testing.assert_allclose(plan.actions[:, [1, 3]], -0.4, atol=3e-2)
        scene = model.denormalize_actions(torch.as_tensor(plan.actions_normalized)).numpy()
        np.testing.assert_allclose(scene, plan.actions, atol=1e-6)


def test_problem_bounds_override_the_model_bounds():
    model, z0, _, _ = _matrix_toy()
    plan = CEMPlanner(model).plan(
        [PlanProblem(z0, torch.tensor([[9.0, 9.0]]), horizon=2, samples=16, topk=4, iterations=4,
                     action_low=torch.tensor([-0.1, -0.1]), action_high=torch.tensor([0.1, 0.2]))]
    )[0]
    assert np.all(plan.actions >= np.float32(-0.1)) and np.all(plan.actions <= np.array([0.1, 0.2], dtype=np.float32))


# --- invalid input ------------------------------------------------------------------------------
VALID = dict(z_start=torch.zeros(1, 1, 2), z_goal=torch.zeros(1, 2), horizon=2, samples=8, topk=2, iterations=2)


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(topk=9), "topk"),
        (dict(topk=0), "topk"),
        (dict(horizon=0), "horizon"),
        (dict(samples=0), "samples"),
        (dict(iterations=0), "iterations"),
        (dict(novelty_weight=-0.1), "novelty_weight"),
        (dict(novelty_weight=math.nan), "novelty_weight"),
        (dict(init_std=0.0), "init_std"),
        (dict(patience=0), "patience"),
        (dict(z_goal=torch.tensor([[math.nan, 0.0]])), "z_goal"),
        (dict(z_start=torch.tensor([[[0.0, math.inf]]])), "z_start"),
        (dict(warm_start=torch.tensor([[0.0, math.nan]])), "warm_start"),
        (dict(z_goal=torch.zeros(1, 3)), "z_goal"),
        (dict(z_start=torch.zeros(2)), "z_start"),
        (dict(action_low=torch.tensor([1.0, 1.0]), action_high=torch.tensor([0.0, 2.0])), "action_low"),
        (dict(action_low=torch.tensor([0.0, 0.0])), "action_high"),
        (dict(horizon=2.5), "horizon"),
    ],
)
def test_invalid_problems_raise_value_errors_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        PlanProblem(**{**VALID, **change})


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(z_start=torch.zeros(1, 1, 3), z_goal=torch.zeros(1, 3)), "z_start"),
        (dict(z_start=torch.zeros(2, 1, 2)), "z_start"),  # history H = 1
        (dict(warm_start=torch.zeros(3, 3)), "warm_start"),
        (dict(action_low=torch.zeros(3), action_high=torch.ones(3)), "action_low"),
        (dict(novelty_weight=1.0, novelty_scale="train_mean"), "novelty_scale"),
    ],
)
def test_problems_that_do_not_fit_the_model_raise_value_errors(change, field):
    model, _, _, _ = _matrix_toy()
    planner = CEMPlanner(model)
    problem = PlanProblem(**{**VALID, **change})
    with pytest.raises(ValueError, match=field):
        planner.start(problem)
    with pytest.raises(ValueError, match=r"problems\[1\].*" + field):
        planner.plan([PlanProblem(**VALID), problem])
    assert model.rollout_calls == 0  # nothing ran


def test_step_api_misuse():
    model, _, _, _ = _matrix_toy()
    planner, other = CEMPlanner(model), CEMPlanner(model)
    state = planner.start(PlanProblem(**VALID))
    with pytest.raises(RuntimeError, match="no CEM iteration"):
        state.result()
    with pytest.raises(ValueError, match="did not start"):
        other.step([state])
    with pytest.raises(ValueError, match="twice"):
        planner.step([state, state])
    planner.step([state])
    state.cancel()
    assert state.done and state.result().stop_reason == "cancelled" and state.result().iterations == 1
    planner.step([state])  # finished states are skipped
    assert state.iteration == 1
    assert planner.plan([]) == []


def test_problem_accepts_numpy_and_single_frame_latents():
    problem = PlanProblem(np.zeros((1, 2)), np.ones((1, 2)), horizon=1, samples=4, topk=2, iterations=1)
    assert problem.z_start.shape == (1, 1, 2) and problem.z_start.dtype == torch.float32


def test_diverged_samples_never_become_elites():
    model, z0, goal, a_star = _matrix_toy()
    rollout = model.rollout

    def unstable_rollout(z_history, actions):
        z = rollout(z_history, actions)
        bad = actions[:, 0, 0] > 1.0  # the model "diverges" for these samples
        return torch.where(bad[:, None, None, None], torch.nan, z)

    model.rollout = unstable_rollout
    plan = CEMPlanner(model).plan([PlanProblem(z0, goal, horizon=1, samples=64, topk=8, iterations=10)])[0]
    assert math.isfinite(plan.total_cost) and plan.actions[0, 0] <= 1.0
