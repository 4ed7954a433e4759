"""Strict input on both transports: JSON types, clipped echoes, auth and host before the body,
content types, malformed protobuf, the OpenAPI document, outcomes counted under their real code."""

from __future__ import annotations

import os
import warnings

import grpc
import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from protos.grpc_gen import planner_pb2 as pb
from protos.grpc_gen import planner_pb2_grpc as pb_grpc
from server.http_app import create_app
from server.settings import ServerSettings
from server_testkit import SMALL_PLAN, TOKEN, hold, latent_json, make_engine, wait_until

pytestmark = pytest.mark.integration
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GRPC_AUTH = (("authorization", f"Bearer {TOKEN}"),)


@pytest.fixture(scope="module")
def client(engine):
    app = create_app(engine, ServerSettings(token=TOKEN, max_body_bytes=2 * 1024 * 1024))
    with TestClient(app, base_url="http://localhost") as c:
        yield c


@pytest.fixture(scope="module")
def latents(world_model):
    z = latent_json(np.zeros(world_model.latent_shape, np.float32))
    return {"start_latent": z, "goal_latent": z}


@pytest.mark.parametrize("field, value", [
    ("novelty_weight", True), ("samples", "16"), ("samples", True), ("horizon", 3.0), ("seed", "0"), ("deadline_s", "5"),
])
def test_json_types_are_strict_and_the_error_names_the_field(client, latents, field, value):
    r = client.post("/v1/plan", json={**latents, **SMALL_PLAN, field: value}, headers=AUTH)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == field


def test_an_integer_is_a_valid_float_and_valid_plans_still_reach_200(client, latents):
    r = client.post("/v1/plan", json={**latents, **SMALL_PLAN, "novelty_weight": 1, "deadline_s": 30}, headers=AUTH)
    assert r.status_code == 200, r.text


def test_long_values_are_not_echoed_in_full(client, latents):
    r = client.post("/v1/plan", json={**latents, **SMALL_PLAN, "model": "m" * 100_000}, headers=AUTH)
    assert r.status_code == 422 and len(r.content) < 2_000
    r = client.post("/v1/plan", json={**latents, **SMALL_PLAN, "x" * 50_000: 1}, headers=AUTH)
    assert r.status_code == 422 and len(r.content) < 2_000


