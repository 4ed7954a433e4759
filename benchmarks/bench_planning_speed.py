"""Planning speed: the reduced-precision inference path against the float32 reference, in one run.

    python benchmarks/bench_planning_speed.py [--iterations 5] [--samples 64] [--topk 8] [--horizon 5]
        [--batch-problems 16] [--chunk 64] [--repeats 3] [--lever-rounds 5] [--allocator-rounds 2]
        [--skip-levers] [--skip-compile] [--json OUT.json]
    python benchmarks/bench_planning_speed.py --mpc RUN_DIR [--episodes 10] [--budget 5] [--execute 5]

The world model has DINO-WM's predictor (depth 6, 16 heads x 64, MLP 2048, history 1) on
64 patches of dim 384 (ViT-S/14 at 112 px, random weights: only speed and agreement are
measured), with ``action_emb_dim=20`` so that the token dim is 384 + 20 = 404 like DINO-WM's
(which appends a 10-dim action and a 10-dim proprio embedding), and the cpu preset's VAE.

It prints, in this order, so that every ratio compares numbers taken minutes apart:

1. a 4096^3 matmul in float32 and bfloat16 (the machine's matmul rates in this run);
2. levers: wall seconds of ONE CEM iteration of one problem (5 predictor calls of
   ``samples`` trajectories), each configuration timed once per round, round-robin, median
   of ``--lever-rounds`` (a noisy machine slows every lever alike). Each precision row adds
   one lever to the row above; then one thread instead of all, novelty fused into the
   rollout pass or not, torch.compile, malloc tuning on or off (in alternating child
   processes: it is process-wide), and chunking at ``--batch-problems`` problems;
3. final figures: a whole plan (``--iterations``) of one problem in float32 (the same-run
   baseline; DINO-WM's loop plans problems one after another, so that is also our serial
   per-problem cost), in the fast path, in the fast path with early stopping (patience 1),
   and ``--batch-problems`` problems planned together in the fast path; seconds per plan
   and per problem, achieved GFLOP/s and its share of the bf16 matmul;
4. agreement of the fast path with float32 on fixed seeds: elite-set overlap of the first
   iteration (identical samples in both precisions) over ``--agree-problems`` problems, and
   the final plan's max |action difference| relative to the final sampling std.

With ``--mpc RUN_DIR`` it instead runs MPC episodes of a trained checkpoint in its scene,
in-process (CEMPlanner + MPCController, the encoder once per image), once in float32 and once
in the fast path on the same seeds, and prints the final Chamfer distance of each.

FLOPs: ``TransitionModel.flops_per_forward`` (qkv, attention, projection and MLP matmuls)
x horizon x samples x iterations, plus ``NoveltyVAE.flops_per_score`` per predicted latent
when the novelty weight is > 0.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from typing import Callable

import numpy as np
import torch

from wmvae.config import PredictorConfig
from wmvae.planning import CEMPlanner, Plan, PlanProblem
from wmvae.presets import world_model_preset
from wmvae.runtime import retain_freed_memory
from wmvae.world_model import WorldModel, fast_bf16_available

from timing import matmul_gflops, median_s


def build_model() -> WorldModel:
    torch.manual_seed(0)
    config = world_model_preset("cpu", encoder_weights="random")
    config.history = 1
    config.predictor = PredictorConfig(depth=6, heads=16, dim_head=64, mlp_dim=2048, action_emb_dim=20)
    return WorldModel.build(config).eval()


def make_problems(model: WorldModel, count: int, args: argparse.Namespace, iterations: int) -> list[PlanProblem]:
    n, d = model.latent_shape
    g = torch.Generator().manual_seed(1234)
    return [
        PlanProblem(
            z_start=torch.randn(model.history, n, d, generator=g), z_goal=torch.randn(n, d, generator=g),
            horizon=args.horizon, samples=args.samples, topk=args.topk, iterations=iterations,
            novelty_weight=args.novelty_weight, seed=i,
        )
        for i in range(count)
    ]


def plan_flops(model: WorldModel, problems: list[PlanProblem], iterations: int, novelty: bool) -> int:
    """Matmul/conv FLOPs of planning ``problems`` for ``iterations`` CEM iterations."""
    rows = sum(p.samples * p.horizon for p in problems) * iterations  # predictor calls x trajectories
    per_row = model.transition.flops_per_forward(1, model.history)
    if novelty:
        per_row += model.vae.flops_per_score()
    return rows * per_row


LEVERS: dict[str, dict] = {
    # name: keyword arguments of configure(); each row adds one lever to the row above it
    "float32 (the trained modules)": {"precision": "float32"},
    "bf16 autocast (weights cast every call)": {"precision": "float32", "autocast": True},
    "bf16 weights cast once": {"precision": "bfloat16", "fused_linear": False, "pad_width": False},
    "+ oneDNN fused bias/GELU/residual": {"precision": "bfloat16", "fused_linear": True, "pad_width": False},
    "+ residual stream padded to 32x (fast path)": {"precision": "bfloat16", "fused_linear": True, "pad_width": True},
}
FAST = "+ residual stream padded to 32x (fast path)"
FAST_SETTINGS = LEVERS[FAST]


def configure(model: WorldModel, precision: str, fused_linear: bool | None = None, pad_width: bool | None = None,
              chunk: int | None = None, autocast: bool = False) -> bool:
    """Set one inference configuration (builds the reduced-precision copies now); returns ``autocast``."""
    model.set_inference_dtype(precision, chunk=chunk, fused_linear=fused_linear, pad_width=pad_width)
    return autocast


def run_plan(planner: CEMPlanner, problems: list[PlanProblem], autocast: bool = False) -> list[Plan]:
    if autocast:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return planner.plan(problems)
    return planner.plan(problems)


def interleaved(cases: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Wall seconds of each case in each round, timed round-robin (one call of each case per
    round, after one warm-up round) so that slow phases of a noisy machine hit every case alike."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    for r in range(rounds + 1):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            if r:  # round 0 warms every case up
                times[name].append(time.perf_counter() - t0)
    return times


def paired_ratio(base: list[float], other: list[float]) -> float:
    """Median over rounds of base / other: the speed-up of ``other``, measured side by side."""
    return statistics.median(b / o for b, o in zip(base, other))


def lever_case(model: WorldModel, settings: dict, problems: list[PlanProblem], threads: int,
               fused_novelty: bool = True, compiled: bool = False) -> Callable[[], object]:
    """The call that plans ``problems`` with a deep copy of ``model`` configured ONCE (so that
    switching cases between rounds rebuilds nothing) and its own planner."""
    own = copy.deepcopy(model)
    autocast = configure(own, **settings)
    planner = CEMPlanner(own)
    if not fused_novelty:
        planner._fused = False  # the rollout, then a separate novelty call
    if compiled:  # inductor does its own fusion: the plain (unfused) bf16 copy is compiled
        predictor = own._fast_modules()[0]
        predictor.forward = torch.compile(predictor.forward, dynamic=False)
    default_threads = torch.get_num_threads()

    def run() -> list[Plan]:
        torch.set_num_threads(threads)
        try:
            return run_plan(planner, problems, autocast)
        finally:
            torch.set_num_threads(default_threads)

    return run


def allocator_child(args: argparse.Namespace) -> None:
    """(child process) Median seconds of one fast-path CEM iteration; prints one JSON line."""
    model = build_model()
    planner = CEMPlanner(model)  # applies the malloc tuning unless WMVAE_MALLOC_TUNING=0
    configure(model, **FAST_SETTINGS)
    one = make_problems(model, 1, args, 1)
    t = median_s(lambda: planner.plan(one), args.lever_rounds)
    print(json.dumps({"s_per_iteration": t, "malloc_tuned": retain_freed_memory()}))


def allocator_lever(args: argparse.Namespace) -> dict[str, float]:
    """The fast path with and without the malloc tuning, in alternating child processes
    (mallopt is process-wide and cannot be undone, so it cannot be switched in one process)."""
    times: dict[str, list[float]] = {"malloc tuned (default)": [], "malloc untouched": []}
    cmd = [sys.executable, os.path.abspath(__file__), "--allocator-child", "--threads", str(args.threads),
           "--samples", str(args.samples), "--topk", str(args.topk), "--horizon", str(args.horizon),
           "--lever-rounds", str(args.lever_rounds)]
    for _ in range(args.allocator_rounds):
        for name, flag in (("malloc tuned (default)", "1"), ("malloc untouched", "0")):
            env = {**os.environ, "WMVAE_MALLOC_TUNING": flag}
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            times[name].append(json.loads(res.stdout.strip().splitlines()[-1])["s_per_iteration"])
    return {name: statistics.median(ts) for name, ts in times.items()}


def print_lever(name: str, t: float, flops: float, ref: float, gain: str = "") -> None:
    print(f"{name:<46} {t:>8.3f} {flops / t / 1e9:>8.0f} {ref / t:>7.2f} {gain:>22}")


def run_mpc(args: argparse.Namespace) -> dict:
    """Final Chamfer distance of ``--episodes`` MPC episodes per precision on the same seeds."""
    from sim_runner.metrics import chamfer_distance
    from sim_runner.scenes import make_scene
    from wmvae.checkpoint import load_checkpoint
    from wmvae.planning import MPCController

    model = load_checkpoint(args.mpc).eval()
    scene = make_scene(model.config.scene)
    planner = CEMPlanner(model)
    out: dict = {"checkpoint": str(args.mpc), "scene": model.config.scene, "episodes": args.episodes}
    for precision in ("float32", "bfloat16"):
        model.set_inference_dtype(precision)
        finals, initials, t_plan = [], [], 0.0
        for e in range(args.episodes):
            obs, info = scene.reset(1000 + e)
            goal = scene.sample_goal(2000 + e)
            z_goal = model.encode(goal.image[None])[0]  # one encoder call per image
            initials.append(float(chamfer_distance(info["particles"], goal.particles)))
            mpc = MPCController(planner, execute=args.execute)
            done, plan_index = 0, 0
            while done < args.budget:
                z_obs = model.encode(obs[None])  # (1, N, D): H = 1, once per observation
                problem = PlanProblem(
                    z_start=z_obs, z_goal=z_goal, horizon=args.horizon, samples=args.samples, topk=args.topk,
                    iterations=args.iterations, novelty_weight=args.novelty_weight, seed=100 * e + plan_index,
                )
                t0 = time.perf_counter()
                step = mpc.act(problem)
                t_plan += time.perf_counter() - t0
                for action in step.actions[: args.budget - done]:
                    obs, _, _, _, info = scene.step(action)
                    done += 1
                plan_index += 1
            finals.append(float(chamfer_distance(info["particles"], goal.particles)))
        out[precision] = {"final_cd": finals, "initial_cd": initials, "plan_s": t_plan}
        print(
            f"{precision:>9}: final CD mean {np.mean(finals):.5f} median {np.median(finals):.5f} "
            f"(initial mean {np.mean(initials):.5f}); planning {t_plan:.1f} s; per episode {[round(v, 5) for v in finals]}"
        )
    a, b = np.array(out["float32"]["final_cd"]), np.array(out["bfloat16"]["final_cd"])
    out["fast_minus_float32_mean"] = float((b - a).mean())
    print(f"fast - float32 final CD: mean {float((b - a).mean()):+.5f}, episodes where fast is worse by > 1e-4: {int(((b - a) > 1e-4).sum())}/{len(a)}")
    scene.close()
    return out


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--matmul-size", type=int, default=4096,
                        help="n of the reference n^3 matmuls (bf16 without AMX / AVX512-BF16 is emulated: slow at 4096)")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--topk", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--novelty-weight", type=float, default=0.0, help="w of eq. 4 in the final figures (0: DINO-WM)")
    parser.add_argument("--batch-problems", type=int, default=16)
    parser.add_argument("--chunk", type=int, default=64, help="trajectories per predictor call in the batched fast path (0: one call)")
    parser.add_argument("--agree-problems", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3, help="repeats of each whole plan of one problem (median)")
    parser.add_argument("--lever-rounds", type=int, default=5, help="interleaved timing rounds of the levers (median)")
    parser.add_argument("--allocator-rounds", type=int, default=2, help="child processes per malloc setting (0: skip)")
    parser.add_argument("--skip-levers", action="store_true")
    parser.add_argument("--skip-compile", action="store_true", help="skip the torch.compile lever (~30 s of compilation)")
    parser.add_argument("--allocator-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--json", help="write every figure to this JSON file")
    parser.add_argument("--mpc", help="a trained checkpoint directory: run the MPC Chamfer-distance check instead")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--budget", type=int, default=5, help="actions executed per MPC episode")
    parser.add_argument("--execute", type=int, default=5, help="actions of each plan executed before re-planning")
    return parser.parse_args()


def load_average() -> tuple[float, float, float]:
    return os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3


def write_json(path: str, value: dict) -> None:
    with open(path, "w") as f:
        json.dump(value, f, indent=1)


def machine_section(args: argparse.Namespace, model: WorldModel) -> dict:
    """Section 1's header lines: the machine (returned, for the JSON) and the model's sizes."""
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor()) if os.path.exists("/proc/cpuinfo") else platform.processor()
    load = load_average()
    machine = {
        "cpu": cpu, "fast_bf16": fast_bf16_available("cpu"), "capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__, "threads": args.threads, "load_start": load,
    }
    n, d = model.latent_shape
    print(
        f"# {cpu}; fast bf16 (AMX/AVX512-BF16): {fast_bf16_available('cpu')}; capability "
        f"{torch.backends.cpu.get_cpu_capability()}; torch {torch.__version__}; {args.threads} threads; "
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(
        f"# predictor depth {model.config.predictor.depth}, {model.config.predictor.heads}x{model.config.predictor.dim_head} heads, "
        f"MLP {model.config.predictor.mlp_dim}, token dim {model.transition.token_dim}, N={n}, D={d}, H={model.history}; "
        f"samples {args.samples}, top-k {args.topk}, horizon {args.horizon}, iterations {args.iterations}"
    )
    return machine


def matmul_section(args: argparse.Namespace) -> dict[str, float]:
    """Section 1: the machine's float32 and bfloat16 matmul rates in this run."""
    n_mm = args.matmul_size
    mm = {"float32": matmul_gflops(torch.float32, n=n_mm), "bfloat16": matmul_gflops(torch.bfloat16, n=n_mm)}
    print(f"matmul {n_mm}^3: float32 {mm['float32']:.0f} GFLOP/s, bfloat16 {mm['bfloat16']:.0f} GFLOP/s")
    return mm


