"""Overload: refusals before decoding, deadline-aware admission, earliest deadline first, goodput."""

from __future__ import annotations

import time
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from server.codec import Observation
from server.requests import PlanInput
from server.errors import DeadlineExceeded, QueueFull
from server.http_app import create_app
from server.settings import ServerSettings
from server_testkit import SMALL_PLAN, b64, hold, make_engine, png_bytes, wait_until

pytestmark = pytest.mark.integration


def _latent_plan(model, deadline_s=None, **kw) -> PlanInput:
    z = np.zeros(model.latent_shape, np.float32)
    settings = {**SMALL_PLAN, **kw}
    return PlanInput(model=None, start=Observation("start_latent", latent=z), goal=Observation("goal_latent", latent=z),
                     deadline_s=deadline_s, **settings)


def test_a_full_queue_refuses_before_decoding_in_milliseconds(world_model, gate):
    engine = make_engine(world_model, gate=gate, max_queue=1)
    big = b64(png_bytes(0, size=1024))
    with TestClient(create_app(engine, ServerSettings()), base_url="http://localhost") as c, ThreadPoolExecutor(2) as pool:
        entered = hold(engine, gate)
        running = pool.submit(c.post, "/v1/plan", json={"start_image": big, "goal_image": big, **SMALL_PLAN})
        assert wait_until(entered.is_set)
        queued = pool.submit(c.post, "/v1/plan", json={"start_image": big, "goal_image": big, **SMALL_PLAN})
        assert wait_until(lambda: engine.queued() == 1)
        # Not even valid base64: a refusal that decoded first would answer 422.
        junk = {"start_image": "not base64!", "goal_image": "also not", **SMALL_PLAN}
        started = time.perf_counter()
        refused = c.post("/v1/plan", json=junk)
        assert refused.status_code == 429 and refused.json()["error"]["code"] == "RESOURCE_EXHAUSTED"
        assert time.perf_counter() - started < 1.0  # milliseconds on an idle machine; bounded for a busy CI
        gate.set()
        assert running.result(30).status_code == 200 and queued.result(30).status_code == 200
    engine.close(drain=False)


def test_a_plan_that_cannot_meet_its_deadline_is_refused_at_once(world_model, gate):
    engine = make_engine(world_model, gate=gate)
    try:
        engine.step_rate.observe("test", 1000, 1.0)  # about 1,000 units per second, as if measured
        # Alone it would take 3 iterations x (16 x 3) units / 1000 per s = 0.15 s: over 0.05 s.
        with pytest.raises(DeadlineExceeded, match="even alone"):
            engine.submit_plan(_latent_plan(world_model, deadline_s=0.05))
        entered = hold(engine, gate)
        ahead = [engine.submit_plan(_latent_plan(world_model, samples=256, iterations=10)) for _ in range(2)]
        assert entered.wait(30)
        # 2 x 256 x 3 x 10 units of work ahead, about 15 s: a 1 s deadline cannot be met.
        with pytest.raises(QueueFull, match="deadline") as info:
            engine.submit_plan(_latent_plan(world_model, deadline_s=1.0))
        assert info.value.retry_after_s > 1.0
        text = engine.metrics.render().decode()
        assert 'reason="late"' in text and 'reason="deadline"' in text
        gate.set()
        for t in ahead:
            t.future.result(timeout=60)
    finally:
        gate.set()
        engine.close(drain=False)


