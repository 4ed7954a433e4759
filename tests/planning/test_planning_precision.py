"""The planner on the reduced-precision path: same elites as float32 on fixed seeds, and the
encoder is never called while planning (latents in, actions out)."""

import pytest
import torch

from wmvae.planning import CEMPlanner, PlanProblem

pytestmark = pytest.mark.unit


def _problems(model, count: int, iterations: int) -> list[PlanProblem]:
    n, d = model.latent_shape
    g = torch.Generator().manual_seed(7)
    return [
        PlanProblem(
            z_start=torch.randn(model.history, n, d, generator=g), z_goal=torch.randn(n, d, generator=g),
            horizon=3, samples=32, topk=4, iterations=iterations, novelty_weight=0.1, seed=i,
        )
        for i in range(count)
    ]


def test_bfloat16_plans_agree_with_float32(tiny_model):
    planner = CEMPlanner(tiny_model)
    problems = _problems(tiny_model, 4, 1)
    tiny_model.set_inference_dtype("float32")
    ref = planner.plan(problems)
    tiny_model.set_inference_dtype("bfloat16")
    fast = planner.plan(problems)
    # First iteration: identical samples, so the elite sets can be compared directly. bf16
    # may swap samples whose costs lie within its rounding, i.e. at the elite boundary only.
    overlap = [len(set(a.elite_indices.tolist()) & set(b.elite_indices.tolist())) / 4 for a, b in zip(ref, fast)]
    assert sum(overlap) / len(overlap) >= 0.75
    for a, b in zip(ref, fast):
        assert abs(a.total_cost - b.total_cost) <= 0.05 * abs(a.total_cost)


def test_planning_never_calls_the_encoder(tiny_model, monkeypatch):
    calls = {"n": 0}
    original = tiny_model.encoder.forward

    def counting(*args, **kwargs):
        calls["n"] += 1
        return original(*args, **kwargs)

    monkeypatch.setattr(tiny_model.encoder, "forward", counting)
    for name in ("patch_tokens", "encode_images"):
        if hasattr(tiny_model.encoder, name):
            fn = getattr(tiny_model.encoder, name)

            def wrap(*args, _fn=fn, **kwargs):
                calls["n"] += 1
                return _fn(*args, **kwargs)

            monkeypatch.setattr(tiny_model.encoder, name, wrap)
    CEMPlanner(tiny_model).plan(_problems(tiny_model, 2, 2))
    assert calls["n"] == 0
    tiny_model.encode(torch.zeros(1, 56, 56, 3, dtype=torch.uint8).numpy())
    assert calls["n"] >= 1
