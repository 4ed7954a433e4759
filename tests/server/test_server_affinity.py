"""--io-cpus / --compute-cpus: the engine's worker and its torch threads on one CPU set, the rest on another."""

from __future__ import annotations

import argparse
import os

import numpy as np
import pytest

from server.affinity import parse_cpu_list
from server.codec import Observation
from server.requests import PlanInput
from server_testkit import SMALL_PLAN, make_engine

pytestmark = [
    pytest.mark.unit,
    pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux only"),
]


def test_cpu_lists_parse_and_bad_ones_name_the_option():
    assert parse_cpu_list("0", "--io-cpus") == {0}
    assert parse_cpu_list(f"0-{os.cpu_count() - 1}", "--io-cpus") == set(range(os.cpu_count()))
    for bad, words in (("x", "not a CPU list"), ("1-0", "not a CPU range"), ("", "not a CPU list"),
                       (str(os.cpu_count()), "does not exist")):
        with pytest.raises(ValueError, match=f"--compute-cpus: .*{words}"):
            parse_cpu_list(bad, "--compute-cpus")


def _thread_cpus(thread) -> set[int]:  # noqa: ANN001
    return os.sched_getaffinity(thread.native_id)


def test_the_worker_plans_on_its_cpus_and_leaves_the_callers_alone(world_model):
    own = os.sched_getaffinity(0)
    one = {min(own)}
    engine = make_engine(world_model, compute_cpus=frozenset(one))
    try:
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
        obs = Observation("start_image", image=image)
        ticket = engine.submit_plan(PlanInput(model="test", start=obs, goal=Observation("goal_image", image=image[::-1]),
                                              seed=0, **SMALL_PLAN))
        assert np.isfinite(ticket.future.result(timeout=60).plan.actions).all()
        assert _thread_cpus(engine._thread) == one
        assert os.sched_getaffinity(0) == own  # the calling thread keeps its set
    finally:
        engine.close(drain=False)


def test_serve_pins_its_threads_and_refuses_cpus_that_do_not_exist(checkpoint_dir):
    from server.cli import add_arguments, build_engine

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(checkpoint_dir), "--no-warmup", "--io-cpus", "0-99999"])
    with pytest.raises(ValueError, match="--io-cpus: CPU 99999 does not exist"):
        build_engine(args)
    own = os.sched_getaffinity(0)
    cpu = str(min(own))
    args = parser.parse_args(["--checkpoint", str(checkpoint_dir), "--no-warmup", "--io-cpus", cpu, "--compute-cpus", cpu])
    try:
        engine, _ = build_engine(args)
        try:
            assert os.sched_getaffinity(0) == {int(cpu)}  # the thread that goes on to start the servers
            assert _thread_cpus(engine._thread) == {int(cpu)}
        finally:
            engine.close(drain=False)
    finally:
        os.sched_setaffinity(0, own)
