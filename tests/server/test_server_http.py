"""The HTTP API in process (FastAPI TestClient): every operation, auth, bad inputs, overload."""

from __future__ import annotations

import base64
import json
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

with warnings.catch_warnings():  # this Starlette's TestClient warns about its httpx backend on import
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from fastapi.routing import APIRoute

from server.http_app import _RustJSONRoute, create_app
from server.settings import ServerSettings
from server_testkit import (
    SMALL_PLAN,
    TOKEN,
    b64,
    histogram,
    hold,
    huge_png_header,
    jpeg_bytes,
    latent_json,
    make_engine,
    png_bytes,
    wait_until,
)

pytestmark = pytest.mark.integration
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def client(engine):
    app = create_app(engine, ServerSettings(token=TOKEN, max_body_bytes=2 * 1024 * 1024))
    with TestClient(app, base_url="http://localhost") as c:
        yield c


def _plan_body(seed: int = 0, **overrides) -> dict:
    return {"start_image": b64(png_bytes(seed)), "goal_image": b64(png_bytes(seed + 100)), "seed": seed, **SMALL_PLAN, **overrides}


def _assert_error(response, status: int, code: str, field: str | None = None) -> dict:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["code"] == code
    if field is not None:
        assert error["field"] == field and field in error["message"]
    return error


def test_models_lists_the_model_and_flags_the_random_encoder(client):
    data = client.get("/v1/models", headers=AUTH).json()
    (info,) = data["models"]
    assert info["name"] == "test" and info["encoder"] == "dinov2_tiny" and info["encoder_random_init"] is True
    assert info["latent_shape"] == [16, 32] and info["step_action_dim"] == 4 and info["history"] == 1
    assert info["action_low"] == [-1.0] * 4 and info["image_size"] == 56
    assert info["novelty_source"] == "vae" and info["dropout_samples"] == 0
    assert data["limits"]["max_body_bytes"] == 2 * 1024 * 1024


def test_plan_from_images_and_from_latents(client, world_model):
    body = _plan_body(3, goal_image=b64(jpeg_bytes(5)), novelty_weight=0.5)
    data = client.post("/v1/plan", json=body, headers=AUTH).json()
    actions = np.asarray(data["actions"])
    assert actions.shape == (3, 4) and np.all(np.abs(actions) <= 1.0)
    assert len(data["novelty"]) == 3 and data["iterations"] == 3 and data["model"] == "test"
    assert data["total_cost"] == pytest.approx(data["goal_cost"] + data["novelty_cost"])
    assert set(data["timings"]) == {"queue_s", "encode_s", "compute_s", "total_s"} and data["timings"]["encode_s"] > 0

    z = world_model.encode(np.zeros((2, 56, 56, 3), np.uint8)).numpy()
    body = {"start_latent": latent_json(z[0]), "goal_latent": latent_json(z[1]), **SMALL_PLAN,
            "warm_start": [[0.1, 0.2, 0.3, 0.4]]}
    data = client.post("/v1/plan", json=body, headers=AUTH).json()
    assert np.asarray(data["actions"]).shape == (3, 4) and data["timings"]["encode_s"] == 0
    assert data["elites"] is None  # CEM keeps none

    icem = client.post("/v1/plan", json={**body, "planner": "icem", "planner_options": {"keep_elites": 0.5}}, headers=AUTH).json()
    elites = np.asarray(icem["elites"])
    assert elites.shape == (2, 3, 4)  # half of the top 4, best first
    np.testing.assert_allclose(elites[0], icem["actions"], atol=1e-6)
    warm = {**body, "planner": "icem", "warm_elites": elites[:, 1:].tolist()}
    assert np.asarray(client.post("/v1/plan", json=warm, headers=AUTH).json()["actions"]).shape == (3, 4)