def test_the_refusal_before_decoding_counts_a_plan_as_admission_does(world_model):
    engine = make_engine(world_model)
    try:
        engine.step_rate.observe("test", 3000, 3.0)  # about 1,000 units per second, up to 3,000-unit steps
        small = {**SMALL_PLAN, "deadline_s": 2.0}
        engine.precheck_plan(None, small, time.perf_counter())  # 3 x 16 x 3 units: 0.15 s
        # gd with 4 restarts but 3,000 seeding candidates: samples x horizon alone would say
        # 0.04 s; its seeding and backward passes make it ~9 s, past the deadline.
        seeded = {**small, "planner": "gd", "samples": 4, "topk": 1, "planner_options": {"seed_samples": 3000}}
        with pytest.raises(DeadlineExceeded, match="even alone"):
            engine.precheck_plan(None, seeded, time.perf_counter())
        with pytest.raises(DeadlineExceeded, match="even alone"):
            engine.submit_plan(_latent_plan(world_model, **seeded))
        # Options the planner refuses are left to submit_plan, which names them.
        engine.precheck_plan(None, {**seeded, "planner_options": {"seed_samples": 2.5}}, time.perf_counter())
        engine.precheck_plan(None, {**seeded, "planner": "no such planner"}, time.perf_counter())
    finally:
        engine.close(drain=False)


def test_no_estimate_refuses_a_plan_much_larger_than_any_step_measured(world_model):
    engine = make_engine(world_model)
    try:
        engine.step_rate.observe("test", 16, 1.0)  # only a tiny, slow step so far (a warm-up)
        assert engine.step_rate.step_seconds("test", 48) is None
        # 256 samples x 3 steps: far beyond what was measured, so it runs (and is measured).
        out = engine.submit_plan(_latent_plan(world_model, deadline_s=30.0, samples=256)).future.result(timeout=60)
        assert out.plan.iterations == SMALL_PLAN["iterations"]
        assert engine.step_rate.step_seconds("test", 256 * 3) is not None
    finally:
        engine.close(drain=False)


def test_queued_plans_are_admitted_earliest_deadline_first(world_model, gate):
    engine = make_engine(world_model, gate=gate, batching=False)
    try:
        entered = hold(engine, gate)
        blocker = engine.submit_plan(_latent_plan(world_model))
        assert entered.wait(30)
        order: list[str] = []
        tickets = {}
        for name, deadline in (("none", None), ("late", 600.0), ("soon", 300.0)):
            tickets[name] = engine.submit_plan(_latent_plan(world_model, deadline_s=deadline))
            tickets[name].future.add_done_callback(lambda _f, n=name: order.append(n))
        gate.set()
        blocker.future.result(timeout=30)
        for t in tickets.values():
            t.future.result(timeout=30)
        assert order == ["soon", "late", "none"]
    finally:
        gate.set()
        engine.close(drain=False)


def test_under_overload_plans_with_deadlines_complete_and_the_rest_is_refused_fast(world_model):
    """More clients than the engine can serve by their deadlines: admitted plans finish in
    time (no shared batch where everyone misses), refusals are quick."""
    engine = make_engine(world_model, step_delay_s=0.02, max_queue=64)
    try:
        engine.submit_plan(_latent_plan(world_model)).future.result(timeout=30)  # one measured step at least
        deadline_s = 0.5
        outcomes: list[tuple[str, float]] = []

        def client(i: int) -> None:
            end = time.perf_counter() + 3.0
            while time.perf_counter() < end:
                started = time.perf_counter()
                try:
                    engine.submit_plan(_latent_plan(world_model, deadline_s=deadline_s, seed=i)).future.result(timeout=10)
                    outcomes.append(("ok", time.perf_counter() - started))
                except QueueFull:
                    outcomes.append(("refused", time.perf_counter() - started))
                    time.sleep(0.05)
                except DeadlineExceeded:
                    outcomes.append(("late", time.perf_counter() - started))

        with ThreadPoolExecutor(16) as pool:
            list(pool.map(client, range(16)))
        ok = [t for kind, t in outcomes if kind == "ok"]
        refused = sorted(t for kind, t in outcomes if kind == "refused")
        late = [kind for kind, _ in outcomes if kind == "late"]
        assert len(ok) >= 10, outcomes[:20]
        assert len(late) <= max(2, len(ok) // 5)  # deadline misses are the exception, not the rule
        assert refused and refused[int(0.9 * (len(refused) - 1))] < 0.1
    finally:
        engine.close(drain=False)

