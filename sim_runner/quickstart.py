"""``wmvae quickstart``: the smallest end-to-end path through the world model, untrained.

Renders a Granular scene, encodes the frame, rolls out random actions through the
predictor and prints the VAE novelty of each predicted latent. Nothing is trained, so the
numbers only show that the pieces fit; ``wmvae demo`` runs the real pipeline.
"""

from __future__ import annotations

import argparse
import time

import torch

from sim_runner.scenes import make_scene
from wmvae.presets import PRESETS, world_model_preset
from wmvae.world_model import WorldModel


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=PRESETS, default="cpu", help="world-model size")
    parser.add_argument("--encoder-weights", default="random", help="'random' (offline, not pretrained), 'official', or a file")
    parser.add_argument("--steps", type=int, default=5, help="random actions to roll out")
    parser.add_argument("--samples", type=int, default=8, help="action sequences rolled out in one batch")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene and the actions")


def run(args: argparse.Namespace) -> int:
    if args.steps < 1 or args.samples < 1:
        raise ValueError(f"--steps and --samples must be >= 1, got {args.steps} and {args.samples}")
    torch.manual_seed(args.seed)
    config = world_model_preset(args.preset, scene="granular", encoder_weights=args.encoder_weights)
    model = WorldModel.build(config).eval()
    with make_scene("granular") as scene:
        image, _ = scene.reset(seed=args.seed)
    t0 = time.perf_counter()
    z = model.encode(image[None])  # (1, N, D)
    t_encode = time.perf_counter() - t0
    n, d = model.latent_shape
    history = z[:, None].expand(args.samples, model.history, n, d)
    actions = torch.randn(args.samples, args.steps, model.step_action_dim)
    with torch.no_grad():
        t0 = time.perf_counter()
        predicted = model.rollout(history, actions)  # (S, T, N, D)
        novelty = model.novelty(predicted)  # (S, T)
        t_rollout = time.perf_counter() - t0
    print(f"encoder {config.encoder.name} ({config.encoder_weights_source}), image {image.shape} -> latent {(n, d)} in {t_encode * 1e3:.0f} ms")
    print(f"rolled out {args.samples} x {args.steps} random actions in {t_rollout * 1e3:.0f} ms (untrained predictor and VAE)")
    for step, score in enumerate(novelty.mean(0).tolist(), start=1):
        print(f"  step {step}: novelty {score:.4f}")
    return 0
