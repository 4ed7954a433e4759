"""Planning in the model on reachable goals: is the model exploited, or is the search too weak?

    python benchmarks/plan_in_model.py RUN_DIR --data HELDOUT.h5 [--episodes 20] [--steps 3]
        [--samples 64 --topk 8 --iterations 5] [--planner gd --planner-option seed_samples=64]
        [--weights 0,0.25] [--json OUT.json]
        [--novelty-source dropout --dropout-samples 2]

For each held-out episode, the start is frame 0 and the goal frame K (``--steps``), which the
recorded actions reach. In the model, the goal cost L_g = MSE(z_K, z_goal) is computed for
the recorded actions, for no action (the start latent itself), and for the planner's plan of horizon K
(one open-loop plan, novelty weight w). The plan is then executed in the simulator from the
same start (the scene is reset with the episode's recorded seed) and its final Chamfer distance
to the goal is compared with the start's. Read the result as one of three cases:

- the plan costs less in the model than the recorded actions, yet ends further in the
  simulator: the model is wrong where the planner goes (the failure novelty is for);
- it costs more: the search is too weak;
- the recorded actions do not score well either: the cost itself is the problem.

Each row also gives the plan's RMS distance to the recorded actions, in the held-out data's
per-dimension action stds (``benchmarks/cost_alignment.py`` measures how near the recorded
pushes a plan must come), and the summed novelty (the model's ``--novelty-source``) of the recorded
actions and of each plan: whether a weight on it pulls the plans toward what the data did.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from sim_runner.goals import episode_start, recorded_scene_config
from sim_runner.metrics import chamfer_distance
from sim_runner.scenes import make_scene
from wmvae.checkpoint import load_checkpoint
from wmvae.config import NOVELTY_SOURCES
from wmvae.data import open_dataset
from wmvae.planning import PLANNERS, PlanProblem, parse_options, planner_spec
from wmvae.planning.protocol import Planner


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--topk", type=int, default=8)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--planner", default="cem", choices=list(PLANNERS), help="the planner (as wmvae bench --planner)")
    p.add_argument("--planner-option", type=_option, action="append", default=[], metavar="KEY=NUMBER",
                   help="one of the planner's own options, repeatable (as wmvae bench --planner-option)")
    p.add_argument("--weights", default="0")
    p.add_argument("--init-std", type=float, default=1.0, help="initial CEM std in normalised units (Algorithm 1: 1)")
    p.add_argument("--precision", default="auto")
    p.add_argument("--novelty-source", default="vae", choices=NOVELTY_SOURCES, help="eq. 4's L_r (as wmvae serve's)")
    p.add_argument("--dropout-samples", type=int, default=4, help="rollouts per dropout disagreement score")
    p.add_argument("--warm-start-noise", type=float, default=None, metavar="S",
                   help="an oracle's start: warm-start every plan at the recorded actions plus Gaussian noise of S "
                        "normalised action stds (does the model's cost lead the planner from there to the recorded actions?)")
    p.add_argument("--json", default="")
    args = p.parse_args()
    if args.warm_start_noise is not None and not args.warm_start_noise >= 0:
        p.error(f"--warm-start-noise must be >= 0, got {args.warm_start_noise}")
    return args


def _option(text: str) -> tuple[str, float]:
    key, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = None
    if not sep or not key.strip() or number is None:
        raise argparse.ArgumentTypeError(f"expected KEY=NUMBER, got {text!r}")
    return key.strip(), number


def _execute(scene, ds, e: int, actions: np.ndarray, goal_particles: np.ndarray) -> float:
    """Final Chamfer distance (mm) to ``goal_particles`` of ``actions`` (K, A) executed from episode ``e``'s start."""
    episode_start(scene, ds, e)
    for action in actions:
        _, _, _, _, info = scene.step(action)
    return 1000 * chamfer_distance(info["particles"], goal_particles)


def _distance(actions: np.ndarray, recorded: np.ndarray, action_std: np.ndarray) -> float:
    """RMS distance of (K, A) ``actions`` to the ``recorded`` ones, in ``action_std`` (A,) units."""
    return float(np.sqrt(np.mean(((actions - recorded) / action_std) ** 2)))