def test_rollout_returns_latents_and_frames_on_request(client):
    body = {"start_image": b64(png_bytes(1)), "actions": [[0.0, 0.1, 0.2, 0.3]] * 2, "return_latents": True, "return_frames": True}
    data = client.post("/v1/rollout", json=body, headers=AUTH).json()
    assert len(data["novelty"]) == 2 and data["latents"]["shape"] == [2, 16, 32]
    assert base64.b64decode(data["frames"][0])[:4] == b"\x89PNG"
    plain = client.post("/v1/rollout", json={**body, "return_latents": False, "return_frames": False}, headers=AUTH).json()
    assert plain["latents"] is None and plain["frames"] is None and plain["novelty"] == pytest.approx(data["novelty"])


def test_novelty_of_latents_and_images(client):
    latents = np.random.default_rng(0).normal(size=(3, 16, 32)).astype(np.float32)
    scores = client.post("/v1/novelty", json={"latents": latent_json(latents)}, headers=AUTH).json()["scores"]
    assert len(scores) == 3
    images = [b64(png_bytes(i)) for i in range(2)]
    assert len(client.post("/v1/novelty", json={"images": images}, headers=AUTH).json()["scores"]) == 2


def test_encode_images_and_refuse_an_empty_list(client):
    body = client.post("/v1/encode", json={"images": [b64(png_bytes(i)) for i in range(3)]}, headers=AUTH).json()
    assert body["latents"]["shape"] == [3, 16, 32] and body["model"]
    _assert_error(client.post("/v1/encode", json={"images": []}, headers=AUTH), 422, "INVALID_ARGUMENT")
    assert "/v1/encode" in client.get("/openapi.json").json()["paths"]


def test_health_readiness_docs_are_open_the_rest_needs_the_token(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}
    assert client.get("/docs").status_code == 200 and "/v1/plan" in client.get("/openapi.json").json()["paths"]
    for method, path in (("get", "/v1/models"), ("get", "/metrics"), ("post", "/v1/plan")):
        response = client.request(method, path, json=_plan_body())
        _assert_error(response, 401, "UNAUTHENTICATED")
        assert response.headers["www-authenticate"] == "Bearer"
    _assert_error(client.get("/v1/models", headers={"Authorization": "Bearer wrong"}), 401, "UNAUTHENTICATED")
    _assert_error(client.get("/v1/models", headers={"Authorization": TOKEN}), 401, "UNAUTHENTICATED")
    text = client.get("/metrics", headers=AUTH).text
    assert "wmvae_requests_total" in text and 'code="UNAUTHENTICATED"' in text


NAN_LATENT = {"data": b64(np.full((16, 32), np.nan, "<f4").tobytes()), "shape": [16, 32]}


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"start_image": b64(b"these bytes are not an image")}, "start_image"),
        ({"start_image": b64(huge_png_header(20000, 20000))}, "start_image"),
        ({"start_image": "not base64 !"}, "start_image"),
        ({"start_image": None, "start_latent": NAN_LATENT}, "start_latent"),
        ({"start_image": None, "start_latent": latent_json(np.zeros((16, 31)))}, "start_latent.shape"),
        ({"goal_image": None}, "goal_image"),
        ({"model": "no-such-model"}, "model"),
        ({"samples": 8, "topk": 9}, "topk"),
        ({"horizon": 0}, "horizon"),
        ({"iterations": 10**6}, "iterations"),
        ({"novelty_weight": -0.5}, "novelty_weight"),
        ({"samples": "many"}, "samples"),
        ({"unknown_field": 1}, "unknown_field"),
        ({"warm_start": [[0.0, 0.0], [0.0]]}, "warm_start"),
        ({"warm_elites": [[[0.0] * 4], [[0.0] * 4] * 2]}, "warm_elites"),
        ({"warm_elites": [[[0.0] * 4, [0.0] * 3]]}, "warm_elites[0]"),
        ({"warm_elites": [[[0.0] * 5]]}, "warm_elites"),
        ({"warm_elites": []}, "warm_elites"),
        ({"deadline_s": -1}, "deadline_s"),
        ({"planner": "bfgs"}, "planner"),
        ({"planner": "icem", "planner_options": {"keep_elites": 2}}, "planner_options.keep_elites"),
        ({"planner": "icem", "planner_options": {"keep_elites": "half"}}, "planner_options.keep_elites"),
        ({"planner": "icem", "planner_options": {"beta": 1}}, "planner_options.beta"),
        ({"planner": "gd", "planner_options": {"lr_final": 2}}, "planner_options.lr_final"),
        ({"planner": "lm", "planner_options": {"damping": -1}}, "planner_options.damping"),
        ({"planner": "lm", "samples": 4096, "topk": 1}, "samples"),  # x (1 + T * A) perturbed rollouts a step
        ({"novelty_scale": "per_scene"}, "novelty_scale"),
        ({"novelty_scale": 2}, "novelty_scale"),
    ],
)
def test_bad_inputs_get_422_naming_the_field(client, overrides, field):
    body = {k: v for k, v in {**_plan_body(), **overrides}.items() if v is not None}
    _assert_error(client.post("/v1/plan", json=body, headers=AUTH), 422, "INVALID_ARGUMENT", field)


