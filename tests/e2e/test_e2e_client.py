"""Every client verb against the real server (engine, FastAPI, grpc.aio) over both transports."""

from __future__ import annotations

import numpy as np
import pytest

import client
from client import PlannerError

pytestmark = pytest.mark.integration


@pytest.fixture(params=["http", "grpc"])
def planner(request, live_server):
    with client.connect(live_server[request.param], timeout_s=60) as c:
        yield c


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (64, 64, 3), dtype=np.uint8)


def test_every_verb(planner, live_server):
    (info,) = planner.models()
    assert info.name == "granular" and info.random_init_encoder and info.latent_shape == (16, 32)
    assert info.training_data_sha256 == live_server["training_data_sha256"]  # on both wires
    assert planner.health().ready
    plan = planner.plan(_image(0), _image(1), horizon=3, samples=8, topk=2, iterations=2, novelty_weight=0.5, seed=4,
                        warm_start=np.zeros((2, 4), np.float32))
    assert plan.actions.shape == (3, 4) and plan.iterations == 2 and plan.novelty.shape == (3,)
    assert np.all(plan.actions >= info.action_low) and np.all(plan.actions <= info.action_high)
    assert plan.total_cost == pytest.approx(plan.goal_cost + plan.novelty_cost, rel=1e-5)
    assert 0 < plan.timings.server_total_s <= plan.timings.round_trip_s
    again = planner.plan(_image(0), _image(1), horizon=3, samples=8, topk=2, iterations=2, novelty_weight=0.5, seed=4,
                         warm_start=np.zeros((2, 4), np.float32))
    np.testing.assert_allclose(again.actions, plan.actions)  # same request and seed, same plan

    r = planner.rollout(_image(0), plan.actions, decode=True, return_latents=True)
    assert r.latents.shape == (3, 16, 32) and r.images.shape == (3, 56, 56, 3) and r.novelty.shape == (3,)
    np.testing.assert_allclose(r.novelty, plan.novelty, rtol=1e-4, atol=1e-5)
    # Latents in, scores out: the rollout's latents score as the rollout said.
    scores = planner.novelty(r.latents).scores
    np.testing.assert_allclose(scores, r.novelty, rtol=1e-4, atol=1e-5)
    assert planner.novelty([_image(2), _image(3)]).scores.shape == (2,)
    z_plan = planner.plan(r.latents[0], r.latents[-1], horizon=2, samples=8, topk=2, iterations=1)
    assert z_plan.actions.shape == (2, 4)


def test_encode_gives_the_latents_that_the_other_verbs_take(planner):
    images = [_image(2), _image(3)]
    encoded = planner.encode(images)
    assert encoded.latents.shape == (2, 16, 32) and encoded.latents.dtype == np.float32 and encoded.model == "granular"
    assert encoded.timings.server_total_s > 0
    # An image and its latent are the same observation to the server.
    np.testing.assert_allclose(planner.novelty(encoded.latents).scores, planner.novelty(images).scores, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(planner.encode(images[0]).latents[0], encoded.latents[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="encode takes"):
        planner.encode([np.zeros((16, 32), np.float32)])


def test_the_servers_message_reaches_the_caller(planner):
    with pytest.raises(PlannerError) as info:
        planner.plan(_image(0), _image(1), samples=4, topk=8)
    assert info.value.status == 422 and "topk" in info.value.message
    with pytest.raises(PlannerError) as info:
        planner.plan(_image(0), _image(1), model="cloth")
    assert "unknown model 'cloth'" in info.value.message
