"""benchmarks/bench_planners.py end to end on an untrained tiny model: CEM, a seeded gradient plan
and iCEM on 20 problems, their rows, FLOPs, plot and the resumable results file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import make_tiny_checkpoint

pytestmark = [pytest.mark.benchmark, pytest.mark.e2e]
ROOT = Path(__file__).resolve().parents[2]


def _random_heldout(path: Path, episodes: int, frames: int, size: int = 56) -> Path:
    """Noise frames and random pushes in the Granular workspace: enough to pose problems."""
    from sim_runner.scenes import SCENES
    from wmvae.data import DatasetSpec, DatasetWriter

    ws = SCENES["granular"].workspace
    spec = DatasetSpec(scene="granular", episodes=episodes, frames=frames, image_size=(size, size), num_particles=1,
                       action_low=ws.low.tolist(), action_high=ws.high.tolist(), seeds=list(range(episodes)), params={})
    rng = np.random.default_rng(0)
    with DatasetWriter(path, spec, compression="lzf") as writer:
        for e in range(episodes):
            images = rng.integers(0, 255, (frames, size, size, 3), dtype=np.uint8)
            actions = rng.uniform(ws.low, ws.high, (frames - 1, len(ws.low))).astype(np.float32)
            writer.write_episode(e, images, actions, np.zeros((frames, 1, 3), np.float32))
        writer.finalize()
    return path


def test_bench_planners_smoke(tmp_path: Path):
    checkpoint = make_tiny_checkpoint(tmp_path / "tiny")
    data = _random_heldout(tmp_path / "heldout.h5", episodes=10, frames=4)
    out_json, out_png = tmp_path / "planners.json", tmp_path / "planners.png"
    configs = "cem 32x4,gd 64 seeds -> 4 x 20 cosine,icem 32x4"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_planners.py"), str(checkpoint), "--data", str(data),
           "--episodes", "10", "--steps", "2", "--starts", "0,1", "--configs", configs, "--precision", "float32", "--threads", "1",
           "--json", str(out_json), "--plot", str(out_png)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out_json.read_text())
    results = report["results"]
    assert report["problems"] == 20 and sorted(results) == sorted(configs.split(","))
    assert report["predictor_flops_per_row"] > 0
    assert results["cem 32x4"]["rows_per_plan"] == 32 * 4
    assert results["gd 64 seeds -> 4 x 20 cosine"]["rows_per_plan"] == 64 + 3 * 4 * 20  # seeds forward, steps x 3
    assert all(len(r["costs"]) == 20 and all(np.isfinite(r["costs"])) for r in results.values())
    assert "predictor GFLOP per plan" in report["table"][2] and out_png.stat().st_size > 10_000
    # Rerun: every configuration is read back, none is planned again.
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert again.returncode == 0 and "rows per plan," not in again.stdout
    assert json.loads(out_json.read_text())["results"] == results


def _bench_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_planners", ROOT / "benchmarks" / "bench_planners.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_flops_per_row_do_not_depend_on_the_inference_precision(tmp_path: Path):
    """The bf16 copy runs through fused kernels the FLOP counter cannot see; the count must not read 0."""
    import torch

    from wmvae.checkpoint import load_checkpoint

    bench = _bench_module()
    model = load_checkpoint(make_tiny_checkpoint(tmp_path / "tiny"), parts=("transition", "vae"))
    n, d = model.transition.num_patches, model.transition.latent_dim
    problem = (torch.randn(1, n, d), torch.randn(n, d), torch.zeros(2, model.config.action_dim))
    model.set_inference_dtype("float32")
    reference = bench.predictor_flops_per_row(model, problem)
    model.set_inference_dtype("bfloat16")
    assert reference > 0 and bench.predictor_flops_per_row(model, problem) == reference


def test_smaller_batches_give_the_same_costs_and_rows(tmp_path: Path):
    """``--batch`` bounds the memory of a configuration; its plans, costs and rows stay the same."""
    import torch

    from wmvae.checkpoint import load_checkpoint

    bench = _bench_module()
    model = load_checkpoint(make_tiny_checkpoint(tmp_path / "tiny"), parts=("transition", "vae"))
    model.set_inference_dtype("float32")
    n, d = model.transition.num_patches, model.transition.latent_dim
    gen = torch.Generator().manual_seed(0)
    problems = [(torch.randn(1, n, d, generator=gen), torch.randn(n, d, generator=gen), None) for _ in range(5)]  # H = 1
    configs = {c[0]: c for c in bench.CONFIGS}
    for label in ("cem 32x4", "lm cem 44x5 -> 1 x 6"):
        whole = bench.run_config(model, problems, 2, 0.0, configs[label])
        in_twos = bench.run_config(model, problems, 2, 0.0, configs[label], batch_size=2)
        assert in_twos["costs"] == whole["costs"] and in_twos["rows_per_plan"] == whole["rows_per_plan"], label
