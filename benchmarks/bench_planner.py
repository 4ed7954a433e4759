"""CEM planner throughput: P problems planned together (one batched world-model call per CEM
iteration) against one after another (DINO-WM's serial loop).

    python benchmarks/bench_planner.py [--checkpoint DIR] [--preset cpu] [--problems 1,4,16]
        [--samples 64] [--topk 8] [--horizon 5] [--iterations 3] [--novelty-weight 0.5]
        [--repeats 3] [--threads N] [--dtype float32|bfloat16] [--device cpu]

Without ``--checkpoint`` the world model is built from ``--preset`` with random weights
(only speed is measured; start and goal latents are random). For each P it prints, as
medians over ``--repeats``: plans per second, per-plan latency (batched: every plan finishes
when the batch does; serial: the time of one plan), the share of planner time spent in the
world model (rollout + novelty) against everything else (sampling, costs, refit), the
process CPU seconds per plan (less sensitive than wall time to other load on a shared
machine), the batched/serial throughput ratio, and whether each problem's actions came out
bitwise the same batched and alone. The two modes alternate within each repeat.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import time

import numpy as np
import torch

from wmvae.planning import CEMPlanner, Plan, PlanProblem


def build_model(args: argparse.Namespace):
    if args.checkpoint:
        from wmvae.checkpoint import load_checkpoint

        return load_checkpoint(args.checkpoint, device=args.device).eval(), f"checkpoint {args.checkpoint}"
    from wmvae.presets import world_model_preset
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    config = world_model_preset(args.preset, encoder_weights="random")
    return WorldModel.build(config, device=args.device).eval(), f"preset {args.preset} (random weights)"


def make_problems(model, count: int, args: argparse.Namespace) -> list[PlanProblem]:
    n, d = model.latent_shape
    g = torch.Generator().manual_seed(1234)
    return [
        PlanProblem(
            z_start=torch.randn(model.history, n, d, generator=g),
            z_goal=torch.randn(n, d, generator=g),
            horizon=args.horizon, samples=args.samples, topk=args.topk, iterations=args.iterations,
            novelty_weight=args.novelty_weight, seed=i,
        )
        for i in range(count)
    ]


def timed(fn) -> tuple[float, float, object]:
    """(wall seconds, CPU seconds of this process, result) of ``fn()``."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w0, time.process_time() - c0, out


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", help="a trained checkpoint directory (default: random weights of --preset)")
    parser.add_argument("--preset", default="cpu", help="world-model size without a checkpoint: tiny, cpu, paper")
    parser.add_argument("--problems", default="1,4,16", help="comma-separated numbers of problems planned together")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--topk", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--novelty-weight", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="autocast dtype of the model")
    parser.add_argument("--device", default="cpu")
    return parser.parse_args()


def bench_problems(planner: CEMPlanner, model, args: argparse.Namespace, count: int, autocast) -> None:
    """Print the batched and serial rows of ``count`` problems planned together."""
    problems = make_problems(model, count, args)
    runs = {
        "batched": lambda: planner.plan(problems),
        "serial": lambda: [planner.plan([p])[0] for p in problems],
    }
    wall: dict[str, list[float]] = {m: [] for m in runs}
    cpu: dict[str, list[float]] = {m: [] for m in runs}
    share: dict[str, list[float]] = {m: [] for m in runs}
    plans: dict[str, list[Plan]] = {}
    # Alternate the two modes so that a change in machine load hits both alike.
    for _ in range(args.repeats):
        for mode, run in runs.items():
            planner.stats.reset()
            with autocast:
                w, c, plans[mode] = timed(run)
            wall[mode].append(w)
            cpu[mode].append(c)
            share[mode].append(planner.stats.model_share)
    same = sum(np.array_equal(a.actions, b.actions) for a, b in zip(plans["batched"], plans["serial"]))
    rate = {m: count / statistics.median(wall[m]) for m in runs}
    for mode in runs:
        t = statistics.median(wall[mode])
        latency = t if mode == "batched" else t / count
        ratio = rate[mode] / rate["serial"]
        same_text = f"{same}/{count}" if mode == "batched" else ""
        print(
            f"{count:>3} {mode:>8} {rate[mode]:>9.3f} {latency:>10.3f} {statistics.median(cpu[mode]) / count:>11.3f} "
            f"{100 * statistics.median(share[mode]):>6.1f}% {ratio:>6.2f} {same_text:>13}"
        )


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model, source = build_model(args)
    planner = CEMPlanner(model, profile=True)
    autocast = (
        torch.autocast(device.type, dtype=torch.bfloat16) if args.dtype == "bfloat16" else contextlib.nullcontext()
    )
    n, d = model.latent_shape
    hw = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or platform.machine())
    print(
        f"# bench_planner: {source}, latent (N, D) = ({n}, {d}), A = {model.step_action_dim}, H = {model.history}; "
        f"horizon {args.horizon}, samples {args.samples}, top-k {args.topk}, iterations {args.iterations}, "
        f"w {args.novelty_weight}; {args.dtype}; torch {torch.__version__}, {hw}, {args.threads} threads; "
        f"medians of {args.repeats}"
    )
    with autocast:
        planner.plan(make_problems(model, 1, args))  # warm-up
    header = (
        f"{'P':>3} {'mode':>8} {'plans/s':>9} {'latency_s':>10} {'cpu_s/plan':>11} {'model%':>7} {'ratio':>6} "
        f"{'same_actions':>13}"
    )
    print(header)
    for count in (int(p) for p in args.problems.split(",")):
        bench_problems(planner, model, args, count, autocast)


if __name__ == "__main__":
    main()
