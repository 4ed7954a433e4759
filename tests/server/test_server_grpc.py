"""The gRPC service on a loopback port: every operation, health, reflection, auth, errors, overload."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from protos.grpc_gen import planner_pb2 as pb
from protos.grpc_gen import planner_pb2_grpc as pb_grpc
from server.runtime import PlannerServer
from server.settings import ServerSettings
from server_testkit import SMALL_PLAN, TOKEN, histogram, hold, huge_png_header, make_engine, png_bytes, wait_until

pytestmark = pytest.mark.integration
AUTH = (("authorization", f"Bearer {TOKEN}"),)
TIMEOUT_S = 30


@pytest.fixture(scope="module")
def channel(running_server):
    with grpc.insecure_channel(f"127.0.0.1:{running_server.grpc_port}") as ch:
        yield ch


@pytest.fixture(scope="module")
def stub(channel):
    return pb_grpc.PlannerStub(channel)


def _tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, "<f4")
    return pb.Tensor(shape=list(array.shape), data=array.tobytes(), dtype="float32")


def _array(t: pb.Tensor) -> np.ndarray:
    return np.frombuffer(t.data, "<f4").reshape(list(t.shape))


def _plan(seed: int = 0, **overrides) -> pb.PlanRequest:
    fields = {"start_image": png_bytes(seed), "goal_image": png_bytes(seed + 100), "seed": seed, **SMALL_PLAN, **overrides}
    return pb.PlanRequest(**fields)


def _error(call, *args, **kwargs) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        call(*args, timeout=TIMEOUT_S, **kwargs)
    return info.value


def test_every_operation(stub):
    models = stub.Models(pb.ModelsRequest(), metadata=AUTH, timeout=TIMEOUT_S)
    (info,) = models.models
    assert info.name == "test" and info.encoder_random_init and list(info.latent_shape) == [16, 32]
    assert list(info.action_high) == [1.0] * 4 and models.limits.max_horizon == 64
    assert info.novelty_source == "vae" and info.dropout_samples == 0

    plan = stub.Plan(_plan(1, novelty_weight=0.25), metadata=AUTH, timeout=TIMEOUT_S)
    actions = _array(plan.actions)
    assert actions.shape == (3, 4) and np.all(np.abs(actions) <= 1) and len(plan.novelty) == 3
    assert plan.iterations == 3 and plan.stop_reason == "iterations" and plan.timings.total_s > 0

    rollout = stub.Rollout(
        pb.RolloutRequest(start_image=png_bytes(2), actions=_tensor(actions), return_latents=True, return_frames=True),
        metadata=AUTH, timeout=TIMEOUT_S,
    )
    assert _array(rollout.latents).shape == (3, 16, 32) and len(rollout.frames) == 3 and rollout.frames[0][:4] == b"\x89PNG"
    bare = stub.Rollout(pb.RolloutRequest(start_image=png_bytes(2), actions=_tensor(actions)), metadata=AUTH, timeout=TIMEOUT_S)
    assert not bare.HasField("latents") and not bare.frames

    scores = stub.Novelty(pb.NoveltyRequest(latents=rollout.latents), metadata=AUTH, timeout=TIMEOUT_S).scores
    np.testing.assert_allclose(scores, rollout.novelty, rtol=1e-5)
    assert len(stub.Novelty(pb.NoveltyRequest(images=[png_bytes(3)] * 2), metadata=AUTH, timeout=TIMEOUT_S).scores) == 2

    encoded = stub.Encode(pb.EncodeRequest(images=[png_bytes(3)] * 2), metadata=AUTH, timeout=TIMEOUT_S)
    assert _array(encoded.latents).shape == (2, 16, 32) and encoded.timings.total_s > 0
    error = _error(stub.Encode, pb.EncodeRequest(images=[b"not an image"]), metadata=AUTH)
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and error.details().startswith("images[0]")


def test_same_plan_over_grpc_and_from_latents(stub, world_model):
    rng = np.random.default_rng(0)
    z = rng.normal(size=(2, 16, 32)).astype(np.float32)
    request = pb.PlanRequest(start_latent=_tensor(z[0]), goal_latent=_tensor(z[1]), seed=5, **SMALL_PLAN)
    a = _array(stub.Plan(request, metadata=AUTH, timeout=TIMEOUT_S).actions)
    b = _array(stub.Plan(request, metadata=AUTH, timeout=TIMEOUT_S).actions)
    np.testing.assert_array_equal(a, b)


def test_each_planner_is_selectable_per_request_and_deterministic(stub):
    rng = np.random.default_rng(0)
    z = rng.normal(size=(2, 16, 32)).astype(np.float32)
    fields = dict(start_latent=_tensor(z[0]), goal_latent=_tensor(z[1]), seed=5, **SMALL_PLAN)
    icem = pb.PlanRequest(planner="icem", planner_options={"noise_beta": 1.0}, **fields)
    a = _array(stub.Plan(icem, metadata=AUTH, timeout=TIMEOUT_S).actions)
    b = _array(stub.Plan(icem, metadata=AUTH, timeout=TIMEOUT_S).actions)
    cem = _array(stub.Plan(pb.PlanRequest(**fields), metadata=AUTH, timeout=TIMEOUT_S).actions)
    np.testing.assert_array_equal(a, b)
    assert a.shape == cem.shape == (3, 4) and not np.array_equal(a, cem)
    for name in ("mppi", "gd", "lm"):
        plan = stub.Plan(pb.PlanRequest(planner=name, **fields), metadata=AUTH, timeout=TIMEOUT_S)
        assert _array(plan.actions).shape == (3, 4) and plan.iterations == SMALL_PLAN["iterations"]
        assert not plan.HasField("elites")  # they keep no elites


def test_icem_answers_its_kept_elites_and_takes_them_back_as_warm_elites(stub):
    z = np.random.default_rng(1).normal(size=(2, 16, 32)).astype(np.float32)
    fields = dict(start_latent=_tensor(z[0]), goal_latent=_tensor(z[1]), seed=5, planner="icem", **SMALL_PLAN)
    plan = stub.Plan(pb.PlanRequest(**fields), metadata=AUTH, timeout=TIMEOUT_S)
    elites = _array(plan.elites)
    assert elites.shape == (1, 3, 4) and np.all(np.abs(elites) <= 1.0)  # int(0.3 x top-4) = 1, best first
    np.testing.assert_allclose(elites[0], _array(plan.actions), atol=1e-6)
    again = stub.Plan(pb.PlanRequest(warm_elites=_tensor(elites[:, 1:]), **fields), metadata=AUTH, timeout=TIMEOUT_S)
    assert _array(again.actions).shape == (3, 4)


def test_health_and_reflection_need_no_token(channel):
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "wmvae.v1.Planner"):
        response = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=TIMEOUT_S)
        assert response.status == health_pb2.HealthCheckResponse.SERVING
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    answers = list(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=TIMEOUT_S))
    names = {s.name for s in answers[0].list_services_response.service}
    assert {"wmvae.v1.Planner", "grpc.health.v1.Health"} <= names


def test_missing_or_wrong_token_is_unauthenticated(stub):
    assert _error(stub.Models, pb.ModelsRequest()).code() == grpc.StatusCode.UNAUTHENTICATED
    wrong = (("authorization", "Bearer nope"),)
    assert _error(stub.Plan, _plan(), metadata=wrong).code() == grpc.StatusCode.UNAUTHENTICATED


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"start_image": b"these bytes are not an image"}, "start_image"),
        ({"start_image": huge_png_header(20000, 20000)}, "start_image"),
        ({"start_image": None, "start_latent": _tensor(np.full((16, 32), np.nan))}, "start_latent"),
        ({"start_image": None, "start_latent": _tensor(np.zeros((4, 16, 32)))}, "start_latent.shape"),
        ({"start_image": None, "start_latent": pb.Tensor(shape=[16, 32], data=b"\x00" * 10)}, "start_latent.data"),
        ({"goal_image": None}, "goal_image"),
        ({"model": "no-such-model"}, "model"),
        ({"topk": 17}, "topk"),
        ({"samples": -3}, "samples"),
        ({"novelty_weight": float("nan")}, "novelty_weight"),
        ({"warm_start": _tensor(np.zeros((2, 7)))}, "warm_start"),
        ({"warm_elites": _tensor(np.zeros((2, 4)))}, "warm_elites"),  # (T, A), not (E, T, A)
        ({"warm_elites": _tensor(np.zeros((16, 2, 4)))}, "warm_elites"),  # > samples - 1
        ({"deadline_s": 1e9}, "deadline_s"),
        ({"planner": "bfgs"}, "planner"),
        ({"planner": "icem", "planner_options": {"noise_beta": 5.0}}, "planner_options.noise_beta"),
        ({"planner": "gd", "planner_options": {"seed_samples": 1.0}}, "planner_options.seed_samples"),  # < samples
        ({"planner": "lm", "planner_options": {"trials": 0.0}}, "planner_options.trials"),
        ({"novelty_scale": "per_scene"}, "novelty_scale"),
    ],
)
def test_bad_inputs_are_invalid_argument_naming_the_field(stub, overrides, field):
    fields = {"start_image": png_bytes(0), "goal_image": png_bytes(1), **SMALL_PLAN, **overrides}
    request = pb.PlanRequest(**{k: v for k, v in fields.items() if v is not None})
    error = _error(stub.Plan, request, metadata=AUTH)
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and error.details().startswith(field)
    assert dict(error.trailing_metadata())["wmvae-field"] == field


def test_huge_message_is_refused_and_the_server_keeps_serving(stub):
    huge = pb.PlanRequest(start_image=b"\x00" * (17 * 1024 * 1024), goal_image=png_bytes(1))
    assert _error(stub.Plan, huge, metadata=AUTH).code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stub.Plan(_plan(), metadata=AUTH, timeout=TIMEOUT_S).iterations == 3


@pytest.fixture
def gated(world_model, gate):
    """A server whose engine waits on ``gate`` in every CEM step, with a queue of 2."""
    engine = make_engine(world_model, gate=gate, max_queue=2)
    server = PlannerServer(engine, ServerSettings(http_port=0, grpc_port=0)).start_background()
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
        yield engine, pb_grpc.PlannerStub(ch)
        gate.set()
    server.stop_background()


def test_concurrent_plans_are_batched_and_match_solo_runs(gated, gate):
    engine, stub = gated
    solo = [_array(stub.Plan(_plan(s), timeout=TIMEOUT_S).actions) for s in range(3)]
    entered = hold(engine, gate)
    first = stub.Plan.future(_plan(0), timeout=TIMEOUT_S)
    assert wait_until(entered.is_set)
    rest = [stub.Plan.future(_plan(s), timeout=TIMEOUT_S) for s in (1, 2)]
    assert wait_until(lambda: engine.queued() == 2)
    gate.set()
    for expected, call in zip(solo, [first, *rest]):
        np.testing.assert_array_equal(_array(call.result().actions), expected)
    requests = histogram(engine.metrics.render().decode(), "wmvae_step_requests")
    assert requests["1.0"] < requests["_count"], "no world-model batch held more than one plan"


def test_queue_full_deadline_and_cancellation(gated, gate):
    engine, stub = gated
    entered = hold(engine, gate)
    running = stub.Plan.future(_plan(0), timeout=TIMEOUT_S)
    assert wait_until(entered.is_set)

    late = _error(stub.Plan, _plan(1, deadline_s=0.2))
    assert late.code() == grpc.StatusCode.DEADLINE_EXCEEDED

    queued = [stub.Plan.future(_plan(s), timeout=TIMEOUT_S) for s in (2, 3)]
    assert wait_until(lambda: engine.queued() == 2)
    full = _error(stub.Plan, _plan(4))
    assert full.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    metadata = dict(full.trailing_metadata())
    assert int(metadata["retry-after"]) >= 1 and int(metadata["grpc-retry-pushback-ms"]) >= 1000

    queued[0].cancel()  # the client gives up: its place is free at once
    assert wait_until(lambda: engine.queued() == 1)
    replacement = stub.Plan.future(_plan(5), timeout=TIMEOUT_S)
    gate.set()
    assert running.result().iterations == queued[1].result().iterations == replacement.result().iterations == 3