def lever_cases(args: argparse.Namespace, model: WorldModel, one: list[PlanProblem],
                nov: list[PlanProblem]) -> tuple[dict[str, Callable[[], object]], str]:
    """Section 2's paired lever cases, and a note on torch.compile (its compilation time, or why not)."""
    cases = {name: lever_case(model, settings, one, args.threads) for name, settings in LEVERS.items()}
    cases["fast path, 1 thread"] = lever_case(model, FAST_SETTINGS, one, 1)
    cases["fast path + novelty w=0.5, fused pass"] = lever_case(model, FAST_SETTINGS, nov, args.threads)
    cases["fast path + novelty w=0.5, separate call"] = lever_case(model, FAST_SETTINGS, nov, args.threads, fused_novelty=False)
    compile_note = "skipped (--skip-compile)"
    if not args.skip_compile:
        name = "torch.compile (inductor), bf16 padded"
        try:
            fn = lever_case(model, {**FAST_SETTINGS, "fused_linear": False}, one, args.threads, compiled=True)
            t0 = time.perf_counter()
            fn()  # compiles
            compile_note = f"first call (compilation) {time.perf_counter() - t0:.1f} s"
            cases[name] = fn
        except Exception as exc:  # no C++ compiler, unsupported platform, ...
            compile_note = f"unavailable: {type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
    return cases, compile_note


