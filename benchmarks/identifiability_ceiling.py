"""Could any model single out the recorded action? The scene's own ceiling on identifiability.

``wmvae eval`` ranks the recorded action of each held-out transition among C candidates (the
actions of other transitions) by the model's one-step cost, and the target asks for the top 10 %
in >= 95 % of transitions. A pick that misses the cloth, or a push that misses the heap, leaves
the scene as any other miss does: there no model, however good, can put the recorded action
ahead of the candidates that also miss. This measures how often that happens.

For held-out transitions (episode e, frame t in ``--starts``) it draws C - 1 candidates of the
kind ``wmvae eval`` draws (other transitions' actions of the same file; its own seeded draws, not
eval's) and simulates every candidate, the recorded action included, from the recorded state: a
process forked for the transition (the only place a cloth replay is exact) resets the episode
from its recorded seed and replays its first t actions, and each candidate runs in a child
forked from that state. Each outcome is rendered and encoded with the run's encoder. Per
transition:

- ``ties``: candidates whose simulated outcome is the recorded action's (Chamfer distance to the
  recorded next state within ``--tie-mm`` of the recorded action's own replay; exact ties in the
  latent are counted too). A model whose cost orders tied outcomes at random puts the recorded
  action in the top ``k`` with probability ``clip((k - better) / (ties + 1), 0, 1)``, where
  ``better`` are the candidates whose outcome lies strictly nearer the recording.
- the ceiling of the top-10 % share: the mean of that probability (a perfect model with a state
  known exactly); and the run's own share on the same transitions and candidates, split at the
  median change of the scene as ``wmvae eval`` splits it.

    python benchmarks/identifiability_ceiling.py runs/cloth-diagonals --data data/cloth-heldout-24x5.h5 \\
        --starts 1,3 --cache sims --out docs/results/cloth-identifiability-ceiling.json
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import pickle
import tempfile
import time
from pathlib import Path

import numpy as np

from sim_runner.goals import recorded_scene_config
from sim_runner.metrics import chamfer_distance
from sim_runner.scenes import make_scene
from wmvae.data import open_dataset


def _simulate_transition(job: tuple) -> list[dict]:
    """Every candidate of one transition from its recorded state: [{frame (H, W, 3), particles (P, 3), grasped}].

    Runs in a process of its own, which resets the episode from its seed and replays its first
    actions; each candidate then runs in a child forked from that state (a DIRECT physics client
    lives in the process's memory, so the child continues the same simulation bit for bit).
    """
    scene_name, config, seed, prefix, candidates = job
    out = []
    with make_scene(scene_name, config=config) as scene:
        scene.reset(seed)
        for a in prefix:
            scene.step(a)
        for action in candidates:
            with tempfile.TemporaryFile() as fh:
                pid = os.fork()
                if pid == 0:  # the child: one step from the shared state, its outcome written back
                    code = 1
                    try:
                        image, _, _, _, info = scene.step(action)
                        pickle.dump({"frame": image, "particles": info["particles"].astype(np.float64),
                                     "grasped": info.get("grasped")}, fh)
                        fh.flush()
                        code = 0
                    finally:
                        os._exit(code)
                _, status = os.waitpid(pid, 0)
                if status != 0:
                    raise RuntimeError(f"seed {seed}: simulating candidate {np.round(action, 4).tolist()} failed (status {status})")
                fh.seek(0)
                out.append(pickle.load(fh))
    return out


def draw_candidates(windows: int, own: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` indices of one-step windows in ``range(windows)`` other than ``own``, without replacement where it allows."""
    others = np.delete(np.arange(windows), own)
    return rng.choice(others, size=count, replace=len(others) < count)


def tie_probability(better: int, ties: int, top: int) -> float:
    """P(rank <= top) of the recorded action when ``better`` candidates lie strictly ahead of it
    and ``ties`` others are level with it, ordered at random among themselves."""
    return float(np.clip((top - better) / (ties + 1), 0.0, 1.0))


def _share_ci(hits: np.ndarray, episode_of: np.ndarray, draws: int = 4000, seed: int = 0) -> list[float]:
    """95 % interval of the mean of ``hits`` (per transition), resampling episodes."""
    rng = np.random.default_rng(seed)
    eps = np.unique(episode_of)
    rows = [np.flatnonzero(episode_of == e) for e in eps]
    vals = [hits[np.concatenate([rows[i] for i in rng.integers(0, len(eps), len(eps))])].mean() for _ in range(draws)]
    return [float(v) for v in np.percentile(vals, [2.5, 97.5])]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--data", required=True, help="held-out data set of the run's scene, collected with its seeds recorded")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--starts", default="0", help="transition start frames, comma separated")
    ap.add_argument("--candidates", type=int, default=64, help="as `wmvae eval --candidates`")
    ap.add_argument("--tie-mm", type=float, default=0.5, help="outcomes within this Chamfer distance (mm) of the recorded action's are level")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the figures as JSON here")
    ap.add_argument("--cache", help="keep each transition's simulated outcomes in this folder, so that a stopped run resumes")
    args = ap.parse_args()
    if args.candidates < 2 or args.workers < 1 or args.episodes < 1 or args.tie_mm < 0:
        raise SystemExit("--candidates must be >= 2, --workers and --episodes >= 1, --tie-mm >= 0")
    try:
        starts = [int(s) for s in args.starts.split(",")]
    except ValueError:
        raise SystemExit(f"--starts {args.starts!r}: comma-separated frame numbers, e.g. 1,3") from None
    # The run is checked before the simulations, from its config alone: they fork from this
    # process, which loads torch only after them.
    config_path = Path(args.run_dir) / "config.json"
    if not config_path.is_file():
        raise SystemExit(f"{args.run_dir}: not a checkpoint directory (no config.json)")
    run_config = json.loads(config_path.read_text())
    if run_config.get("history") != 1 or run_config.get("frameskip") != 1:
        raise SystemExit("this check handles history 1, frameskip 1 models only")
    data = open_dataset(args.data)
    if data.scene != run_config.get("scene"):
        raise SystemExit(f"{args.data} is {data.scene}, the model {run_config.get('scene')}")
    if max(starts) + 1 >= data.num_frames or min(starts) < 0:
        raise SystemExit(f"--starts {args.starts}: a transition needs frames t and t + 1 of the {data.num_frames} per episode")
    episodes = range(min(args.episodes, data.num_episodes))
    actions = np.asarray(data.actions, dtype=np.float64)  # (E, T-1, A)
    pool = np.array([(e, t) for e in range(data.num_episodes) for t in range(data.num_frames - 1)])  # every one-step window
    config = recorded_scene_config(data)

    transitions, jobs = [], []
    for e in episodes:
        for t in starts:
            own = int(np.flatnonzero((pool[:, 0] == e) & (pool[:, 1] == t))[0])
            cand = pool[draw_candidates(len(pool), own, args.candidates - 1, np.random.default_rng([args.seed, e, t]))]
            cand_actions = np.concatenate([actions[e, t][None], actions[cand[:, 0], cand[:, 1]]])  # (C, A); 0 is the recorded one
            transitions.append({"episode": e, "start": t, "actions": cand_actions})
            jobs.append((data.scene, config, int(data.seeds[e]), actions[e, :t], cand_actions))

    # Each transition in a process forked for it (a cloth replays exactly only in a fresh
    # process), before this process loads torch.
    cache = Path(args.cache) if args.cache else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    cached = [cache / f"e{tr['episode']}-t{tr['start']}-c{args.candidates}-s{args.seed}.pkl" if cache else None for tr in transitions]
    todo = [i for i, path in enumerate(cached) if path is None or not path.exists()]
    per_transition: dict[int, list[dict]] = {}
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(args.workers, maxtasksperchild=1) as workers:
        for i, part in zip(todo, workers.imap(_simulate_transition, [jobs[i] for i in todo], chunksize=1)):
            per_transition[i] = part
            if cached[i] is not None:
                tmp = cached[i].with_suffix(".tmp")
                tmp.write_bytes(pickle.dumps(part))
                tmp.replace(cached[i])
    sim_s = time.perf_counter() - t0
    for i in set(range(len(transitions))) - set(todo):
        per_transition[i] = pickle.loads(cached[i].read_bytes())
    outcomes = [o for i in range(len(transitions)) for o in per_transition[i]]

    import torch

    from wmvae.checkpoint import load_checkpoint

    model = load_checkpoint(args.run_dir, parts=("transition",))
    c = args.candidates
    top = max(1, int(math.floor(0.1 * c)))
    rows = []
    with torch.no_grad():
        for i, tr in enumerate(transitions):
            e, t = tr["episode"], tr["start"]
            out = outcomes[i * c : (i + 1) * c]
            z_rec = model.encode(data.episode_images(e)[t : t + 2])  # (2, N, D)
            z_sim = model.encode(np.stack([o["frame"] for o in out]))  # (C, N, D)
            next_particles = np.asarray(data.particles[e, t + 1], dtype=np.float64)
            sim_cost = (z_sim - z_rec[1]).pow(2).mean(dim=(1, 2)).numpy()
            sim_cd_mm = np.array([chamfer_distance(o["particles"], next_particles) * 1e3 for o in out])
            cand = model.normalize_actions(torch.as_tensor(tr["actions"], dtype=torch.float32))[:, None]  # (C, 1, A)
            pred = model.rollout(z_rec[:1][None].expand(c, -1, -1, -1), cand)[:, 0].float()
            model_cost = (pred - z_rec[1]).pow(2).mean(dim=(1, 2)).numpy()
            model_rank = 1 + int((model_cost[1:] < model_cost[0]).sum())
            exact = float(1e-9 * max(float((z_rec[0] - z_rec[1]).pow(2).mean()), 1e-12))
            latent_better = int((sim_cost[1:] < sim_cost[0] - exact).sum())
            latent_ties = int((np.abs(sim_cost[1:] - sim_cost[0]) <= exact).sum())
            cd_better = int((sim_cd_mm[1:] < sim_cd_mm[0] - args.tie_mm).sum())
            cd_ties = int((np.abs(sim_cd_mm[1:] - sim_cd_mm[0]) <= args.tie_mm).sum())
            rows.append({
                "episode": e, "start": t,
                "copy_mse": float((z_rec[0] - z_rec[1]).pow(2).mean()),
                "moved_mm": float(chamfer_distance(np.asarray(data.particles[e, t], dtype=np.float64), next_particles) * 1e3),
                "replay_off_mm": float(sim_cd_mm[0]),
                "recorded_grasped": out[0]["grasped"],
                "candidates_grasped": None if out[0]["grasped"] is None else int(sum(bool(o["grasped"]) for o in out[1:])),
                "model_rank": model_rank,
                "latent_better": latent_better, "latent_ties": latent_ties,
                "cd_better": cd_better, "cd_ties": cd_ties,
                "ceiling_latent": tie_probability(latent_better, latent_ties, top),
                "ceiling_cd": tie_probability(cd_better, cd_ties, top),
            })
    data.close()

    episode_of = np.array([r["episode"] for r in rows])
    copy = np.array([r["copy_mse"] for r in rows])
    moving = copy >= np.median(copy)
    model_hit = np.array([r["model_rank"] <= top for r in rows], dtype=np.float64)
    ceil_latent = np.array([r["ceiling_latent"] for r in rows])
    ceil_cd = np.array([r["ceiling_cd"] for r in rows])

    def summary(mask: np.ndarray) -> dict:
        return {
            "transitions": int(mask.sum()),
            "model_top10_share": float(model_hit[mask].mean()),
            "model_top10_share_ci": _share_ci(model_hit[mask], episode_of[mask]),
            "ceiling_latent_ties": float(ceil_latent[mask].mean()),
            "ceiling_cd_ties": float(ceil_cd[mask].mean()),
            "ceiling_cd_ties_ci": _share_ci(ceil_cd[mask], episode_of[mask]),
            "transitions_with_ties_beyond_top": int((np.array([r["cd_ties"] for r in rows])[mask] >= top).sum()),
        }

    groups = {"all": np.ones(len(rows), dtype=bool), "moving_half": moving, "still_half": ~moving}
    groups = {name: mask for name, mask in groups.items() if mask.any()}
    report = {
        "run_dir": args.run_dir, "data": args.data, "episodes": int(len(np.unique(episode_of))), "starts": starts,
        "candidates": c, "top": top, "tie_mm": args.tie_mm, "encoder": model.config.encoder_weights_source,
        "simulation_s": round(sim_s, 1), "simulated_transitions": len(todo), "workers": args.workers,
        "replay_off_mm_max": float(max(r["replay_off_mm"] for r in rows)),
        "groups": {name: summary(mask) for name, mask in groups.items()}, "rows": rows,
    }
    print(
        f"{len(rows)} transitions x {c} candidates ({len(todo)} simulated now, in {sim_s:.0f} s on {args.workers} workers); "
        f"the recorded action's replay ends at most {report['replay_off_mm_max']:.3f} mm from the recording"
    )
    print(f"group | transitions | model top-{top} share [95% CI] | ceiling, exact latent ties | ceiling, ties within {args.tie_mm:g} mm [95% CI] | transitions with >= {top} ties")
    for name, g in report["groups"].items():
        print(
            f"{name} | {g['transitions']} | {g['model_top10_share']:.3f} [{g['model_top10_share_ci'][0]:.3f}, {g['model_top10_share_ci'][1]:.3f}] | "
            f"{g['ceiling_latent_ties']:.3f} | {g['ceiling_cd_ties']:.3f} [{g['ceiling_cd_ties_ci'][0]:.3f}, {g['ceiling_cd_ties_ci'][1]:.3f}] | "
            f"{g['transitions_with_ties_beyond_top']}"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
