"""A server whose model scores planned steps by the predictor's dropout disagreement (--novelty-source)."""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import pytest
import torch

with warnings.catch_warnings():  # this Starlette's TestClient warns about its httpx backend on import
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from server.http_app import create_app
from server.settings import ServerSettings
from server_testkit import SMALL_PLAN, latent_json, make_engine

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def dropout_model():
    from wmvae.config import tiny_config
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel.build(tiny_config("test")).eval()
    model.set_action_bounds([-1.0] * 4, [1.0] * 4)
    model.set_novelty_source("dropout", 2)
    return model


@pytest.fixture(scope="module")
def client(dropout_model):
    engine = make_engine(dropout_model)
    with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c:
        yield c
    engine.close(drain=False)


def _latents(model, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(model.latent_shape).astype(np.float32)


def _plan(model, **overrides) -> dict:
    return {"start_latent": latent_json(_latents(model, 1)), "goal_latent": latent_json(_latents(model, 2)),
            **SMALL_PLAN, **overrides}


def test_models_say_what_novelty_is(client):
    (info,) = client.get("/v1/models").json()["models"]
    assert info["novelty_source"] == "dropout" and info["dropout_samples"] == 2


def test_plans_and_rollouts_report_the_disagreement(client, dropout_model):
    plan = client.post("/v1/plan", json=_plan(dropout_model, novelty_weight=0.5))
    assert plan.status_code == 200, plan.text
    body = plan.json()
    actions = np.asarray(body["actions"], dtype=np.float32)
    rollout = client.post("/v1/rollout", json={"start_latent": latent_json(_latents(dropout_model, 1)),
                                               "actions": actions.tolist()})
    assert rollout.status_code == 200, rollout.text
    with torch.no_grad():
        a = dropout_model.normalize_actions(torch.from_numpy(actions))[None]
        z0 = torch.from_numpy(_latents(dropout_model, 1))[None, None]
        expected = dropout_model.rollout_with_novelty(z0, a)[1][0].numpy()
    np.testing.assert_allclose(rollout.json()["novelty"], expected, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(body["novelty"], expected, rtol=1e-3, atol=1e-9)
    assert body["novelty_cost"] == pytest.approx(0.5 * sum(body["novelty"]), rel=1e-5)


@pytest.mark.parametrize("overrides, field, words", [
    ({"novelty_weight": 0.5, "novelty_scale": "calibrated"}, "novelty_scale", "needs the model's dropout_train_mean > 0"),
    ({"novelty_weight": 0.5, "planner": "gd"}, None, "'gd' descends the VAE's novelty score only"),
])
def test_what_the_source_cannot_do_is_a_422_that_says_why(client, dropout_model, overrides, field, words):
    response = client.post("/v1/plan", json=_plan(dropout_model, **overrides))
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "INVALID_ARGUMENT" and words in error["message"]
    if field is not None:
        assert error["field"] == field


def test_a_measured_dropout_unit_is_shown_and_scales_a_calibrated_weight(dropout_model):
    import copy

    model = copy.deepcopy(dropout_model)
    model.config.dropout_train_mean = 2e-3
    engine = make_engine(model)
    try:
        with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c:
            (info,) = c.get("/v1/models").json()["models"]
            assert info["dropout_train_mean"] == pytest.approx(2e-3)
            response = c.post("/v1/plan", json=_plan(model, novelty_weight=1.0, novelty_scale="calibrated"))
    finally:
        engine.close(drain=False)
    assert response.status_code == 200, response.text
    body = response.json()
    g0 = float(((_latents(model, 1) - _latents(model, 2)) ** 2).mean())
    horizon = SMALL_PLAN["horizon"]
    assert body["novelty_cost"] == pytest.approx(g0 / (horizon * 2e-3) * sum(body["novelty"]), rel=1e-4)


def test_serve_names_a_bad_dropout_setting(checkpoint_dir):
    from server.cli import add_arguments, build_engine

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--checkpoint", "x"]).novelty_source == "vae"
    with pytest.raises(SystemExit):
        parser.parse_args(["--checkpoint", "x", "--novelty-source", "ensemble"])
    args = parser.parse_args(["--checkpoint", str(checkpoint_dir), "--novelty-source", "dropout", "--dropout-samples", "1",
                              "--no-warmup"])
    with pytest.raises(ValueError, match="--novelty-source dropout --dropout-samples 1: model test: .*>= 2"):
        build_engine(args)