def lever_gain(name: str, rounds: dict[str, list[float]]) -> tuple[float | None, str]:
    """A lever's paired speed-up and its last column: a precision row against the row above it,
    the separate novelty call against the fused pass, any other row against the fast path."""
    chain = list(LEVERS)
    if name in chain[1:]:
        above = chain[chain.index(name) - 1]
        gain = paired_ratio(rounds[above], rounds[name])
        return gain, f"{gain:.3f} vs row above"
    if name == "fast path + novelty w=0.5, separate call":
        gain = paired_ratio(rounds[name], rounds["fast path + novelty w=0.5, fused pass"])
        return gain, f"fused {gain:.3f} x"
    if name not in chain:
        gain = paired_ratio(rounds[FAST], rounds[name])
        return gain, f"{gain:.3f} vs fast path"
    return None, ""


def paired_levers(args: argparse.Namespace, model: WorldModel, one: list[PlanProblem], it_flops: int,
                  out: dict) -> tuple[dict[str, float], float]:
    """Section 2's interleaved levers: their median seconds and the float32 reference's (the
    paired speed-ups go to ``out``)."""
    print(f"\n{'lever (1 CEM iteration of 1 problem)':<46} {'s/iter':>8} {'GFLOP/s':>8} {'x fp32':>7} {'speed-up, paired':>22}")
    nov = make_problems(model, 1, argparse.Namespace(**{**vars(args), "novelty_weight": 0.5}), 1)
    cases, compile_note = lever_cases(args, model, one, nov)
    rounds = interleaved(cases, args.lever_rounds)
    levers = {name: statistics.median(ts) for name, ts in rounds.items()}
    ref = levers["float32 (the trained modules)"]
    nov_flops = plan_flops(model, nov, 1, True)
    gains: dict[str, float] = {}
    for name, t in levers.items():
        speedup, gain = lever_gain(name, rounds)
        if speedup is not None:
            gains[name] = speedup
        print_lever(name, t, nov_flops if "novelty" in name else it_flops, ref, gain)
    out["lever_paired_speedups"] = gains
    print(f"# {args.lever_rounds} interleaved rounds: median seconds; 'x fp32' = ratio of medians; last column = median "
          f"over rounds of the paired ratio; torch.compile: {compile_note}")
    return levers, ref


