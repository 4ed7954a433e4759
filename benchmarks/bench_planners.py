"""Plan quality against compute: CEM, iCEM, MPPI, gradient descent and Levenberg-Marquardt on reachable goals, in the model.

    python benchmarks/bench_planners.py RUN_DIR --data HELDOUT.h5 [--steps 3] [--starts 0,5,10]
        [--episodes 24] [--weight 0] [--novelty-scale raw] [--batch 0] [--json OUT.json] [--plot OUT.png]

Problems: for each held-out episode e and start frame s (``--starts``), the start latent is
frame s and the goal frame s + K (``--steps``), which the recorded actions reach; horizon K.
Every planner configuration plans every problem (all problems batched in one planner, or
``--batch`` at a time, seed 1000 + problem index) and is scored by the eq. 4 cost of its plan
in the model. Compute is counted in predictor rows: trajectories rolled out, summed over
iterations (the predictor's FLOPs are rows x horizon x the per-step cost, the same for every configuration here; a
gradient step's backward pass costs about twice its forward pass, so a ``gd`` row counts 3,
and its ``seed_samples`` candidates, scored forward only, 1 each; an ``lm`` iteration rolls out
T * A perturbed sequences and its damping trials per restart, forward only, 1 each).

The reference is DINO-WM's CEM (300 samples, top-30, 30 iterations). A configuration "reaches"
it when its median cost is at most the reference's median cost. Printed and written: per
configuration, the median cost with a 95 % bootstrap interval over problems, the median of
each problem's cost ratio to the reference, the rows per plan and their share of the
reference's, the predictor FLOPs per plan (rows x one row's rollout, counted by torch's FLOP
counter) and the recorded actions' cost for scale; ``--plot`` draws cost against FLOPs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wmvae.checkpoint import load_checkpoint
from wmvae.data import open_dataset
from wmvae.planning import NOVELTY_SCALES, PLANNERS, PlanProblem
from wmvae.planning.cem import BACKWARD_COST

# (label, planner, samples, topk, iterations, options)
CONFIGS = [
    ("cem 300x30 (DINO-WM)", "cem", 300, 30, 30, None),
    ("cem 100x10", "cem", 100, 10, 10, None),
    ("cem 64x5", "cem", 64, 8, 5, None),
    ("cem 32x4", "cem", 32, 4, 4, None),
    ("icem 300x10", "icem", 300, 30, 10, None),
    ("icem 100x10", "icem", 100, 10, 10, None),
    ("icem 100x5", "icem", 100, 10, 5, None),
    ("icem 64x5", "icem", 64, 8, 5, None),
    ("icem 32x4", "icem", 32, 4, 4, None),
    ("icem 64x5 white", "icem", 64, 8, 5, {"noise_beta": 0.0}),
    ("mppi 100x10", "mppi", 100, 100, 10, None),
    ("mppi 64x5 adaptive", "mppi", 64, 16, 5, {"adapt_std": 1}),
    ("gd 16 restarts x 18", "gd", 16, 1, 18, None),
    ("gd 8 restarts x 36", "gd", 8, 1, 36, None),
    ("gd 8 restarts x 20", "gd", 8, 1, 20, None),
    ("gd 4 restarts x 10", "gd", 4, 1, 10, None),
    ("gd 8 restarts x 36 cosine", "gd", 8, 1, 36, {"lr_final": 0.1}),
    ("gd 8 restarts x 36 lr 0.2 cosine", "gd", 8, 1, 36, {"lr": 0.2, "lr_final": 0.05}),
    ("gd 128 seeds -> 8 x 30 cosine", "gd", 8, 1, 30, {"seed_samples": 128, "lr_final": 0.1}),
    ("gd 256 seeds -> 4 x 50 cosine", "gd", 4, 1, 50, {"seed_samples": 256, "lr_final": 0.1}),
    ("gd 64 seeds -> 4 x 20 cosine", "gd", 4, 1, 20, {"seed_samples": 64, "lr_final": 0.1}),
    ("gd 512 seeds -> 4 x 30 cosine", "gd", 4, 1, 30, {"seed_samples": 512, "lr_final": 0.1}),
    ("gd 256 seeds -> 8 x 25 cosine", "gd", 8, 1, 25, {"seed_samples": 256, "lr_final": 0.1}),
    ("lm 256 seeds -> 4 x 8", "lm", 4, 1, 8, {"seed_samples": 256}),
    ("lm 128 seeds -> 8 x 5", "lm", 8, 1, 5, {"seed_samples": 128}),
    ("lm 512 seeds -> 2 x 8", "lm", 2, 1, 8, {"seed_samples": 512}),
    ("lm 64 seeds -> 2 x 6", "lm", 2, 1, 6, {"seed_samples": 64}),
    ("lm cem 64x5 -> 1 x 6", "lm", 1, 1, 6, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8}),
    ("lm cem 44x5 -> 1 x 6", "lm", 1, 1, 6, {"seed_samples": 44, "seed_iterations": 5, "seed_topk": 8}),
    ("lm cem 64x5 -> 2 x 12", "lm", 2, 1, 12, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8}),
    ("lm cem 128x5 -> 1 x 12", "lm", 1, 1, 12, {"seed_samples": 128, "seed_iterations": 5, "seed_topk": 16}),
    ("lm cem 100x5 -> 2 x 8", "lm", 2, 1, 8, {"seed_samples": 100, "seed_iterations": 5, "seed_topk": 10}),
    ("lm cem 64x5 -> 4 x 6", "lm", 4, 1, 6, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8}),
    ("lm cem 64x5 -> 3 x 12", "lm", 3, 1, 12, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8}),
    ("lm cem 64x5 -> 2 x 18", "lm", 2, 1, 18, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8}),
    ("lm cem 64x5 -> 1 x 36", "lm", 1, 1, 36, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8}),
    # The finite-difference step: bfloat16 rounding of the predicted latents swamps steps below ~0.05.
    ("lm cem 64x5 -> 2 x 12 fd 0.05", "lm", 2, 1, 12, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8, "fd_step": 0.05}),
    ("lm cem 64x5 -> 2 x 12 fd 0.1", "lm", 2, 1, 12, {"seed_samples": 64, "seed_iterations": 5, "seed_topk": 8, "fd_step": 0.1}),
]
# Labels hold no comma: --configs is a comma-separated list of them.


def bootstrap_median_ci(values: np.ndarray, rng: np.random.Generator, draws: int = 2000) -> tuple[float, float]:
    idx = rng.integers(0, len(values), size=(draws, len(values)))
    medians = np.median(values[idx], axis=1)
    return float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))


def rows_per_plan(planner, plans) -> float:
    """Predictor rows per plan; a row back-propagated through costs 2 more (a gradient step: 3 per sequence)."""
    return (planner.stats.rows + BACKWARD_COST * planner.stats.backward_rows) / len(plans)


def predictor_flops_per_row(model, problem) -> float:
    """FLOPs of one trajectory's rollout through the predictor (torch's FLOP counter, matmuls and
    convolutions): rows x this is a plan's predictor compute.

    Counted on the float32 modules: the reduced-precision copy runs the same multiply-adds, but
    through oneDNN's fused linear kernels, which the counter does not see (it would read 0)."""
    from torch.utils.flop_counter import FlopCounterMode

    z0, _, actions = problem
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model.transition.rollout(z0[None], actions[None])
    return float(counter.get_total_flops())


