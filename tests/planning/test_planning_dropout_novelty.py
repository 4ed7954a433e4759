"""Planning with the dropout disagreement as eq. 4's novelty (``WorldModel.set_novelty_source``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmvae.planning import CEMPlanner, PlanProblem
from wmvae.planning.gradient import GradientPlanner

pytestmark = pytest.mark.unit


def _problem(model, **kwargs) -> PlanProblem:
    n, d = model.latent_shape
    g = torch.Generator().manual_seed(3)
    return PlanProblem(torch.randn(model.history, n, d, generator=g), torch.randn(n, d, generator=g),
                       horizon=3, samples=24, topk=4, **kwargs)


def _score(model, problem: PlanProblem, actions_normalized: np.ndarray) -> np.ndarray:
    """(T,) the dropout disagreement of one normalised trajectory, from the problem's start."""
    with torch.no_grad():
        a = torch.from_numpy(actions_normalized)[None]
        return model.rollout_with_novelty(problem.z_start[None], a)[1][0].numpy()


def test_w0_plans_the_same_and_reports_the_disagreement_of_its_trajectory(tiny_model):
    vae_plan = CEMPlanner(tiny_model).plan([_problem(tiny_model, iterations=2)])[0]
    tiny_model.set_novelty_source("dropout", 3)
    problem = _problem(tiny_model, iterations=2)
    plan = CEMPlanner(tiny_model).plan([problem])[0]
    np.testing.assert_array_equal(plan.actions, vae_plan.actions)  # the goal cost reads the same prediction
    assert plan.goal_cost == vae_plan.goal_cost and plan.novelty_cost == 0.0
    np.testing.assert_allclose(plan.novelty, _score(tiny_model, problem, plan.actions_normalized), rtol=1e-6)
    assert not np.allclose(plan.novelty, vae_plan.novelty)


@pytest.mark.parametrize("planner", ["cem", "icem", "mppi"])
def test_a_heavy_weight_picks_the_samples_the_model_is_surest_of(tiny_model, planner):
    """One iteration: both weights rank the same samples, so the heavy one's pick has the lowest
    summed disagreement, and its reported costs are eq. 4's under that score."""
    tiny_model.set_novelty_source("dropout", 3)
    differ = 0
    for seed in range(4):
        light, heavy = (CEMPlanner(tiny_model).plan([_problem(tiny_model, iterations=1, novelty_weight=w, planner=planner,
                                                              seed=seed)])[0] for w in (0.0, 1e4))
        assert heavy.novelty.sum() <= light.novelty.sum() * (1 + 1e-6)
        assert heavy.novelty_cost == pytest.approx(1e4 * heavy.novelty.sum(), rel=1e-5)
        assert heavy.total_cost == pytest.approx(heavy.goal_cost + heavy.novelty_cost, rel=1e-9)
        if planner == "cem":  # CEM returns its best sample; the samples of one seed are the same for every w
            assert heavy.goal_cost >= light.goal_cost
        differ += not np.array_equal(heavy.actions, light.actions)
    assert differ > 0


def test_scaled_weights_read_the_dropout_unit_and_gradient_descent_refuses_the_source(tiny_model):
    tiny_model.set_novelty_source("dropout", 2)
    tiny_model.config.novelty_train_mean = 0.5  # the VAE's unit is not the dropout source's
    tiny_model.config.dropout_train_mean = 0.0
    for scale in ("train_mean", "calibrated"):
        with pytest.raises(ValueError, match="novelty_scale .*needs the model's dropout_train_mean > 0 .*retrain"):
            CEMPlanner(tiny_model).start(_problem(tiny_model, novelty_weight=0.5, novelty_scale=scale))
    CEMPlanner(tiny_model).start(_problem(tiny_model, novelty_weight=0.0, novelty_scale="calibrated"))  # w = 0: no unit needed
    tiny_model.config.dropout_train_mean = 2e-3
    raw = CEMPlanner(tiny_model).plan([_problem(tiny_model, iterations=1, novelty_weight=0.5)])[0]
    scaled = CEMPlanner(tiny_model).plan([_problem(tiny_model, iterations=1, novelty_weight=0.5 * 2e-3,
                                                   novelty_scale="train_mean")])[0]
    np.testing.assert_array_equal(scaled.actions, raw.actions)  # w / mu is the same raw weight
    assert scaled.novelty_cost == pytest.approx(raw.novelty_cost, rel=1e-5)
    problem = _problem(tiny_model, iterations=1, novelty_weight=1.0, novelty_scale="calibrated")
    g0 = float((problem.z_start[-1] - problem.z_goal).pow(2).mean())
    calibrated = CEMPlanner(tiny_model).plan([problem])[0]
    assert calibrated.novelty_cost == pytest.approx(g0 / (3 * 2e-3) * calibrated.novelty.sum(), rel=1e-5)
    with pytest.raises(ValueError, match="'gd' descends the VAE's novelty score only"):
        GradientPlanner(tiny_model).start(_problem(tiny_model, novelty_weight=0.5, planner="gd"))
    plan = GradientPlanner(tiny_model).plan([_problem(tiny_model, iterations=2, planner="gd")])[0]
    assert plan.novelty.shape == (3,) and np.isfinite(plan.novelty).all()
