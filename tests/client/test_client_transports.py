"""The client against fake servers over HTTP and gRPC: encoding, results, retries, errors."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np
import pytest

import client
from client import PlannerError, PlanResult, RetryPolicy, ServerUnavailable

pytestmark = pytest.mark.integration

FAST_RETRY = RetryPolicy(max_attempts=4, base_delay_s=0.01, max_delay_s=0.05)


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (32, 32, 3), dtype=np.uint8)


def test_import_client_does_not_import_torch_or_the_server():
    code = (
        "import sys, client\n"
        "c = client.connect('http://127.0.0.1:9'); g = client.connect('grpc://127.0.0.1:9')\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'fastapi', 'uvicorn', 'wmvae', 'server')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_connect_picks_the_transport_from_the_scheme():
    assert type(client.connect("http://127.0.0.1:9")).__name__ == "HttpPlannerClient"
    assert type(client.connect("grpc://127.0.0.1:9")).__name__ == "GrpcPlannerClient"
    with pytest.raises(ValueError, match="scheme"):
        client.connect("127.0.0.1:9")
    with pytest.raises(ValueError, match="unsupported"):
        client.connect("ftp://127.0.0.1:9")


def test_plan_with_images_and_warm_start(fake):
    url, script = fake
    warm = np.array([[0.1, 0.2, 0.3, 0.4], [0.0, -0.1, 0.1, 0.2]], np.float32)
    with client.connect(url, retry=FAST_RETRY) as c:
        plan = c.plan(
            _image(0), _image(1), model="granular", novelty_weight=0.25, horizon=3, samples=16, topk=4, iterations=2, seed=7,
            warm_start=warm, planner="icem", planner_options={"noise_beta": 1.5}, novelty_scale="calibrated",
        )
    assert isinstance(plan, PlanResult)
    assert plan.actions.shape == (3, 4) and plan.actions.dtype == np.float32
    np.testing.assert_allclose(plan.actions[:2], warm)
    assert plan.elites is None
    assert plan.total_cost == pytest.approx(1.5) and plan.goal_cost == pytest.approx(1.0)
    assert plan.novelty.shape == (3,) and plan.iterations == 2
    assert plan.timings.server_total_s == pytest.approx(0.01)
    assert plan.timings.round_trip_s > 0 and plan.timings.attempts == 1
    assert plan.timings.transport_s == pytest.approx(max(0.0, plan.timings.round_trip_s - 0.01))
    req = script.requests[-1]
    if isinstance(req, dict):  # HTTP: PNG images, the fields of the proto
        assert req["novelty_weight"] == 0.25 and req["samples"] == 16 and req["seed"] == 7
        assert req["planner"] == "icem" and req["planner_options"] == {"noise_beta": 1.5} and req["novelty_scale"] == "calibrated"
        assert plan.extra["start_shape"] == [32, 32, 3]
    else:
        assert req.novelty_weight == 0.25 and req.samples == 16 and req.start_image[:4] == b"\x89PNG"
        assert req.planner == "icem" and dict(req.planner_options) == {"noise_beta": 1.5} and req.novelty_scale == "calibrated"


def test_warm_elites_go_out_and_elites_come_back(fake):
    url, _ = fake
    elites = np.arange(24, dtype=np.float32).reshape(3, 2, 4) / 24
    with client.connect(url, retry=FAST_RETRY) as c:
        plan = c.plan(_image(0), _image(1), horizon=3, planner="icem", warm_elites=elites)
        np.testing.assert_array_equal(plan.elites, elites)  # the fake server echoes them as its elites
        assert plan.elites.dtype == np.float32 and "elites" not in plan.extra
        with pytest.raises(ValueError, match=r"warm_elites must be \(E, T, A\)"):
            c.plan(_image(0), _image(1), warm_elites=elites[0])
        with pytest.raises(ValueError, match="warm_elites must be finite"):
            c.plan(_image(0), _image(1), warm_elites=np.full((1, 2, 4), np.nan, np.float32))


def test_plan_with_latents(fake):
    url, script = fake
    z = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    with client.connect(url, retry=FAST_RETRY) as c:
        plan = c.plan(z, z, horizon=2)
    assert plan.actions.shape == (2, 4)
    req = script.requests[-1]
    shape = req["start_latent"]["shape"] if isinstance(req, dict) else list(req.start_latent.shape)
    assert shape == [4, 3]


def test_rollout_decodes_frames_and_latents(fake):
    url, _ = fake
    actions = np.zeros((3, 4), np.float32)
    with client.connect(url, retry=FAST_RETRY) as c:
        r = c.rollout(_image(), actions, decode=True, return_latents=True)
        bare = c.rollout(_image(), actions)
    assert r.images.shape == (3, 8, 8, 3) and r.images.dtype == np.uint8
    assert r.images[2, 0, 0, 0] == 2
    assert r.latents.shape == (3, 4, 3) and r.novelty.shape == (3,)
    assert bare.images is None and bare.latents is None


def test_novelty_of_images_and_latents(fake):
    url, _ = fake
    with client.connect(url, retry=FAST_RETRY) as c:
        assert c.novelty([_image(0), _image(1)]).scores.shape == (2,)
        assert c.novelty(np.zeros((5, 4, 3), np.float32)).scores.shape == (5,)


def test_models_and_health(fake):
    url, _ = fake
    with client.connect(url, retry=FAST_RETRY) as c:
        (info,) = c.models()
        assert info.name == "granular" and info.random_init_encoder
        assert "RANDOM-INIT" in info.encoder_label
        assert info.latent_shape == (4, 3)
        np.testing.assert_allclose(info.action_low, [-0.3] * 4)
        assert c.model_for("granular") is not None
        with pytest.raises(ValueError, match="no model for scene 'rope'.*granular"):
            c.model_for("rope")
        h = c.health()
        assert h.live and h.ready
        assert c.wait_ready(timeout_s=5).ready


@pytest.mark.parametrize("status", [429, 503])
def test_retries_on_overload_then_succeeds(fake, status):
    url, script = fake
    script.fail, script.status = 2, status
    with client.connect(url, retry=FAST_RETRY) as c:
        plan = c.plan(_image(), _image(), horizon=2)
    assert plan.timings.attempts == 3
    assert len([p for _, p in script.calls if p == "plan"]) == 3


def test_a_proxys_500_is_retried_and_the_servers_own_is_not(_http_server, script):
    url, holder = _http_server
    holder["script"] = script
    script.fail, script.status, script.plain = 2, 500, True  # e.g. Ray Serve's proxy, its replica gone
    with client.connect(url, retry=FAST_RETRY) as c:
        assert c.plan(_image(), _image(), horizon=2).timings.attempts == 3
        script.fail, script.plain = 1, False  # the server's JSON error: a bug that would repeat
        with pytest.raises(PlannerError) as info:
            c.plan(_image(), _image(), horizon=2)
    assert info.value.status == 500 and info.value.attempts == 1 and not info.value.retryable


def test_retry_after_is_honoured(fake):
    url, script = fake
    script.fail, script.status, script.retry_after = 1, 429, "0.3"
    with client.connect(url, retry=FAST_RETRY) as c:
        plan = c.plan(_image(), _image(), horizon=2)
    (t0, _), (t1, _) = script.calls[-2:]
    assert t1 - t0 >= 0.29
    assert plan.timings.retry_wait_s >= 0.3


def test_gives_up_after_max_attempts_with_the_servers_message(fake):
    url, script = fake
    script.fail, script.status = 10, 429
    with client.connect(url, retry=RetryPolicy(max_attempts=3, base_delay_s=0.01)) as c:
        with pytest.raises(PlannerError) as info:
            c.plan(_image(), _image())
    err = info.value
    assert err.status == 429 and err.attempts == 3 and "engine queue is full" in str(err)
    assert len(script.calls) == 3


def test_client_errors_are_not_retried(fake):
    url, script = fake
    with client.connect(url, retry=FAST_RETRY) as c:
        with pytest.raises(PlannerError) as info:
            c.plan(_image(), _image(), samples=0)
    assert info.value.status in (400, 422) and "samples must be in [1, 4096]" in info.value.message
    assert len(script.calls) == 1


def test_bad_inputs_fail_before_sending(fake):
    url, script = fake
    with client.connect(url) as c:
        with pytest.raises(ValueError, match="uint8"):
            c.plan(np.zeros((8, 8), np.uint8), _image())
        with pytest.raises(ValueError, match="actions"):
            c.rollout(_image(), np.zeros((0, 4), np.float32))
    assert not script.calls


@pytest.mark.parametrize("scheme", ["http", "grpc"])
def test_connection_refused_is_server_unavailable_with_the_url(scheme):
    with socket.socket() as sock:  # a port that nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    url = f"{scheme}://127.0.0.1:{port}"
    with client.connect(url, retry=RetryPolicy(max_attempts=2, base_delay_s=0.01), timeout_s=5) as c:
        t0 = time.monotonic()
        with pytest.raises(ServerUnavailable) as info:
            c.models()
        assert time.monotonic() - t0 < 10
        assert "127.0.0.1" in str(info.value) and info.value.attempts == 2
        assert not c.health(timeout_s=1).live


def test_backoff_grows_exponentially_with_jitter_and_caps():
    import random

    policy = RetryPolicy(base_delay_s=0.1, max_delay_s=1.0, jitter=False)
    assert [policy.backoff(a) for a in (1, 2, 3, 4, 5)] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.0])
    jittered = RetryPolicy(base_delay_s=0.1, max_delay_s=1.0, rng=random.Random(0))
    samples = [jittered.backoff(3) for _ in range(200)]
    assert 0 <= min(samples) and max(samples) <= 0.4 and np.std(samples) > 0.05
    assert policy.backoff(1, retry_after_s=2.5) == 2.5
    assert RetryPolicy(max_retry_after_s=3).backoff(1, retry_after_s=100) == 3
    # With jitter, clients refused together come back spread over [Retry-After, 1.5 x Retry-After].
    waits = [jittered.backoff(1, retry_after_s=2.0) for _ in range(200)]
    assert 2.0 <= min(waits) and max(waits) <= 3.0 and np.std(waits) > 0.1


def test_parse_retry_after():
    from email.utils import formatdate

    from client.retry import parse_retry_after

    assert parse_retry_after("2") == 2.0 and parse_retry_after("0.5") == 0.5
    assert parse_retry_after(None) is None and parse_retry_after("soon") is None
    now = time.time()
    assert parse_retry_after(formatdate(now + 10, usegmt=True), now=now) == pytest.approx(10, abs=1)


def test_grpc_message_too_large_is_not_retried(_grpc_server, script):
    url, holder = _grpc_server
    holder["script"] = script
    script.fail, script.status, script.message = 5, 429, "Received message larger than max (20000000 vs. 16777216)"
    with client.connect(url, retry=FAST_RETRY) as c:
        with pytest.raises(PlannerError) as info:
            c.plan(_image(), _image())
    assert info.value.status == 413 and info.value.code == "RESOURCE_EXHAUSTED"
    assert len(script.calls) == 1


def test_http_sends_the_timeout_as_the_servers_deadline(_http_server, script):
    url, holder = _http_server
    holder["script"] = script
    with client.connect(url, timeout_s=42.0) as c:
        c.plan(_image(), _image(), horizon=2)
        c.rollout(_image(), np.zeros((1, 4), np.float32), timeout_s=7.0)
    assert script.requests[0]["deadline_s"] == 42.0 and script.requests[1]["deadline_s"] == 7.0