def load_problems(model, path: str, steps: int, starts: list[int], episodes: int):
    """(z_start (H, N, D), z_goal (N, D), recorded normalised actions (K, A)) per problem."""
    problems = []
    with open_dataset(path) as ds:
        for e in range(min(episodes, ds.num_episodes)):
            for s in starts:
                if s + steps > ds.num_frames - 1:
                    continue
                z0, zg = model.encode(np.stack([ds.frame(e, s), ds.frame(e, s + steps)]))
                recorded = torch.as_tensor(np.asarray(ds.actions[e, s : s + steps]), dtype=torch.float32)
                problems.append((z0[None].float(), zg.float(), model.normalize_actions(recorded)))
    return problems


def recorded_costs(model, problems, steps: int, weight: float, novelty_scale: str) -> list[float]:
    """The eq. 4 cost of each problem's recorded actions (w read as the planners read it), for scale."""
    out = []
    with torch.no_grad():
        for z0, zg, actions in problems:
            z = model.rollout(z0[None], actions[None])
            cost = float((z[0, -1].float() - zg).pow(2).mean())
            if weight > 0:
                divisor = PlanProblem(z0, zg, horizon=steps, novelty_scale=novelty_scale).novelty_divisor(model)
                cost += weight / divisor * float(model.novelty(z)[0].sum())
            out.append(cost)
    return out


