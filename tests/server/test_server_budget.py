"""The memory budget: per-request estimates, refusals naming the fields, admission within the budget, RSS measured."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from server.budget import GiB, MiB, MemoryEstimator, ModelShape, default_memory_budget, parse_bytes
from server.codec import Observation
from server.requests import PlanInput
from server.errors import InvalidArgument
from server.settings import EngineSettings, Limits
from server_testkit import hold, make_engine, wait_until

PROBE = Path(__file__).with_name("rss_plan_probe.py")
# The cpu preset's shape (ViT-S/14 on 112 px: 64 patches x 384 channels), bfloat16 rollouts.
CPU_PRESET = ModelShape(
    patches=64, channels=384, history=1, step_action_dim=10, token_dim=394, attention_width=256, heads=8,
    mlp_dim=768, vae_width=128, image_size=112, compute_bytes=2,
)
SMALL_LIMITS = Limits(max_image_pixels=64 * 64)


def _plan(model, samples: int, horizon: int, **kw) -> PlanInput:
    z = np.zeros(model.latent_shape, np.float32)
    return PlanInput(model=None, start=Observation("start_latent", latent=z), goal=Observation("goal_latent", latent=z),
                     horizon=horizon, samples=samples, topk=2, iterations=kw.pop("iterations", 1), **kw)


def test_the_issues_plan_runs_in_small_chunks_and_needs_far_less_than_every_samples_latents():
    """4,096 samples x 64 steps of the cpu preset: the predicted latents of every sample are
    24 GiB; the chunked planner's estimate stays within an 8 GiB budget."""
    estimator = MemoryEstimator(CPU_PRESET, chunk=256, chunk_bytes=2 * GiB)
    all_latents = 4096 * 64 * 64 * 384 * 4
    estimate = estimator.plan(4096, 64)
    rows = estimator.chunk_rows(64, 4096)
    assert 1 <= rows < 256  # long horizons get a smaller chunk than --inference-chunk
    assert estimate.shared <= 2 * GiB and estimate.total < 8 * GiB < all_latents
    # Short plans keep the full chunk, and estimates grow with samples and horizon.
    assert estimator.chunk_rows(5, 4096) == 256
    assert estimator.plan(300, 5).total < estimator.plan(300, 30).total < estimator.plan(3000, 30).total


def test_a_plan_over_the_budget_gets_invalid_argument_naming_the_fields_and_the_limit(world_model):
    engine = make_engine(world_model, memory_budget_bytes=3 * MiB, limits=SMALL_LIMITS)
    try:
        with pytest.raises(InvalidArgument) as info:
            engine.submit_plan(_plan(world_model, samples=4096, horizon=64))
        assert info.value.field == "samples"
        message = info.value.message
        assert "samples, horizon" in message and "--memory-budget" in message and "MiB" in message
        engine.submit_plan(_plan(world_model, samples=16, horizon=3)).future.result(timeout=30)  # small plans still run
    finally:
        engine.close(drain=False)


def test_plans_are_admitted_only_while_their_estimates_fit_the_budget(world_model, gate):
    # A plan budget with room for two plans of 128 samples x 4 steps, not three.
    shape = ModelShape.of(world_model)
    for plan_budget in range(64 * 1024, 64 * MiB, 1024):
        one = MemoryEstimator(shape, None, plan_budget // 4).plan(128, 4)
        if one.shared + 2 * one.own <= plan_budget < one.shared + 3 * one.own:
            break
    else:
        pytest.fail("no budget fits exactly two plans")
    budget = plan_budget + EngineSettings(limits=SMALL_LIMITS).decode_reserve_bytes()
    engine = make_engine(world_model, gate=gate, step_delay_s=0.3, memory_budget_bytes=budget, limits=SMALL_LIMITS)
    try:
        entered = hold(engine, gate)
        blocker = engine.submit_plan(_plan(world_model, 16, 2))
        assert entered.wait(30)  # the engine is inside the blocker's step: the next three queue up
        tickets = [engine.submit_plan(_plan(world_model, 128, 4, iterations=2)) for _ in range(3)]
        gate.set()
        blocker.future.result(timeout=30)
        assert wait_until(lambda: len(engine._active["test"]) == 2 and engine.queued() == 1)
        assert engine.metrics.memory_reserved._value.get() <= engine.plan_memory_budget
        for t in tickets:
            assert t.future.result(timeout=60).plan.iterations == 2
    finally:
        gate.set()
        engine.close(drain=False)


def _probe(*args: str) -> dict:
    """Run tests/server/rss_plan_probe.py in a fresh process (a clean peak-RSS count); its JSON."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PROBE.parents[2]), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, str(PROBE), *args], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


needs_peak_rss = pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc peak-RSS accounting")


def test_the_dropout_disagreement_is_estimated_with_its_extra_rollouts():
    estimator = MemoryEstimator(CPU_PRESET, chunk=256, chunk_bytes=2 * GiB)
    dropout = MemoryEstimator(dataclasses.replace(CPU_PRESET, dropout_novelty=True), chunk=256, chunk_bytes=2 * GiB)
    assert dropout.trajectory_bytes(5) > estimator.trajectory_bytes(5)
    assert dropout.chunk_rows(64, 4096) <= estimator.chunk_rows(64, 4096)


@needs_peak_rss
def test_a_dropout_scored_plan_peaks_within_its_estimate_rss_measured():
    figures = _probe("400", "1024", "16", "dropout")
    assert 0 < figures["peak_delta"] <= figures["estimate"] <= figures["plan_budget"]


@needs_peak_rss
def test_a_long_plan_peaks_within_its_estimate_and_below_every_samples_latents_rss_measured():
    figures = _probe("400", "2048", "32")
    assert 0 < figures["peak_delta"] <= figures["estimate"] <= figures["plan_budget"]
    # Holding the predictions of every sample would have taken this much on its own.
    assert figures["peak_delta"] < figures["all_latents"] / 2
    assert figures["chunk"] < 2048


@needs_peak_rss
def test_concurrent_large_image_plans_stay_within_the_decode_reserve_rss_measured():
    """Plans of two flat 4096 x 4096 PNGs (a reported overload case), 8 at once over HTTP: decoded two
    at a time in the shared pool and at reduced size, never all at full size together, and
    the memory is returned after the burst."""
    figures = _probe("images", "8", "4096")
    assert figures["codes"] == [200] * 8
    assert 0 < figures["peak_delta"] <= figures["decode_reserve"] + figures["plans"]
    assert figures["peak_delta"] < figures["full_decodes"] / 4
    # Once the engine is idle it hands the freed memory back: the burst's peak does not stay.
    assert figures["after_idle_delta"] < figures["peak_delta"] / 2


def test_sizes_parse_and_the_default_budget_comes_from_the_machine():
    assert parse_bytes("8GiB") == 8 * GiB and parse_bytes("512m") == 512 * MiB and parse_bytes("1024") == 1024
    for bad in ("", "lots", "-1G", "0"):
        with pytest.raises(ValueError):
            parse_bytes(bad)
    assert 256 * MiB <= default_memory_budget()