def chunked_levers(args: argparse.Namespace, model: WorldModel) -> dict[str, float]:
    """Chunking at P problems planned together (P x samples trajectories per call)."""
    many = make_problems(model, args.batch_problems, args, 1)
    mf = plan_flops(model, many, 1, False)
    chunk_cases = {
        f"fast path, P={args.batch_problems}, chunk {chunk or None}":
            lever_case(model, {**FAST_SETTINGS, "chunk": chunk or None}, many, args.threads)
        for chunk in sorted({0, args.samples})
    }
    chunked = {name: statistics.median(ts) for name, ts in interleaved(chunk_cases, max(1, args.lever_rounds // 2)).items()}
    for name, t in chunked.items():
        print(f"{name:<46} {t:>8.3f} {mf / t / 1e9:>8.0f}          ({t / args.batch_problems:.3f} s/iter per problem)")
    return chunked


def lever_section(args: argparse.Namespace, model: WorldModel, out: dict) -> None:
    """Section 2: the levers, one CEM iteration of one problem each."""
    one = make_problems(model, 1, args, 1)
    it_flops = plan_flops(model, one, 1, False)
    levers, ref = paired_levers(args, model, one, it_flops, out)
    if args.allocator_rounds:
        alloc = allocator_lever(args)
        levers.update(alloc)
        for name, t in alloc.items():
            print_lever(f"fast path, {name}", t, it_flops, ref)
        print(f"# malloc: {args.allocator_rounds} alternating child processes each, median of their medians")
    levers.update(chunked_levers(args, model))
    out["levers_s_per_iteration"] = levers


def time_plans(args: argparse.Namespace, model: WorldModel, planner: CEMPlanner, settings: dict,
               probs: list[PlanProblem]) -> tuple[list[Plan], list[float]]:
    """Whole plans of ``probs`` in ``settings`` after a warm-up: the last plans and the wall
    seconds of each repeat (``--repeats`` for one problem, one run for a batch)."""
    configure(model, **settings)
    planner.plan(make_problems(model, 1, args, 1))  # warm-up
    times = []
    for _ in range(args.repeats if len(probs) == 1 else 1):
        t0 = time.perf_counter()
        plans = planner.plan(probs)
        times.append(time.perf_counter() - t0)
    return plans, times


def whole_plan_section(args: argparse.Namespace, model: WorldModel, planner: CEMPlanner, mm: dict[str, float],
                       out: dict) -> dict[str, list[Plan]]:
    """Section 3: whole plans in float32, in the fast path (early stopping, P problems together);
    their figures go to ``out``, their plans are returned."""
    w = args.novelty_weight > 0
    single = make_problems(model, 1, args, args.iterations)
    batch = make_problems(model, args.batch_problems, args, args.iterations)
    f1 = plan_flops(model, single, args.iterations, w)
    results: dict[str, dict] = {}
    plans: dict[str, list[Plan]] = {}
    early = [dataclasses.replace(p, patience=1) for p in single]
    runs = [
        ("float32, 1 problem", {"precision": "float32"}, single),
        ("fast, 1 problem", FAST_SETTINGS, single),
        ("fast, 1 problem, early stop", FAST_SETTINGS, early),
        (f"fast, {args.batch_problems} problems together", {**FAST_SETTINGS, "chunk": args.chunk or None}, batch),
    ]
    print(f"\n{'whole plan':<34} {'s/plan':>8} {'s/problem':>10} {'GFLOP/s':>8} {'% bf16 mm':>9} {'x fp32':>7} {'x DINO-WM':>9}")
    for label, settings, probs in runs:
        plans[label], times = time_plans(args, model, planner, settings, probs)
        t = statistics.median(times)
        iterations_run = sum(p.iterations for p in plans[label])
        flops = plan_flops(model, probs, 1, w) * iterations_run // len(probs)
        per_problem = t / len(probs)
        results[label] = {"s_per_plan": t, "s_per_problem": per_problem, "gflops": flops / t / 1e9, "flops": flops,
                          "iterations_run": iterations_run, "repeats": len(times)}
        base = results["float32, 1 problem"]["s_per_problem"]
        dino = 21.6 * args.iterations / 5 if (args.samples, args.topk, args.horizon) == (64, 8, 5) else float("nan")
        print(
            f"{label:<34} {t:>8.2f} {per_problem:>10.2f} {flops / t / 1e9:>8.0f} {100 * flops / t / 1e9 / mm['bfloat16']:>8.0f}% "
            f"{base / per_problem:>7.2f} {dino / per_problem:>9.2f}"
            + (f"   ({iterations_run} iterations run)" if iterations_run != args.iterations * len(probs) else "")
        )
    out["plans"] = results
    out["flops_per_plan"] = f1
    print(f"# FLOPs per plan of one problem: {f1 / 1e12:.3f} TFLOP "
          f"({model.transition.flops_per_forward(1, 1) / 1e9:.3f} GFLOP per trajectory-step"
          + (f" + VAE {model.vae.flops_per_score() / 1e6:.0f} MFLOP per latent" if w else "") + ")")
    print("# x DINO-WM: its 21.6 s per plan (one problem, 5 iterations) measured on this machine earlier, not in this run")
    return plans


def agreement_section(args: argparse.Namespace, model: WorldModel, planner: CEMPlanner, plans: dict[str, list[Plan]]) -> dict:
    """Section 4: the fast path against float32 on fixed seeds (first-iteration elites, and the
    final plans of section 3)."""
    agree = make_problems(model, args.agree_problems, args, 1)
    configure(model, "float32")
    ref = planner.plan(agree)
    configure(model, **FAST_SETTINGS)
    fast = planner.plan(agree)
    overlaps = [len(set(a.elite_indices.tolist()) & set(b.elite_indices.tolist())) / len(a.elite_indices) for a, b in zip(ref, fast)]
    same_best = sum(int(a.elite_indices[0] == b.elite_indices[0]) for a, b in zip(ref, fast))
    p32, pf = plans["float32, 1 problem"][0], plans["fast, 1 problem"][0]
    dmean = float(np.abs(p32.final_mean - pf.final_mean).max())
    std = float(p32.final_std.mean())
    cost_rel = abs(p32.total_cost - pf.total_cost) / abs(p32.total_cost)
    print(
        f"\nagreement (fixed seeds): first-iteration elite overlap {np.mean(overlaps):.3f} "
        f"(min {min(overlaps):.3f}) over {len(overlaps)} problems, same best sample {same_best}/{len(overlaps)}; "
        f"after {args.iterations} iterations: max |final mean diff| {dmean:.4f} = {dmean / std:.3f} x the mean final std "
        f"{std:.4f}; best-cost relative difference {cost_rel:.2e}"
    )
    return {
        "first_iteration_elite_overlap": overlaps, "same_best_sample": same_best,
        "final_mean_max_abs_diff": dmean, "final_std_mean": std, "final_cost_rel_diff": cost_rel,
    }


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    if args.allocator_child:
        allocator_child(args)
        return
    if args.mpc:
        result = run_mpc(args)
        if args.json:
            write_json(args.json, result)
        return
    out: dict = {"args": vars(args)}
    model = build_model()
    planner = CEMPlanner(model)
    out["machine"] = machine_section(args, model)
    out["matmul_gflops"] = mm = matmul_section(args)
    if not args.skip_levers:
        lever_section(args, model, out)
    plans = whole_plan_section(args, model, planner, mm, out)
    out["agreement"] = agreement_section(args, model, planner, plans)
    load = load_average()
    out["machine"]["load_end"] = load
    print(f"# load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
