"""Encoder and predictor throughput of the world model, next to a plain matmul.

    python benchmarks/bench_world_model.py [--sizes cpu,paper] [--repeats 3] [--dtype float32,bfloat16]

Prints, for each size: encoder images/s, predictor rollout throughput (samples x steps per
second) and the achieved GFLOP/s (matmul FLOPs of the predictor, see
TransitionModel.flops_per_forward), and the GFLOP/s of a 4096^3 matmul measured in the same
run in each dtype. Medians over ``--repeats``. Weights are random: only speed is measured.
"""

from __future__ import annotations

import argparse
import contextlib
import platform

import torch

from wmvae import encoders
from wmvae.models.predictor import TransitionModel
from wmvae.presets import world_model_preset

from timing import matmul_gflops, median_s

# (preset, rollout samples, rollout steps): the CPU-sized plan batch and the paper's CEM batch.
SIZES = {"cpu": ("cpu", 64, 5), "paper": ("paper", 300, 5)}


def autocast(dtype: torch.dtype):
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast("cpu", dtype=dtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="cpu,paper", help="comma-separated: cpu, paper")
    parser.add_argument("--dtype", default="float32,bfloat16", help="comma-separated inference dtypes")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dtypes = [getattr(torch, d) for d in args.dtype.split(",")]
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} threads")
    for dtype in dtypes:
        print(f"matmul 4096^3 {str(dtype):>15}: {matmul_gflops(dtype, args.repeats):7.0f} GFLOP/s")
    for size in args.sizes.split(","):
        preset, samples, steps = SIZES[size]
        cfg = world_model_preset(preset, encoder_weights="random")
        enc = encoders.load(cfg.encoder.name, weights="random", image_size=cfg.encoder.image_size)
        n, d = enc.num_patches, enc.embed_dim
        images = torch.randint(0, 256, (16, cfg.encoder.image_size, cfg.encoder.image_size, 3), dtype=torch.uint8)
        model = TransitionModel((n, d), cfg.step_action_dim, cfg.history, cfg.predictor).eval()
        z = torch.randn(samples, cfg.history, n, d)
        actions = torch.randn(samples, steps, cfg.step_action_dim)
        flops = steps * model.flops_per_forward(samples, cfg.history)
        for dtype in dtypes:
            with torch.no_grad(), autocast(dtype):
                t_enc = median_s(lambda: enc.encode_images(images), args.repeats)
                t_roll = median_s(lambda: model.rollout(z, actions), args.repeats)
            print(
                f"{size:>5} {str(dtype):>15}: encoder {enc.name}@{cfg.encoder.image_size}px {16 / t_enc:7.1f} img/s | "
                f"rollout {samples}x{steps} of N={n} D={d} depth={cfg.predictor.depth} in {t_roll:6.2f} s = "
                f"{samples * steps / t_roll:7.1f} sample-steps/s, {flops / t_roll / 1e9:6.0f} GFLOP/s ({flops / 1e9:.0f} GFLOP)"
            )


if __name__ == "__main__":
    main()
