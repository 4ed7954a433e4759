"""The engine without a transport: batching, determinism, admission, queue, deadlines, cancellation, drain."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from server.codec import Observation
from server.requests import NoveltyInput, PlanInput, RolloutInput
from server.errors import Cancelled, DeadlineExceeded, InvalidArgument, QueueFull, Unavailable
from wmvae.planning import PLANNERS

from server_testkit import SMALL_PLAN, histogram, hold, make_engine, wait_until

pytestmark = pytest.mark.unit


def _images(seed: int) -> tuple[Observation, Observation]:
    rng = np.random.default_rng(seed)
    start = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    goal = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    return Observation("start_image", image=start), Observation("goal_image", image=goal)


def _plan(index: int, **overrides) -> PlanInput:
    """Plan request ``index`` (seed ``index``, one of three image pairs); ``overrides`` win."""
    start, goal = _images(index % 3)
    fields = {"model": "test", "seed": index, **SMALL_PLAN, **overrides}
    return PlanInput(start=start, goal=goal, **fields)


def _histogram(engine, name: str) -> dict[str, float]:
    return histogram(engine.metrics.render().decode(), name)


def _solo_then_batched(world_model, gate, requests: list[PlanInput], exact: bool = True):
    """Plan ``requests`` one at a time, then all together; returns (solo plans, batched plans, engine).

    ``exact``: the same actions bit for bit (sampling planners, whose elite sets absorb the
    last-bit differences of batched matmuls); else the same to 1e-4 (gradient steps carry them)."""
    engine = make_engine(world_model, gate=gate)
    try:
        solo = [engine.submit_plan(r).future.result(30).plan for r in requests]
        # Hold the worker inside the first plan's first iteration so that the others queue up
        # and are admitted together at the next turn.
        entered = hold(engine, gate)
        tickets = [engine.submit_plan(requests[0])]
        assert wait_until(entered.is_set)
        tickets += [engine.submit_plan(r) for r in requests[1:]]
        gate.set()
        batched = [t.future.result(30).plan for t in tickets]
    finally:
        engine.close(drain=False)
    for a, b in zip(solo, batched):
        if exact:
            np.testing.assert_array_equal(a.actions, b.actions)
            assert a.total_cost == b.total_cost
        else:
            np.testing.assert_allclose(a.actions, b.actions, atol=1e-4)
    return solo, batched, engine


def test_batched_plans_give_the_actions_of_solo_plans(world_model, gate):
    _, _, engine = _solo_then_batched(world_model, gate, [_plan(seed) for seed in range(5)])
    requests = _histogram(engine, "wmvae_step_requests")
    assert requests["1.0"] < requests["_count"], "no world-model batch held more than one plan"
    assert requests["4.0"] < requests["_count"] or requests["6.0"] > requests["4.0"]


def test_cem_and_icem_plans_share_batches_and_match_their_solo_runs(world_model, gate):
    icem = {"planner": "icem", "planner_options": {"noise_beta": 1.5, "keep_elites": 0.5}}
    solo, _, engine = _solo_then_batched(world_model, gate, [_plan(0), _plan(1, **icem), _plan(2), _plan(3, **icem)])
    requests_per_step = _histogram(engine, "wmvae_step_requests")
    assert requests_per_step["2.0"] < requests_per_step["_count"], "CEM and iCEM plans never shared a step"
    assert solo[1].iterations == solo[3].iterations == SMALL_PLAN["iterations"]


def test_gradient_plans_run_beside_cem_plans_on_their_own_planner(world_model, gate):
    seeded = {"planner": "gd", "planner_options": {"seed_samples": 32, "lr_final": 0.1}}
    requests = [_plan(0), _plan(1, planner="gd"), _plan(2, planner="gd"), _plan(3, **seeded)]
    solo, _, engine = _solo_then_batched(world_model, gate, requests, exact=False)
    assert [p.iterations for p in solo] == [SMALL_PLAN["iterations"]] * 4
    assert type(engine.planners["test"][PLANNERS["gd"].planner_class]).__name__ == "GradientPlanner"


def test_levenberg_marquardt_plans_run_beside_cem_plans_and_match_their_solo_runs(world_model, gate):
    seeded = {"planner": "lm", "samples": 2, "topk": 1, "planner_options": {"seed_samples": 16}}
    requests = [_plan(0), _plan(1, planner="lm", samples=2, topk=1), _plan(2, **seeded)]
    solo, _, engine = _solo_then_batched(world_model, gate, requests, exact=False)
    assert [p.iterations for p in solo] == [SMALL_PLAN["iterations"]] * 3
    assert type(engine.planners["test"][PLANNERS["lm"].planner_class]).__name__ == "LMPlanner"


def test_sample_budget_bounds_each_batch(world_model, gate):
    engine = make_engine(world_model, gate=gate, max_batch_samples=32)  # two plans of 16 samples
    try:
        entered = hold(engine, gate)
        tickets = [engine.submit_plan(_plan(seed)) for seed in range(5)]
        assert wait_until(entered.is_set)
        gate.set()
        for t in tickets:
            t.future.result(30)
    finally:
        engine.close(drain=False)
    samples = _histogram(engine, "wmvae_step_samples")
    assert samples["32.0"] == samples["_count"], "a batch held more than 32 samples"
    assert samples["8.0"] < samples["_count"]
    with pytest.raises(InvalidArgument, match=r"samples: must be in \[1, 32\]"):
        engine.submit_plan(_plan(0, samples=33))


def test_no_batching_plans_one_request_at_a_time(world_model):
    engine = make_engine(world_model, batching=False)
    try:
        tickets = [engine.submit_plan(_plan(seed)) for seed in range(4)]
        for t in tickets:
            t.future.result(30)
    finally:
        engine.close(drain=False)
    requests = _histogram(engine, "wmvae_step_requests")
    assert requests["1.0"] == requests["_count"] > 0


def test_queue_full_then_cancel_frees_the_place(world_model, gate):
    engine = make_engine(world_model, gate=gate, max_queue=2)
    try:
        entered = hold(engine, gate)
        running = engine.submit_plan(_plan(0))
        assert wait_until(entered.is_set)
        queued = [engine.submit_plan(_plan(1)), engine.submit_plan(_plan(2))]
        with pytest.raises(QueueFull) as info:
            engine.submit_plan(_plan(3))
        assert info.value.retry_after_s >= 1
        queued[0].cancel()
        with pytest.raises(Cancelled):
            queued[0].future.result(1)
        late = engine.submit_plan(_plan(3))  # the cancelled request's place is free at once
        gate.set()
        for t in (running, queued[1], late):
            assert t.future.result(30).plan.iterations == SMALL_PLAN["iterations"]
    finally:
        engine.close(drain=False)


def test_deadline_ends_a_running_plan_and_frees_its_place(world_model):
    engine = make_engine(world_model, step_delay_s=0.02)
    try:
        slow = engine.submit_plan(_plan(0, iterations=200, deadline_s=0.2))
        start = time.perf_counter()
        with pytest.raises(DeadlineExceeded):
            slow.future.result(30)
        assert time.perf_counter() - start < 5
        assert wait_until(lambda: engine.in_flight() == 0)
        assert engine.submit_plan(_plan(1)).future.result(30).plan.iterations == SMALL_PLAN["iterations"]
    finally:
        engine.close(drain=False)


def test_rollouts_are_served_while_a_long_plan_runs(world_model):
    engine = make_engine(world_model, step_delay_s=0.01)
    try:
        long_plan = engine.submit_plan(_plan(0, iterations=150))
        start, _ = _images(0)
        for _ in range(3):
            out = engine.submit_job("rollout", RolloutInput("test", start, np.zeros((4, 4), np.float32))).future.result(30)
            assert out.novelty.shape == (4,)
        assert not long_plan.future.done(), "the rollouts waited for the plan"
        long_plan.cancel()
    finally:
        engine.close(drain=False)


def test_rollout_and_novelty_outputs(world_model, engine):
    start, _ = _images(0)
    out = engine.submit_job(
        "rollout", RolloutInput("test", start, np.full((3, 4), 0.5, np.float32), return_latents=True, return_frames=True)
    ).future.result(30)
    assert out.latents.shape == (3, 16, 32) and len(out.frames) == 3 and out.frames[0][:4] == b"\x89PNG"
    scores = engine.submit_job("novelty", NoveltyInput("test", latents=out.latents)).future.result(30).scores
    np.testing.assert_allclose(scores, out.novelty, rtol=1e-5)
    by_image = engine.submit_job("novelty", NoveltyInput("test", images=[start, start])).future.result(30).scores
    assert by_image.shape == (2,) and np.isfinite(by_image).all()


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": 10_000}, "horizon"),
        ({"samples": 0}, "samples"),
        ({"topk": 17}, "topk"),  # > samples = 16
        ({"iterations": -1}, "iterations"),
        ({"novelty_weight": float("nan")}, "novelty_weight"),
        ({"novelty_weight": -1.0}, "novelty_weight"),
        ({"novelty_weight": float("inf")}, "novelty_weight"),
        ({"seed": -1}, "seed"),
        ({"deadline_s": 0.0}, "deadline_s"),
        ({"warm_start": np.zeros((2, 3), np.float32)}, "warm_start"),
        ({"warm_start": np.full((2, 4), np.nan, np.float32)}, "warm_start"),
        ({"warm_elites": np.zeros((1, 2, 3), np.float32)}, "warm_elites"),
        ({"warm_elites": np.zeros((16, 2, 4), np.float32)}, "warm_elites"),  # > samples - 1 = 15
        ({"warm_elites": np.full((1, 2, 4), np.inf, np.float32)}, "warm_elites"),
        ({"samples": 1, "topk": 1, "warm_elites": np.zeros((1, 2, 4), np.float32)}, "warm_elites"),
        ({"model": "rope"}, "model"),
        ({"planner": "bfgs"}, "planner"),
        ({"planner": "icem", "planner_options": {"noise_beta": -1.0}}, "planner_options.noise_beta"),
        ({"planner": "icem", "planner_options": {"population_decay": float("nan")}}, "planner_options.population_decay"),
        ({"planner_options": {"noise_beta": 2.0}}, "planner_options.noise_beta"),  # cem takes no options
        ({"planner": "gd", "planner_options": {"seed_samples": 8}}, "planner_options.seed_samples"),  # < samples = 16
        ({"planner": "gd", "planner_options": {"seed_samples": 100_000}}, "planner_options.seed_samples"),  # > the samples limit
        ({"planner": "lm", "planner_options": {"fd_step": 0.0}}, "planner_options.fd_step"),
        ({"planner": "lm", "samples": 4096, "topk": 1}, "samples"),  # x (1 + T * A) perturbed rollouts > the samples limit
        ({"novelty_scale": "per_scene"}, "novelty_scale"),
        ({"novelty_weight": 0.5, "novelty_scale": "calibrated"}, "novelty_scale"),  # an untrained VAE has no training mean
    ],
)
def test_invalid_plans_name_the_field(engine, overrides, field):
    with pytest.raises(InvalidArgument) as info:
        engine.submit_plan(_plan(0, **overrides))
    assert info.value.field == field and field in info.value.message


def test_a_plans_time_units_count_its_rollouts_in_all(engine):
    """samples x horizon a step for CEM; iCEM's shrinking population and gd's seeding and
    backward passes and lm's Jacobians spread over the iterations (the time model's units)."""
    units = {
        planner: engine._validate_plan("test", _plan(0, planner=planner, planner_options=options)).units
        for planner, options in (("cem", None), ("icem", {"population_decay": 2.0}), ("gd", {"seed_samples": 32}), ("lm", {"trials": 2}))
    }
    h, s, it = SMALL_PLAN["horizon"], SMALL_PLAN["samples"], SMALL_PLAN["iterations"]
    assert units["lm"] == -(-(s * (1 + it * (h * 4 + 2))) // it) * h  # the Jacobian's T * A = h x 4 rollouts, 2 trials
    assert units["cem"] == s * h
    assert units["icem"] == -(-(16 + 8 + 8) // it) * h  # max(16 / 2^i, 2 x top-4)
    assert units["gd"] == -(-(32 + it * s * 3) // it) * h


def test_a_calibrated_weight_reaches_the_planner_as_the_raw_weight_it_stands_for():
    import torch

    from server.engine import Engine
    from wmvae.config import tiny_config
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel.build(tiny_config("test")).eval()
    model.set_action_bounds([-1.0] * 4, [1.0] * 4)
    model.config.novelty_train_mean = 0.5
    z = np.random.default_rng(3).normal(size=(2, 16, 32)).astype(np.float32)
    g0 = float(np.mean((z[0] - z[1]) ** 2))
    engine = Engine({"test": model}).start()
    try:
        def plan(**fields):
            inp = PlanInput("test", Observation("start_latent", latent=z[0]), Observation("goal_latent", latent=z[1]), seed=7, **{**SMALL_PLAN, **fields})
            return engine.submit_plan(inp).future.result(60).plan

        calibrated = plan(novelty_weight=0.3, novelty_scale="calibrated")
        raw = plan(novelty_weight=0.3 * g0 / (SMALL_PLAN["horizon"] * 0.5))
        unscaled = plan(novelty_weight=0.3)
    finally:
        engine.close(drain=False)
    np.testing.assert_allclose(calibrated.actions, raw.actions, rtol=1e-5, atol=1e-6)
    assert calibrated.novelty_cost == pytest.approx(raw.novelty_cost, rel=1e-5)
    assert calibrated.novelty_cost != pytest.approx(unscaled.novelty_cost, rel=1e-3)


def test_wrong_latent_shapes_are_refused(engine):
    start, goal = _images(0)
    wrong = Observation("start_latent", latent=np.zeros((16, 31), np.float32))
    with pytest.raises(InvalidArgument, match=r"start_latent.shape: must be \(N, D\) = \[16, 32\]"):
        engine.submit_plan(PlanInput("test", start=wrong, goal=goal))
    with pytest.raises(InvalidArgument, match="latents"):
        engine.submit_job("novelty", NoveltyInput("test", latents=np.zeros((2, 16, 3), np.float32)))
    with pytest.raises(InvalidArgument, match="actions"):
        engine.submit_job("rollout", RolloutInput("test", start, np.zeros((3, 5), np.float32)))


def test_latent_inputs_plan_like_their_images(engine, world_model):
    start, goal = _images(1)
    z = world_model.encode(np.stack([start.image, goal.image])).numpy()
    by_image = engine.submit_plan(_plan(1, seed=7, model=None)).future.result(30).plan  # no model: the only one
    by_latent = engine.submit_plan(
        PlanInput("test", Observation("start_latent", latent=z[0]), Observation("goal_latent", latent=z[1]), seed=7, **SMALL_PLAN)
    ).future.result(30).plan
    np.testing.assert_array_equal(by_image.actions, by_latent.actions)
    assert np.all(np.abs(by_image.actions) <= 1.0)  # within the model's action bounds


def test_close_drains_running_plans_then_refuses(world_model):
    engine = make_engine(world_model, step_delay_s=0.01)
    tickets = [engine.submit_plan(_plan(seed, iterations=10)) for seed in range(3)]
    closer = threading.Thread(target=engine.close, kwargs={"drain": True, "timeout_s": 30})
    closer.start()
    for t in tickets:
        assert t.future.result(30).plan.iterations == 10
    closer.join(30)
    with pytest.raises(Unavailable):
        engine.submit_plan(_plan(0))
    assert not engine.ready


def test_a_scaled_novelty_weight_of_zero_needs_no_trained_vae(engine):
    plan = engine.submit_plan(_plan(0, novelty_scale="calibrated")).future.result(30).plan
    assert plan.novelty_cost == 0.0 and np.isfinite(plan.total_cost)
