"""Run plans in a fresh process and print its peak resident memory as JSON (used by test_server_budget).

usage: python rss_plan_probe.py BUDGET_MIB SAMPLES HORIZON [vae|dropout]
                                                               one latent plan through the engine (w = 0 with
                                                               no source; w = 1 with the source named)
       python rss_plan_probe.py images CONCURRENT SIDE          concurrent HTTP plans of two flat SIDE^2 PNGs
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch

from server.codec import Observation
from server.engine import Engine
from server.requests import PlanInput
from server.settings import EngineSettings, Limits
from wmvae.config import tiny_config
from wmvae.planning import CEMPlanner
from wmvae.world_model import WorldModel


def status_bytes(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise KeyError(key)


def reset_peak() -> int:
    """Reset VmHWM to the current resident set; returns that."""
    base = status_bytes("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return base


def images(concurrent: int, side: int) -> None:
    import base64
    import io
    from concurrent.futures import ThreadPoolExecutor

    import httpx
    from PIL import Image

    from server.runtime import PlannerServer
    from server.settings import ServerSettings

    torch.manual_seed(0)
    model = WorldModel.build(tiny_config("test")).eval()
    engine = Engine({"test": model}, EngineSettings()).start()
    engine.mark_ready()
    server = PlannerServer(engine, ServerSettings(http_port=0, grpc_port=0)).start_background()
    buffer = io.BytesIO()
    Image.new("RGB", (side, side), (90, 120, 150)).save(buffer, format="PNG")
    image = base64.b64encode(buffer.getvalue()).decode()
    body = {"start_image": image, "goal_image": image, "horizon": 2, "samples": 8, "topk": 2, "iterations": 1}
    url = f"http://127.0.0.1:{server.http_port}/v1/plan"
    httpx.post(url, json=body, timeout=120).raise_for_status()  # first decode and plan allocate
    base = reset_peak()
    with ThreadPoolExecutor(concurrent) as pool:
        codes = list(pool.map(lambda _: httpx.post(url, json=body, timeout=300).status_code, range(concurrent)))
    estimate = engine.estimators["test"].plan(8, 2)
    peak = status_bytes("VmHWM")
    time.sleep(2.5)  # the engine returns freed memory after a second idle
    print(json.dumps({
        "peak_delta": peak - base, "after_idle_delta": status_bytes("VmRSS") - base, "codes": codes, "decode_reserve": engine.settings.decode_reserve_bytes(),
        "plans": concurrent * estimate.own + estimate.shared, "full_decodes": concurrent * 2 * side * side * 3,
    }))
    server.stop_background()
    engine.close(drain=False)


def main() -> None:
    if sys.argv[1] == "images":
        images(int(sys.argv[2]), int(sys.argv[3]))
        return
    budget_mib, samples, horizon = (int(v) for v in sys.argv[1:4])
    source = sys.argv[4] if len(sys.argv) > 4 else None
    torch.manual_seed(0)
    model = WorldModel.build(tiny_config("test")).eval()
    if source is not None:
        model.set_novelty_source(source, 4)
    settings = EngineSettings(memory_budget_bytes=budget_mib << 20, limits=Limits(max_image_pixels=64 * 64))
    engine = Engine({"test": model}, settings).start()
    engine.mark_ready()
    zero = np.zeros(model.latent_shape, np.float32)

    def plan(s: int, h: int) -> None:
        inp = PlanInput(model=None, start=Observation("start_latent", latent=zero), goal=Observation("goal_latent", latent=zero),
                        horizon=h, samples=s, topk=4, iterations=1, novelty_weight=0.0 if source is None else 1.0)
        engine.submit_plan(inp).future.result(timeout=300)

    plan(64, 4)  # first calls allocate and pick kernels
    base = reset_peak()
    estimate = engine.estimators["test"].plan(samples, horizon)
    plan(samples, horizon)
    n, d = model.latent_shape
    print(json.dumps({
        "peak_delta": status_bytes("VmHWM") - base, "estimate": estimate.total, "plan_budget": engine.plan_memory_budget,
        "chunk": engine.planners["test"][CEMPlanner].chunk, "all_latents": samples * horizon * n * d * 4,
    }))
    engine.close(drain=False)


if __name__ == "__main__":
    main()