def run_config(model, problems, steps: int, weight: float, config, novelty_scale: str = "raw", batch_size: int = 0) -> dict:
    """Plan every problem with one configuration in one planner, ``batch_size`` problems a call
    (0: all in one). A problem's plan does not depend on what it is batched with, so the size
    bounds the memory and leaves the costs and rows as they are."""
    label, name, samples, topk, iterations, options = config
    planner = PLANNERS[name].planner_class(model)
    batch = [
        PlanProblem(z0, zg, horizon=steps, samples=samples, topk=topk, iterations=iterations,
                    novelty_weight=weight, seed=1000 + i, planner=name, options=options, novelty_scale=novelty_scale)
        for i, (z0, zg, _) in enumerate(problems)
    ]
    size = batch_size or len(batch)
    t0 = time.perf_counter()
    plans = [plan for first in range(0, len(batch), size) for plan in planner.plan(batch[first : first + size])]
    return {
        "planner": name, "samples": samples, "topk": topk, "iterations": iterations, "options": options or {},
        "costs": [plan.total_cost for plan in plans], "rows_per_plan": rows_per_plan(planner, plans),
        "seconds": time.perf_counter() - t0,
    }


def table(results: dict, recorded: list[float], header: str, flops_per_row: float) -> list[str]:
    """Markdown rows: median cost with its bootstrap CI, the ratio to the reference and the rows."""
    ref_label = CONFIGS[0][0]
    rng = np.random.default_rng(0)
    ref = np.asarray(results[ref_label]["costs"]) if ref_label in results else None
    lines = [
        f"{header}; recorded actions: median cost {np.median(recorded):.5f}",
        "",
        "| planner | median cost [95% CI] | median cost / reference's | rows per plan | predictor GFLOP per plan | share of reference rows | reaches reference |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, r in results.items():
        costs = np.asarray(r["costs"])
        lo, hi = bootstrap_median_ci(costs, rng)
        ratio = share = reaches = "-"
        if ref is not None:
            ratio = f"{np.median(costs / ref):.3f}"
            share = f"{r['rows_per_plan'] / results[ref_label]['rows_per_plan']:.3f}"
            reaches = "yes" if np.median(costs) <= np.median(ref) else "no"
        gflop = r["rows_per_plan"] * flops_per_row / 1e9
        lines.append(f"| {label} | {np.median(costs):.5f} [{lo:.5f}, {hi:.5f}] | {ratio} | {r['rows_per_plan']:.0f} | {gflop:.1f} | {share} | {reaches} |")
    return lines


def plot(results: dict, flops_per_row: float, header: str, out: str) -> None:
    """Median cost (95 % bootstrap interval) against predictor GFLOP per plan, one colour per planner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = {"cem": "tab:blue", "icem": "tab:orange", "mppi": "tab:green", "gd": "tab:red", "lm": "tab:purple"}
    seen = set()
    for label, r in results.items():
        costs = np.asarray(r["costs"])
        lo, hi = bootstrap_median_ci(costs, rng)
        x, y = r["rows_per_plan"] * flops_per_row / 1e9, float(np.median(costs))
        seeded = bool((r.get("options") or {}).get("seed_samples"))
        ax.errorbar(x, y, yerr=[[y - lo], [hi - y]], fmt="s" if seeded else "o", color=colours.get(r["planner"], "k"),
                    capsize=2, label=None if r["planner"] in seen else r["planner"])
        seen.add(r["planner"])
        ax.annotate(label, (x, y), fontsize=5, xytext=(3, 2), textcoords="offset points")
    ref = results.get(CONFIGS[0][0])
    if ref is not None:
        ref_x = ref["rows_per_plan"] * flops_per_row / 1e9
        ax.axhline(float(np.median(ref["costs"])), color="grey", lw=0.8, ls="--", label="reference's median cost")
        ax.axvline(ref_x / 10, color="grey", lw=0.8, ls=":", label="a tenth of the reference's FLOPs")
    ax.set_xscale("log")
    ax.set_xlabel("predictor GFLOP per plan")
    ax.set_ylabel("median eq. 4 cost of the plan in the model")
    ax.set_title(header, fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=150)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--data", required=True, help="held-out data set (another seed than the training data)")
    p.add_argument("--steps", type=int, default=3, help="K: goal = K frames after the start; the plan's horizon")
    p.add_argument("--starts", default="0,5,10", help="comma-separated start frames within each episode")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--weight", type=float, default=0.0, help="w of eq. 4 (the same for every configuration)")
    p.add_argument("--novelty-scale", default="raw", choices=NOVELTY_SCALES, help="how --weight is read (wmvae.planning.NOVELTY_SCALES)")
    p.add_argument("--configs", default="", help="comma-separated labels of CONFIGS to run (default: all)")
    p.add_argument("--precision", default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default); the seconds it prints depend on it, the costs and FLOPs do not")
    p.add_argument("--batch", type=int, default=0,
                   help="problems planned together (0: all; fewer bound the memory, the costs and rows stay the same)")
    p.add_argument("--json", default="", help="results file; configurations already in it are not rerun (resumable)")
    p.add_argument("--plot", default="", help="PNG of median cost against predictor FLOPs per plan")
    args = p.parse_args()
    if args.threads < 0:
        p.error(f"--threads must be >= 0, got {args.threads}")
    if args.batch < 0:
        p.error(f"--batch must be >= 0, got {args.batch}")
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_checkpoint(args.run_dir, parts=("transition", "vae"))
    model.set_inference_dtype(args.precision)
    starts = [int(v) for v in args.starts.split(",") if v.strip()]
    problems = load_problems(model, args.data, args.steps, starts, args.episodes)
    if len(problems) < 20:
        raise SystemExit(f"only {len(problems)} problems from {args.data}: need >= 20 (more --episodes or --starts)")
    key = {k: getattr(args, k) for k in ("run_dir", "data", "steps", "starts", "episodes", "weight", "precision")}
    if args.novelty_scale != "raw":  # raw keys as before the option existed
        key["novelty_scale"] = args.novelty_scale
    results: dict = {}
    if args.json and Path(args.json).is_file():
        old = json.loads(Path(args.json).read_text())
        if old.get("key") == key:
            results = old["results"]
    recorded = recorded_costs(model, problems, args.steps, args.weight, args.novelty_scale)
    flops_per_row = predictor_flops_per_row(model, problems[0])
    header = f"{len(problems)} problems (K = {args.steps}, starts {starts}), w = {args.weight:g} ({args.novelty_scale})"
    for config in [c for c in CONFIGS if not args.configs or c[0] in args.configs.split(",")]:
        if config[0] in results:
            continue
        results[config[0]] = r = run_config(model, problems, args.steps, args.weight, config, args.novelty_scale, args.batch)
        print(f"{config[0]}: median cost {np.median(r['costs']):.5f}, {r['rows_per_plan']:.0f} rows per plan, "
              f"{r['seconds']:.1f} s", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"key": key, "problems": len(problems), "recorded_costs": recorded,
                                                   "predictor_flops_per_row": flops_per_row, "results": results,
                                                   "table": table(results, recorded, header, flops_per_row)}, indent=2))
    print("\n".join(table(results, recorded, header, flops_per_row)))
    if args.plot:
        plot(results, flops_per_row, header, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