def episode_row(args: argparse.Namespace, model, planner: Planner, scene, ds, e: int, weights: list[float],
                action_std: np.ndarray) -> dict:
    """Held-out episode ``e``: the model's goal cost of the recorded actions, of no action and of
    the planner's plan for every w, the final Chamfer distance of each plan executed in ``scene``,
    and the plan's RMS distance to the recorded actions in ``action_std`` (A,) units; with
    ``--warm-start-noise`` also the warm start's own distance, model cost and final CD."""
    k = args.steps
    frames = np.stack([ds.frame(e, 0), ds.frame(e, k)])
    z0, zg = model.encode(frames)
    recorded = torch.as_tensor(np.asarray(ds.actions[e, :k]), dtype=torch.float32)
    rec_norm = model.normalize_actions(recorded)[None]
    with torch.no_grad():
        z_rec, nov_rec = model.rollout_with_novelty(z0[None, None], rec_norm)
    cost_rec = float((z_rec[0, -1].float() - zg).pow(2).mean())
    cost_none = float((z0 - zg).pow(2).mean())
    goal_particles = np.asarray(ds.particles[e, k])
    start_cd = chamfer_distance(np.asarray(ds.particles[e, 0]), goal_particles)
    row = {"episode": e, "start_cd_mm": 1000 * start_cd, "cost_recorded": cost_rec, "cost_no_action": cost_none,
           "novelty_recorded": float(nov_rec[0].sum())}
    warm = None
    if args.warm_start_noise is not None:
        noise = np.random.default_rng([7, e]).standard_normal(tuple(rec_norm.shape[1:]))
        warm = rec_norm[0] + args.warm_start_noise * torch.as_tensor(noise, dtype=torch.float32)
        ws = scene.workspace
        warm_actions = np.clip(model.denormalize_actions(warm).numpy().astype(np.float64), ws.low, ws.high)
        warm = model.normalize_actions(torch.as_tensor(warm_actions, dtype=torch.float32))
        with torch.no_grad():
            z_warm = model.rollout(z0[None, None], warm[None])
        row["warm_start"] = {
            "distance_to_recorded": _distance(warm_actions, recorded.numpy(), action_std),
            "cost": float((z_warm[0, -1].float() - zg).pow(2).mean()),
            "final_cd_mm": _execute(scene, ds, e, warm_actions, goal_particles),
        }
    for w in weights:
        problem = PlanProblem(z0[None], zg, horizon=k, samples=args.samples, topk=args.topk, iterations=args.iterations,
                              novelty_weight=w, seed=1000 + e, init_std=args.init_std, planner=args.planner,
                              options=dict(args.planner_option) or None, warm_start=warm)
        plan = planner.plan([problem])[0]
        plan_actions = np.asarray(plan.actions, dtype=np.float64).reshape(recorded.shape)
        row[f"w{w:g}"] = {
            "cost_plan": plan.goal_cost,
            "novelty_plan": float(np.sum(plan.novelty)),
            "final_cd_mm": _execute(scene, ds, e, plan_actions, goal_particles),
            "distance_to_recorded": _distance(plan_actions, recorded.numpy(), action_std),
        }
    cells = ", ".join(f"w={w:g}: plan {row[f'w{w:g}']['cost_plan']:.4f} -> CD {row[f'w{w:g}']['final_cd_mm']:.1f} mm, "
                      f"{row[f'w{w:g}']['distance_to_recorded']:.2f} stds from the recorded" for w in weights)
    print(f"ep {e}: start CD {row['start_cd_mm']:.1f} mm; model cost recorded {cost_rec:.4f}, no action {cost_none:.4f}; {cells}", flush=True)
    return row


def summarize(rows: list[dict], weights: list[float]) -> dict:
    """Medians and means over the episodes, and per w how often the plan beat the recorded actions in the model."""
    summary = {
        "episodes": len(rows),
        "median_cost_recorded": float(np.median([r["cost_recorded"] for r in rows])),
        "median_cost_no_action": float(np.median([r["cost_no_action"] for r in rows])),
        "recorded_beats_no_action": float(np.mean([r["cost_recorded"] < r["cost_no_action"] for r in rows])),
        "median_novelty_recorded": float(np.median([r["novelty_recorded"] for r in rows])),
        "mean_start_cd_mm": float(np.mean([r["start_cd_mm"] for r in rows])),
    }
    if "warm_start" in rows[0]:
        summary["warm_start"] = {
            "median_distance_to_recorded": float(np.median([r["warm_start"]["distance_to_recorded"] for r in rows])),
            "median_cost": float(np.median([r["warm_start"]["cost"] for r in rows])),
            "mean_ratio": float(np.mean([r["warm_start"]["final_cd_mm"] / r["start_cd_mm"] for r in rows if r["start_cd_mm"] > 0])),
        }
    for w in weights:
        key = f"w{w:g}"
        summary[key] = {
            "median_cost_plan": float(np.median([r[key]["cost_plan"] for r in rows])),
            "plan_cheaper_than_recorded": float(np.mean([r[key]["cost_plan"] < r["cost_recorded"] for r in rows])),
            "median_novelty_plan": float(np.median([r[key]["novelty_plan"] for r in rows])),
            "mean_final_cd_mm": float(np.mean([r[key]["final_cd_mm"] for r in rows])),
            "mean_ratio": float(np.mean([r[key]["final_cd_mm"] / r["start_cd_mm"] for r in rows if r["start_cd_mm"] > 0])),
            "median_distance_to_recorded": float(np.median([r[key]["distance_to_recorded"] for r in rows])),
        }
    return summary


def main() -> int:
    args = parse_args()
    try:
        parse_options(args.planner, dict(args.planner_option), args.samples)
    except ValueError as exc:
        raise SystemExit(f"error: --planner {args.planner} --planner-option: {exc}") from None
    model = load_checkpoint(args.run_dir, parts=("transition", "vae"))
    model.set_inference_dtype(args.precision)
    try:
        model.set_novelty_source(args.novelty_source, args.dropout_samples)
    except ValueError as exc:
        raise SystemExit(f"error: --novelty-source {args.novelty_source} --dropout-samples {args.dropout_samples}: {exc}") from None
    planner = planner_spec(args.planner).planner_class(model)
    weights = [float(w) for w in args.weights.split(",")]
    rows = []
    with open_dataset(args.data) as ds:
        k = args.steps
        if not 1 <= k <= ds.num_frames - 1:
            raise SystemExit(f"--steps {k} must be in [1, {ds.num_frames - 1}] for {args.data}")
        n = min(args.episodes, ds.num_episodes)
        scene_cfg = recorded_scene_config(ds)
        action_std = np.asarray(ds.actions[:], dtype=np.float64).reshape(-1, ds.actions.shape[-1]).std(0)
        with make_scene(ds.scene, config=scene_cfg) as scene:
            for e in range(n):
                rows.append(episode_row(args, model, planner, scene, ds, e, weights, action_std))
    summary = summarize(rows, weights)
    print(json.dumps(summary, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "summary": summary, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
