"""Does a lower goal cost mean a nearer goal? The planner's cost against the scene's Chamfer distance.

    python benchmarks/cost_alignment.py RUN_DIR --data HELDOUT.h5 [--episodes 20] [--steps 3]
        [--random 16] [--perturbed 16] [--json OUT.json]

The planner ranks action sequences by the goal cost MSE(z_K, z_goal) of the model's predicted
latent; the benchmark scores a plan by the Chamfer distance (CD) of the simulated particles to
the goal's. This asks which of the two links between them is weak. For each held-out episode
(start frame 0, goal frame K, which the recorded pushes reach), a fixed set of candidate
K-push sequences is executed in the simulator from the episode's start:

- ``--random`` sequences of the data-collection policy (drawn from each state as it comes);
- ``--perturbed`` sequences: the recorded pushes plus Gaussian noise of a scale from
  ``--noise`` (times the held-out data's per-dimension action std), the near misses a planner that
  almost found the pushes would return.

Every candidate is then scored by:

- ``cd``: its final CD to the goal, the quantity that matters;
- ``real``: the goal cost of the simulator's own final frame, encoded (a perfect world model
  under the planner's cost);
- ``model``: the goal cost of the model's prediction under the candidate (what the planner sees);
- variants of the cost on the same latents: MSE after average-pooling the patch grid
  (``pool2``, ``pool4``), of the mean latent (``mean``), and one minus the patches' mean cosine
  (``cosine``); and MSE of the rendered pixels (``pixels``, real frames only).

Per score it reports the median over episodes of the Spearman correlation with CD across the
candidates, and the mean final / start CD of the candidate each score ranks first (the
candidates alone; the recorded pushes are not among them). ``cd`` ranked first is the best
any selection among these candidates could do; ``real`` is what a perfect model under that
cost would pick; ``model`` is what the planner would. A ``real`` far from ``cd`` says the cost
is what is wrong; a ``model`` far from ``real`` says the model is.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time

import numpy as np
import torch
from scipy.stats import spearmanr

from sim_runner.goals import episode_start, recorded_scene_config, unmoved_episodes
from sim_runner.metrics import chamfer_distance
from sim_runner.policy import RandomPolicy
from sim_runner.scenes import make_scene
from wmvae.checkpoint import load_checkpoint
from wmvae.data import open_dataset

LATENT_COSTS = ("mse", "pool2", "pool4", "mean", "cosine")


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=3, help="K: the goal is frame K, the candidates are K pushes long")
    p.add_argument("--random", type=int, default=16, help="random-policy candidates per episode")
    p.add_argument("--perturbed", type=int, default=16, help="perturbed-recording candidates per episode")
    p.add_argument("--noise", default="0.1,0.25,0.5,1.0", help="noise scales of the perturbed candidates, in action stds")
    p.add_argument("--precision", default="float32")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="simulator processes")
    p.add_argument("--json", default="")
    args = p.parse_args()
    if args.steps < 1 or args.random < 0 or args.perturbed < 0 or args.random + args.perturbed < 2:
        p.error("--steps must be >= 1 and --random + --perturbed >= 2")
    if args.episodes < 1 or args.workers < 1:
        p.error(f"--episodes and --workers must be >= 1, got {args.episodes} and {args.workers}")
    try:
        args.noise = [float(s) for s in args.noise.split(",")]
    except ValueError:
        p.error(f"--noise: expected comma-separated numbers, got {args.noise!r}")
    return args


def latent_costs(z: torch.Tensor, z_goal: torch.Tensor) -> dict[str, np.ndarray]:
    """z (B, N, D), z_goal (N, D) -> each cost of :data:`LATENT_COSTS`, (B,) arrays.

    The pooled costs treat the N patches as a square grid (the encoder's patch grid)."""
    b, n, d = z.shape
    g = int(round(n**0.5))
    out = {"mse": (z - z_goal).pow(2).mean(dim=(1, 2))}

    def pooled(x: torch.Tensor, k: int) -> torch.Tensor:  # (B, N, D) -> (B, N / k^2, D)
        grid = x.reshape(x.shape[0], g, g, d).permute(0, 3, 1, 2)
        return torch.nn.functional.avg_pool2d(grid, k).flatten(2).transpose(1, 2)

    if g * g == n:
        for k in (2, 4):
            if g % k == 0:
                out[f"pool{k}"] = (pooled(z, k) - pooled(z_goal[None], k)).pow(2).mean(dim=(1, 2))
    out["mean"] = (z.mean(1) - z_goal.mean(0)).pow(2).mean(dim=1)
    out["cosine"] = 1 - torch.nn.functional.cosine_similarity(z, z_goal[None], dim=-1).mean(dim=1)
    return {k: v.double().numpy() for k, v in out.items()}


def candidate_actions(scene, policy: RandomPolicy, recorded: np.ndarray, noise: float | None, action_std: np.ndarray,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Execute one candidate from the scene's current state: its (K, A) actions as executed, and
    the final frame (H, W, 3).

    ``noise`` None: the random policy, drawn from each state in turn; else the recorded pushes
    plus Gaussian noise of ``noise`` action stds, clipped to the workspace."""
    ws = scene.workspace
    done, image = [], None
    for t in range(len(recorded)):
        if noise is None:
            a = policy()
        else:
            a = np.clip(recorded[t] + noise * action_std * rng.standard_normal(recorded.shape[1]), ws.low, ws.high)
        image = scene.step(a)[0]
        done.append(np.asarray(a, dtype=np.float64))
    return np.stack(done), image


def simulate_episode(job: tuple) -> dict:
    """Worker: execute every candidate of held-out episode ``e`` from its start; actions, frames, CDs."""
    data, e, steps, n_random, n_perturbed, noises, seed = job
    with open_dataset(data) as ds, make_scene(ds.scene, config=recorded_scene_config(ds)) as scene:
        action_std = np.asarray(ds.actions[:], dtype=np.float64).reshape(-1, ds.actions.shape[-1]).std(0)
        rng = np.random.default_rng([seed, e])
        recorded = np.asarray(ds.actions[e, :steps], dtype=np.float64)
        goal_particles = np.asarray(ds.particles[e, steps])
        kinds = [None] * n_random + [noises[i % len(noises)] for i in range(n_perturbed)]
        actions, frames, cds = [], [], []
        for noise in kinds:
            episode_start(scene, ds, e)
            acts, image = candidate_actions(scene, RandomPolicy(scene, rng), recorded, noise, action_std, rng)
            actions.append(acts)
            frames.append(image)
            cds.append(chamfer_distance(scene.particles, goal_particles))
        return {
            "episode": e,
            "start_cd": chamfer_distance(np.asarray(ds.particles[e, 0]), goal_particles),
            "kinds": ["random" if n is None else f"perturbed {n:g}" for n in kinds],
            "actions": np.stack(actions),
            "frames": np.stack(frames),
            "cd": np.asarray(cds),
            "recorded": recorded,
            "start_frame": ds.frame(e, 0),
            "goal_frame": ds.frame(e, steps),
        }


def score_episode(model, sim: dict) -> dict:
    """Every candidate of one simulated episode scored: CD, the real frames' costs, the model's."""
    n = len(sim["kinds"])
    z = model.encode(np.concatenate([sim["start_frame"][None], sim["goal_frame"][None], sim["frames"]]))
    z0, zg, z_real = z[0], z[1], z[2:]
    with torch.no_grad():
        a_norm = model.normalize_actions(torch.as_tensor(np.concatenate([sim["actions"], sim["recorded"][None]]),
                                                         dtype=torch.float32))
        z_model = model.rollout(z0[None, None].expand(n + 1, 1, *z0.shape).contiguous(), a_norm)[:, -1].float()
    scores = {"cd": sim["cd"]}
    for name, v in latent_costs(z_real, zg).items():
        scores[f"real_{name}"] = v
    model_costs = latent_costs(z_model, zg)
    for name, v in model_costs.items():
        scores[f"model_{name}"] = v[:n]
    pix = (sim["frames"].astype(np.float64) - sim["goal_frame"].astype(np.float64)) ** 2
    scores["real_pixels"] = pix.reshape(n, -1).mean(1)
    return {
        "episode": sim["episode"],
        "start_cd": sim["start_cd"],
        "kinds": sim["kinds"],
        "no_action": {name: float(v[0]) for name, v in latent_costs(z0[None], zg).items()},
        "recorded_model": {name: float(v[n]) for name, v in model_costs.items()},
        "scores": {name: np.asarray(v).tolist() for name, v in scores.items()},
    }


def summarize(rows: list[dict]) -> dict:
    """Per score: median Spearman with CD, and mean final / start CD of its first-ranked candidate."""
    names = list(rows[0]["scores"])
    out = {}
    for name in names:
        rhos, ratios = [], []
        for r in rows:
            s, cd = np.asarray(r["scores"][name]), np.asarray(r["scores"]["cd"])
            rhos.append(float(spearmanr(s, cd).statistic) if name != "cd" else 1.0)
            ratios.append(float(cd[int(np.argmin(s))] / r["start_cd"]))
        out[name] = {
            "median_spearman_with_cd": float(np.nanmedian(rhos)),
            "mean_ratio_first_ranked": float(np.mean(ratios)),
            "ratios": ratios,
        }
    out["model_mse_costs"] = {
        "median_recorded": float(np.median([r["recorded_model"]["mse"] for r in rows])),
        "median_no_action": float(np.median([r["no_action"]["mse"] for r in rows])),
        "median_cheapest_candidate": float(np.median([min(r["scores"]["model_mse"]) for r in rows])),
        "cheapest_candidate_below_recorded": float(np.mean([min(r["scores"]["model_mse"]) < r["recorded_model"]["mse"] for r in rows])),
    }
    out["any candidate (mean)"] = {"mean_ratio": float(np.mean([np.mean(r["scores"]["cd"]) / r["start_cd"] for r in rows]))}
    return out


def main() -> int:
    args = parse_args()
    with open_dataset(args.data) as ds:
        if not 1 <= args.steps <= ds.num_frames - 1:
            raise SystemExit(f"--steps {args.steps} must be in [1, {ds.num_frames - 1}] for {args.data}")
        try:
            recorded_scene_config(ds)  # the workers rebuild the scene from it
        except ValueError as exc:
            raise SystemExit(f"error: --data {args.data}: {exc}") from None
        n = min(args.episodes, ds.num_episodes)
        # goal = start: every candidate's final / start CD is undefined, so such episodes say nothing
        unmoved = unmoved_episodes(ds, n, args.steps)
    if unmoved:
        print(f"skipping episode(s) {', '.join(map(str, unmoved))} of {args.data}: its first {args.steps} recorded "
              "pushes barely moved the object (goal = start)", file=sys.stderr)
    episodes = [e for e in range(n) if e not in unmoved]
    if not episodes:
        raise SystemExit(f"error: --data {args.data}: in none of its first {n} episodes do the first {args.steps} "
                         "recorded pushes move the object: no goal to compare candidates against")
    jobs = [(args.data, e, args.steps, args.random, args.perturbed, args.noise, args.seed) for e in episodes]
    # the data are checked first: a bad file is refused before the model loads
    model = load_checkpoint(args.run_dir, parts=("transition",))
    model.set_inference_dtype(args.precision)
    torch.set_num_threads(1)  # the other core simulates
    rows = []
    t0 = time.perf_counter()
    # the simulator is single-threaded: episodes run in parallel workers, the model scores them here
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for sim in pool.imap(simulate_episode, jobs):
            rows.append(score_episode(model, sim))
            sc = rows[-1]["scores"]
            best = {m: sc["cd"][int(np.argmin(sc[m]))] / rows[-1]["start_cd"] for m in ("cd", "real_mse", "model_mse")}
            print(f"ep {sim['episode']}: first-ranked final/start CD by cd {best['cd']:.2f}, real {best['real_mse']:.2f}, "
                  f"model {best['model_mse']:.2f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    summary = summarize(rows)
    for name, v in summary.items():
        if "median_spearman_with_cd" in v:
            print(f"{name:14s} spearman {v['median_spearman_with_cd']:+.3f}  first-ranked {v['mean_ratio_first_ranked']:.3f}")
    print(f"any candidate: {summary['any candidate (mean)']['mean_ratio']:.3f}; model costs {summary['model_mse_costs']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "summary": summary, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