def test_nan_in_json_numbers_and_broken_json(client):
    raw = b'{"start_image": "%s", "goal_image": "%s", "novelty_weight": NaN}' % (b64(png_bytes(0)).encode(), b64(png_bytes(1)).encode())
    headers = {**AUTH, "content-type": "application/json"}
    _assert_error(client.post("/v1/plan", content=raw, headers=headers), 422, "INVALID_ARGUMENT", "novelty_weight")
    broken = _assert_error(client.post("/v1/plan", content=b'{"start_image": ', headers=headers), 422, "INVALID_ARGUMENT", "body")
    assert "not valid JSON" in broken["message"]
    _assert_error(client.post("/v1/rollout", content=b"", headers=headers), 422, "INVALID_ARGUMENT", "body")
    # Nested too deep for the parser: 400, a body it gives up on.
    assert client.post("/v1/plan", content=b"[" * 100_000, headers=headers).status_code == 400
    assert client.post("/v1/novelty", content=b'{"latents": ' + b"[" * 1_000, headers=headers).status_code == 400


def test_json_bodies_are_parsed_by_the_rust_parser_on_every_route(client):
    """Every route parses its body with pydantic's parser, not json.loads (the event loop's
    cost per request, refusals included); they agree on what JSON means."""
    routes = [r for r in client.app.routes if isinstance(r, APIRoute)]
    assert {"/v1/plan", "/v1/rollout", "/v1/novelty", "/v1/encode"} <= {r.path for r in routes}
    assert all(isinstance(r, _RustJSONRoute) for r in routes)
    body = {**_plan_body(), "samples": 8, "novelty_weight": 0.0, "seed": 3}
    spaced = json.dumps(body, indent=3).encode()  # whitespace, and the last of a duplicated key wins
    duplicated = spaced[:-1] + b', "seed": 4}'
    headers = {**AUTH, "content-type": "application/json"}
    first = client.post("/v1/plan", content=spaced, headers=headers)
    again = client.post("/v1/plan", json=body, headers=AUTH)
    other = client.post("/v1/plan", content=duplicated, headers=headers)
    assert first.status_code == again.status_code == other.status_code == 200
    assert first.json()["actions"] == again.json()["actions"]
    assert other.json()["actions"] == client.post("/v1/plan", json={**body, "seed": 4}, headers=AUTH).json()["actions"]


def test_huge_body_gets_413_and_the_server_keeps_serving(client):
    big = {"start_image": "A" * (3 * 1024 * 1024), "goal_image": ""}
    _assert_error(client.post("/v1/plan", json=big, headers=AUTH), 413, "RESOURCE_EXHAUSTED")
    assert client.post("/v1/plan", json=_plan_body(), headers=AUTH).status_code == 200


