"""Run one plan in a fresh process and print its peak resident memory as JSON (used by test_server_budget).

usage: python rss_plan_probe.py BUDGET_MIB SAMPLES HORIZON
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from server.codec import Observation
from server.engine import Engine, PlanInput
from server.settings import EngineSettings, Limits
from wmvae.config import tiny_config
from wmvae.world_model import WorldModel


def status_bytes(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise KeyError(key)


def main() -> None:
    budget_mib, samples, horizon = (int(v) for v in sys.argv[1:4])
    torch.manual_seed(0)
    model = WorldModel.build(tiny_config("test")).eval()
    settings = EngineSettings(memory_budget_bytes=budget_mib << 20, limits=Limits(max_image_pixels=64 * 64))
    engine = Engine({"test": model}, settings).start()
    engine.mark_ready()
    zero = np.zeros(model.latent_shape, np.float32)

    def plan(s: int, h: int) -> None:
        inp = PlanInput(model=None, start=Observation("start_latent", latent=zero), goal=Observation("goal_latent", latent=zero),
                        horizon=h, samples=s, topk=4, iterations=1)
        engine.submit_plan(inp).future.result(timeout=300)

    plan(64, 4)  # first calls allocate and pick kernels
    base = status_bytes("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets VmHWM, the peak resident set, to the current one
    estimate = engine.estimators["test"].plan(samples, horizon)
    plan(samples, horizon)
    n, d = model.latent_shape
    print(json.dumps({
        "peak_delta": status_bytes("VmHWM") - base, "estimate": estimate.total, "plan_budget": engine.plan_memory_budget,
        "chunk": engine.planners["test"].chunk, "all_latents": samples * horizon * n * d * 4,
    }))
    engine.close(drain=False)


if __name__ == "__main__":
    main()
