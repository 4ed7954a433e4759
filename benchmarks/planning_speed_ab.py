"""Does a change move the planner's speed? Float32 whole plans of two checkouts, side by side.

    git worktree add ../before <commit>
    python benchmarks/planning_speed_ab.py ../before . [--rounds 2] [--samples 32] [--iterations 3] [--json OUT.json]

Each round times both trees, one after the other, each in a fresh process that imports that
tree's own package and its own ``benchmarks/bench_planning_speed.py`` helpers (the DINO-WM-size
predictor with random weights, the same seeded problems): one problem planned ``--repeats``
times (median), then four problems planned together, in float32 as trained and in float32 with
the fused epilogues and the padded residual stream. It also checks that both trees plan the
same first action. Use it where ``bench_planning_speed.py``'s bf16 sections are too slow (a
CPU without AMX / AVX512-BF16 emulates bf16) or where the older tree lacks a newer option.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

CONFIGS = {"float32": {"precision": "float32"},
           "float32 fused+padded": {"precision": "float32", "fused_linear": True, "pad_width": True}}


def time_tree(tree: str, samples: int, iterations: int, repeats: int) -> dict:
    """In this process: time ``tree``'s planner (its package first on the path)."""
    import time

    sys.path[:0] = [tree, str(Path(tree) / "benchmarks")]
    import torch

    import bench_planning_speed as bench
    import wmvae
    from wmvae.planning import CEMPlanner

    if not Path(wmvae.__file__).resolve().is_relative_to(Path(tree).resolve()):
        raise SystemExit(f"imported wmvae from {wmvae.__file__}, not from {tree}")

    torch.set_num_threads(2)
    args = argparse.Namespace(horizon=5, samples=samples, topk=8, novelty_weight=0.0)
    model = bench.build_model()
    planner = CEMPlanner(model)
    out = {}
    for name, settings in CONFIGS.items():
        bench.configure(model, **settings)
        one = bench.make_problems(model, 1, args, iterations)
        bench.run_plan(planner, one)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            plan = bench.run_plan(planner, one)
            times.append(time.perf_counter() - t0)
        four = bench.make_problems(model, 4, args, iterations)
        t0 = time.perf_counter()
        bench.run_plan(planner, four)
        out[name] = {"one_problem_s": statistics.median(times), "one_problem_all_s": times,
                     "four_problems_s": time.perf_counter() - t0, "first_action": plan[0].actions[0].tolist()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(time_tree(args.child, args.samples, args.iterations, args.repeats)))
        return
    trees = {"before": str(Path(args.before).resolve()), "after": str(Path(args.after).resolve())}
    for tree in trees.values():
        if not (Path(tree) / "benchmarks" / "bench_planning_speed.py").is_file():
            raise SystemExit(f"{tree}: not a checkout of this project (no benchmarks/bench_planning_speed.py)")
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            cmd = [sys.executable, __file__, args.before, args.after, "--child", tree, "--samples", str(args.samples),
                   "--iterations", str(args.iterations), "--repeats", str(args.repeats)]
            done = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(tree).parent)
            if done.returncode != 0:
                raise SystemExit(f"{name} ({tree}) failed:\n{done.stderr[-2000:]}")
            runs[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(f"samples {args.samples}, top-k 8, horizon 5, iterations {args.iterations}; {args.rounds} rounds, seconds per plan")
    print("config | before: 1 problem (median of each round) | after | before: 4 problems | after | same first action")
    for config in CONFIGS:
        cells = [[round(r[config][key], 2) for r in runs[name]] for key in ("one_problem_s", "four_problems_s") for name in trees]
        same = all(r[config]["first_action"] == runs["before"][0][config]["first_action"] for rs in runs.values() for r in rs)
        print(f"{config} | " + " | ".join(" / ".join(map(str, c)) for c in cells) + f" | {same}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "runs": runs}, indent=2) + "\n")


if __name__ == "__main__":
    main()