def test_auth_is_checked_before_the_body_is_read_or_parsed(client):
    assert client.post("/v1/plan", content=b"{not json", headers={"content-type": "application/json"}).status_code == 401
    big = b" " * (3 * 1024 * 1024)  # over this app's 2 MiB limit
    r = client.post("/v1/plan", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert client.get("/healthz").status_code == 200 and client.get("/openapi.json").status_code == 200


def test_a_post_without_a_json_content_type_gets_415(client, latents):
    import json

    body = json.dumps({**latents, **SMALL_PLAN}).encode()
    for headers in ({}, {"content-type": "text/plain"}, {"content-type": "application/x-www-form-urlencoded"}):
        r = client.post("/v1/plan", content=body, headers={**AUTH, **headers})
        assert r.status_code == 415 and r.json()["error"]["field"] == "content-type"
    ok = client.post("/v1/plan", content=body, headers={**AUTH, "content-type": "application/json; charset=utf-8"})
    assert ok.status_code == 200


def test_a_loopback_server_answers_only_to_loopback_host_names(engine):
    app = create_app(engine, ServerSettings())
    with TestClient(app, base_url="http://localhost:8000") as c:
        assert c.get("/healthz").status_code == 200
        for host in ("127.0.0.1:8000", "[::1]:8000", "LOCALHOST"):
            assert c.get("/healthz", headers={"host": host}).status_code == 200, host
        for host in ("attacker.example", "attacker.example:8000", "127.0.0.1.attacker.example", ""):
            r = c.get("/v1/models", headers={"host": host})
            assert r.status_code == 400 and r.json()["error"]["field"] == "host", host
    configured = create_app(engine, ServerSettings(allowed_hosts=("planner.internal", ".example.org")))
    with TestClient(configured, base_url="http://planner.internal") as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/healthz", headers={"host": "a.example.org"}).status_code == 200
        assert c.get("/healthz", headers={"host": "localhost"}).status_code == 400
    anywhere = create_app(engine, ServerSettings(host="0.0.0.0"))
    with TestClient(anywhere, base_url="http://10.1.2.3") as c:
        assert c.get("/healthz").status_code == 200


def test_openapi_documents_every_status_with_examples_and_a_valid_plan_example(client):
    doc = client.get("/openapi.json").json()
    plan = doc["paths"]["/v1/plan"]["post"]
    assert {"200", "400", "401", "413", "415", "422", "429", "499", "500", "503", "504"} <= set(plan["responses"])
    for status, entry in plan["responses"].items():
        if status != "200":
            assert entry["content"]["application/json"]["example"]["error"]["code"], status
    (example,) = plan["requestBody"]["content"]["application/json"]["examples"].values()
    r = client.post("/v1/plan", json=example["value"], headers=AUTH)
    assert r.status_code == 200, r.text
    for op in ("rollout", "novelty"):
        (example,) = doc["paths"][f"/v1/{op}"]["post"]["requestBody"]["content"]["application/json"]["examples"].values()
        assert client.post(f"/v1/{op}", json=example["value"], headers=AUTH).status_code == 200


def _count(text: str, **labels) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    total = 0.0
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name.endswith("_total") and all(s.labels.get(k) == v for k, v in labels.items()):
                total += s.value
    return total


def test_malformed_protobuf_gets_invalid_argument_and_is_counted(running_server, engine):
    before = _count(engine.metrics.render().decode(), operation="plan", transport="grpc", code="INVALID_ARGUMENT")
    with grpc.insecure_channel(f"127.0.0.1:{running_server.grpc_port}") as ch:
        raw = ch.unary_unary("/wmvae.v1.Planner/Plan")
        for i in range(9):
            with pytest.raises(grpc.RpcError) as info:
                raw(os.urandom(1024) if i else b"\xff" * 7, metadata=GRPC_AUTH, timeout=30)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
        stub = pb_grpc.PlannerStub(ch)
        with pytest.raises(grpc.RpcError) as info:
            stub.Plan(pb.PlanRequest(model="m" * (1 << 20)), metadata=GRPC_AUTH, timeout=30)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and len(info.value.details()) < 2_000
    # The server counts a call just after its status went out: poll.
    assert wait_until(lambda: _count(
        engine.metrics.render().decode(), operation="plan", transport="grpc", code="INVALID_ARGUMENT") - before == 10)


def test_deadline_expiries_are_counted_as_deadlines_on_both_transports(world_model, gate):
    from server.runtime import PlannerServer

    engine = make_engine(world_model, gate=gate)
    server = PlannerServer(engine, ServerSettings(http_port=0, grpc_port=0)).start_background()
    try:
        z = latent_json(np.zeros(world_model.latent_shape, np.float32))
        entered = hold(engine, gate)
        with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c:
            r = c.post("/v1/plan", json={"start_latent": z, "goal_latent": z, **SMALL_PLAN, "deadline_s": 0.3})
            assert r.status_code == 504
        assert wait_until(entered.is_set)  # the engine is held inside the first plan's step
        arr = np.zeros(world_model.latent_shape, "<f4")
        tensor = pb.Tensor(shape=list(arr.shape), data=arr.tobytes())
        with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
            with pytest.raises(grpc.RpcError) as info:
                pb_grpc.PlannerStub(ch).Plan(pb.PlanRequest(start_latent=tensor, goal_latent=tensor, **SMALL_PLAN), timeout=0.3)
            assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        text = engine.metrics.render().decode()
        assert wait_until(lambda: _count(engine.metrics.render().decode(), operation="plan", transport="grpc", code="DEADLINE_EXCEEDED") == 1)
        assert _count(text, operation="plan", transport="http", code="DEADLINE_EXCEEDED") == 1
        assert _count(engine.metrics.render().decode(), reason="deadline") >= 2
        assert _count(engine.metrics.render().decode(), transport="grpc", code="CANCELLED") == 0
    finally:
        gate.set()
        server.stop_background()
        engine.close(drain=False)


@pytest.mark.parametrize("field, value", [("iterations", 2**63), ("iterations", 2**31 - 1), ("samples", 10**30), ("horizon", 2**40)])
def test_sizes_far_beyond_the_limits_are_refused_at_once(running_server, latents, field, value):
    """The server works out a plan's cost before decoding it: out of range sizes must not make
    that count run for ever on the event loop (a single such request used to hang the server)."""
    import threading

    import httpx

    answers: dict = {}

    def ask() -> None:
        answers["http"] = httpx.post(f"http://127.0.0.1:{running_server.http_port}/v1/plan",
                                     json={**latents, **SMALL_PLAN, field: value, "deadline_s": 5}, headers=AUTH, timeout=60)
        if value < 2**31:  # the proto's fields are int32
            z = np.zeros((int(latents["start_latent"]["shape"][0]), int(latents["start_latent"]["shape"][1])), np.float32)
            tensor = pb.Tensor(shape=list(z.shape), data=z.tobytes(), dtype="float32")
            with grpc.insecure_channel(f"127.0.0.1:{running_server.grpc_port}") as ch:
                request = pb.PlanRequest(start_latent=tensor, goal_latent=tensor, deadline_s=5, **{**SMALL_PLAN, field: value})
                try:
                    pb_grpc.PlannerStub(ch).Plan(request, metadata=GRPC_AUTH, timeout=60)
                except grpc.RpcError as exc:
                    answers["grpc"] = exc

    thread = threading.Thread(target=ask, daemon=True)
    thread.start()
    thread.join(30)
    assert not thread.is_alive(), "the server did not answer"
    assert answers["http"].status_code == 422 and answers["http"].json()["error"]["field"] == field, answers["http"].text
    if value < 2**31:
        assert answers["grpc"].code() == grpc.StatusCode.INVALID_ARGUMENT and field in answers["grpc"].details()
    assert httpx.get(f"http://127.0.0.1:{running_server.http_port}/healthz", timeout=10).status_code == 200