def test_concurrent_plans_are_batched_and_match_solo_runs(world_model, gate):
    engine = make_engine(world_model, gate=gate)
    with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c:
        solo = [c.post("/v1/plan", json=_plan_body(s)).json()["actions"] for s in range(4)]
        entered = hold(engine, gate)
        with ThreadPoolExecutor(4) as pool:
            first = pool.submit(c.post, "/v1/plan", json=_plan_body(0))
            assert wait_until(entered.is_set)
            rest = [pool.submit(c.post, "/v1/plan", json=_plan_body(s)) for s in range(1, 4)]
            assert wait_until(lambda: engine.queued() == 3)
            gate.set()
            batched = [f.result(30).json()["actions"] for f in [first, *rest]]
        metrics = c.get("/metrics").text
    engine.close(drain=False)
    assert batched == solo
    requests = histogram(metrics, "wmvae_step_requests")
    assert requests["1.0"] < requests["_count"], "no world-model batch held more than one plan"


def test_queue_full_gets_429_with_retry_after_and_deadline_gets_504(world_model, gate):
    engine = make_engine(world_model, gate=gate, max_queue=1)
    with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c, ThreadPoolExecutor(2) as pool:
        entered = hold(engine, gate)
        running = pool.submit(c.post, "/v1/plan", json=_plan_body(0))
        assert wait_until(entered.is_set)
        late = c.post("/v1/plan", json=_plan_body(1, deadline_s=0.2))  # queued, then past its deadline
        _assert_error(late, 504, "DEADLINE_EXCEEDED")
        queued = pool.submit(c.post, "/v1/plan", json=_plan_body(2))  # takes the freed place
        assert wait_until(lambda: engine.queued() == 1)
        full = c.post("/v1/plan", json=_plan_body(3))
        error = _assert_error(full, 429, "RESOURCE_EXHAUSTED")
        assert int(full.headers["retry-after"]) >= 1 and error["retry_after_s"] >= 1
        gate.set()
        assert running.result(30).status_code == 200 and queued.result(30).status_code == 200
        assert c.post("/v1/plan", json=_plan_body(4)).status_code == 200
    engine.close(drain=False)


def test_draining_server_refuses_new_work_with_503(world_model):
    engine = make_engine(world_model)
    with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c:
        closer = threading.Thread(target=engine.close)
        closer.start()
        closer.join(10)
        _assert_error(c.post("/v1/plan", json=_plan_body()), 503, "UNAVAILABLE")
        assert c.get("/readyz").status_code == 503 and c.get("/healthz").status_code == 200


def test_metrics_of_several_replicas_merge_into_one_exposition_with_a_replica_label(engine):
    """What ``/metrics`` answers behind Ray Serve: every replica's samples, each named, one HELP per family."""
    from prometheus_client.parser import text_string_to_metric_families

    from server.metrics import Metrics, merge_expositions

    first, second = Metrics(), Metrics()
    first.queue_depth.labels("plan").set(3)
    second.queue_depth.labels("plan").set(5)
    second.observe_request("plan", "http", "OK", 0.2)
    merged = merge_expositions({"node-a:1": first.render(), "node-b:2": second.render()})
    families = {f.name: f for f in text_string_to_metric_families(merged.decode())}
    depth = {s.labels["replica"]: s.value for s in families["wmvae_queue_depth"].samples if s.labels["kind"] == "plan"}
    assert depth == {"node-a:1": 3.0, "node-b:2": 5.0}
    served = [s for s in families["wmvae_requests"].samples if s.name == "wmvae_requests_total"]
    assert [(s.labels["replica"], s.value) for s in served] == [("node-b:2", 1.0)]
    assert merged.decode().count("# TYPE wmvae_queue_depth gauge") == 1
    # The app answers /metrics with what it is given, behind the same token check.
    app = create_app(engine, ServerSettings(token=TOKEN), metrics_text=lambda: merged)
    with TestClient(app, base_url="http://localhost") as c:
        assert c.get("/metrics").status_code == 401
        assert c.get("/metrics", headers=AUTH).content == merged
