"""Property-based fuzzing of both transports (hypothesis, bounded example counts).

HTTP: valid plans answer 200; bodies with fields of any JSON type, unknown fields, junk
base64 and junk JSON answer a documented 4xx with the error body, never a 5xx. gRPC:
arbitrary bytes as a request message answer INVALID_ARGUMENT or, where they happen to
parse, a documented status. The long run (>= 50,000 requests) is benchmarks/fuzz_server.py.
"""

from __future__ import annotations

import json
import warnings

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from server.http_app import create_app
from server.settings import ServerSettings
from server_testkit import TOKEN, latent_json

pytestmark = pytest.mark.integration
AUTH = {"Authorization": f"Bearer {TOKEN}"}
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
PLAN_FIELDS = ("model", "start_image", "start_latent", "goal_image", "goal_latent", "horizon", "samples", "topk",
               "iterations", "novelty_weight", "seed", "warm_start", "deadline_s")
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@pytest.fixture(scope="module")
def client(engine):
    app = create_app(engine, ServerSettings(token=TOKEN, max_body_bytes=1024 * 1024))
    with TestClient(app, base_url="http://localhost") as c:
        yield c


@pytest.fixture(scope="module")
def documented(client):
    doc = client.get("/openapi.json").json()
    return {path: {int(s) for s in op["post"]["responses"]} for path, op in doc["paths"].items() if "post" in op}


@st.composite
def valid_plans(draw, latent_shape):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    samples = draw(st.integers(1, 12))
    return {
        "start_latent": latent_json(rng.normal(size=latent_shape).astype(np.float32)),
        "goal_latent": latent_json(rng.normal(size=latent_shape).astype(np.float32)),
        "horizon": draw(st.integers(1, 3)), "samples": samples, "topk": draw(st.integers(1, samples)),
        "iterations": draw(st.integers(1, 2)), "novelty_weight": draw(st.floats(0, 10)) if draw(st.booleans()) else 0,
        "seed": draw(st.integers(0, 2**63 - 1)),
    }


def _assert_documented(response, documented_statuses: set[int]) -> None:
    assert response.status_code < 500, response.text
    assert response.status_code in documented_statuses, (response.status_code, response.text[:300])
    if response.status_code >= 400:
        error = response.json()["error"]
        assert error["code"] and error["message"] and len(response.content) < 4_000


def test_valid_plans_answer_200(client, world_model):
    @FUZZ
    @given(body=valid_plans(world_model.latent_shape))
    def run(body):
        r = client.post("/v1/plan", json=body, headers=AUTH)
        assert r.status_code == 200, r.text
        assert len(r.json()["actions"]) == body["horizon"]

    run()


def test_plans_with_any_field_of_any_type_answer_a_documented_4xx(client, world_model, documented):
    z = latent_json(np.zeros(world_model.latent_shape, np.float32))
    base = {"start_latent": z, "goal_latent": z, "horizon": 2, "samples": 4, "iterations": 1}

    @FUZZ
    @given(changes=st.dictionaries(st.sampled_from(PLAN_FIELDS) | st.text(max_size=12), json_values, min_size=1, max_size=3))
    def run(changes):
        r = client.post("/v1/plan", json={**base, **changes}, headers=AUTH)
        _assert_documented(r, documented["/v1/plan"])

    run()


@pytest.mark.parametrize("path", ["/v1/plan", "/v1/rollout", "/v1/novelty"])
def test_junk_bodies_answer_a_documented_4xx(client, documented, path):
    @FUZZ
    @given(body=st.binary(max_size=300) | json_values.map(lambda v: json.dumps(v).encode()))
    def run(body):
        r = client.post(path, content=body, headers={**AUTH, "content-type": "application/json"})
        _assert_documented(r, documented[path])
        assert r.status_code != 200

    run()


def test_arbitrary_bytes_over_grpc_answer_invalid_argument_or_a_documented_status(running_server):
    allowed = {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.UNAUTHENTICATED}
    with grpc.insecure_channel(f"127.0.0.1:{running_server.grpc_port}") as ch:
        calls = {name: ch.unary_unary(f"/wmvae.v1.Planner/{name}") for name in ("Plan", "Rollout", "Novelty")}

        @FUZZ
        @given(name=st.sampled_from(sorted(calls)), data=st.binary(min_size=1, max_size=200))
        def run(name, data):
            with pytest.raises(grpc.RpcError) as info:
                calls[name](data, metadata=(("authorization", f"Bearer {TOKEN}"),), timeout=30)
            assert info.value.code() in allowed, (info.value.code(), info.value.details())

        run()
