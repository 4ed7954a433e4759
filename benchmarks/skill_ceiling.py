"""How much of the next latent can any deterministic world model predict? The scene's own ceiling.

A Granular heap is chaotic: the same pushes from a heap moved by a ten-millionth of a metre end
millimetres apart (``benchmarks/mirror_symmetry.py``). For held-out windows (episode e, frame t),
this replays the recorded pushes t .. t+K-1 ``--samples`` times from the recorded particles of
frame t, each time nudged by Gaussian noise of ``--nudge`` metres, and renders and encodes every
frame with the run's encoder. The replays and the recording are draws of what the scene does
from states no image tells apart. Per step k:

- ``sigma2``: the spread of those S + 1 draws (the unbiased variance across them, averaged over
  the latent's elements and the windows). It is the MSE of the best deterministic prediction,
  their mean, so ``ceiling = 1 - sigma2 / MSE(copy-last)`` bounds the k-step skill any model
  trained with MSE on this encoder's latents can reach. It is a bound and not the ceiling itself:
  an image tells the state far less precisely than 1e-7 m.
- ``replay``: the skill of one nudged replay used as the prediction (a perfect simulator whose
  state is off by the nudge).
- ``model``: the run's own open-loop skill on the same windows, against the same copy-last.
- the Chamfer distance of the replays to the recording (mm), against how far the recording moved.

    python benchmarks/skill_ceiling.py runs/d400-mirror --data data/granular-heldout-v2-24x20.h5 \
        --out docs/results/granular-skill-ceiling.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from sim_runner.goals import recorded_scene_config
from sim_runner.metrics import chamfer_distance
from sim_runner.scenes import make_scene
from wmvae.checkpoint import load_checkpoint
from wmvae.data import open_dataset


@contextlib.contextmanager
def restorable_scene(scene_name: str, config: dict) -> Iterator:
    """A scene whose bodies are built, for ``place_particles`` of recorded states; SystemExit where it cannot."""
    with make_scene(scene_name, config=config) as scene:
        if not callable(getattr(scene, "place_particles", None)):
            raise SystemExit(f"{scene_name}: a state cannot be restored from its particles alone")
        scene.reset(0)  # builds the bodies; every window's state is then placed
        yield scene


def _replay_windows(job: tuple) -> list[dict]:
    """Simulate the replays of some windows in a worker; returns their frames and particles."""
    scene_name, config, windows, samples, nudge, seed = job
    out = []
    with restorable_scene(scene_name, config) as scene:
        for w in windows:
            rng = np.random.default_rng([seed, w["episode"], w["start"]])
            frames, particles = [], []
            for _ in range(samples):
                scene.place_particles(w["particles"] + rng.normal(0.0, nudge, size=w["particles"].shape))
                f_s, p_s = [], []
                for a in w["actions"]:
                    image, _, _, _, info = scene.step(a)
                    f_s.append(image)
                    p_s.append(info["particles"].astype(np.float64))
                frames.append(np.stack(f_s))
                particles.append(np.stack(p_s))
            out.append({**w, "frames": np.stack(frames), "replayed": np.stack(particles)})  # (S, K, ...)
    return out


def _bootstrap(num: np.ndarray, den: np.ndarray, episode_of: np.ndarray, draws: int = 2000, seed: int = 0) -> list[float]:
    """95 % interval of 1 - sum(num) / sum(den), resampling episodes."""
    rng = np.random.default_rng(seed)
    eps = np.unique(episode_of)
    rows = [np.flatnonzero(episode_of == e) for e in eps]
    vals = []
    for _ in range(draws):
        pick = np.concatenate([rows[i] for i in rng.integers(0, len(eps), len(eps))])
        vals.append(1.0 - num[pick].sum() / den[pick].sum())
    return [float(v) for v in np.percentile(vals, [2.5, 97.5])]


def _window_errors(model, data, w: dict, samples: int) -> dict:  # noqa: ANN001 - a WorldModel, a Dataset
    """Per step k of one replayed window: the latent MSEs to the recording of copy-last, the
    model, one replay (mean over the replays) and the replays' spread sigma^2, and the Chamfer
    distances (mm) the recording moved and the replays ended from it; each (K,)."""
    e, t, k_steps = w["episode"], w["start"], len(w["actions"])
    z_rec = model.encode(data.episode_images(e)[t : t + k_steps + 1])  # (K+1, N, D)
    z_rep = model.encode(w["frames"].reshape(-1, *w["frames"].shape[2:])).reshape(samples, k_steps, *z_rec.shape[1:])
    acts = model.normalize_actions(torch.as_tensor(w["actions"], dtype=torch.float32))[None]
    pred = model.rollout(z_rec[None, :1], acts).float()[0]  # (K, N, D)
    target = z_rec[1:]
    draws = torch.cat([z_rep, target[None]])  # (S+1, K, N, D): the replays and the recording
    particles = np.asarray(data.particles[e, t : t + k_steps + 1], dtype=np.float64)
    return {
        "copy": (z_rec[:1] - target).pow(2).mean(dim=(1, 2)).numpy(),
        "model": (pred - target).pow(2).mean(dim=(1, 2)).numpy(),
        "replay": (z_rep - target[None]).pow(2).mean(dim=(2, 3)).mean(0).numpy(),
        "sigma2": draws.var(dim=0, unbiased=True).mean(dim=(1, 2)).numpy(),
        "moved_mm": np.array([chamfer_distance(particles[k + 1], particles[0]) * 1e3 for k in range(k_steps)]),
        "replay_mm": np.array(
            [np.mean([chamfer_distance(w["replayed"][i, k], particles[k + 1]) * 1e3 for i in range(samples)]) for k in range(k_steps)]
        ),
    }


def _rows(per_window: list[dict], episode_of: np.ndarray) -> list[dict]:
    """One row per step k: the MSEs, the skills with their intervals, the distances."""
    stack = {key: np.stack([w[key] for w in per_window]).astype(np.float64) for key in per_window[0]}
    rows = []
    for k in range(stack["copy"].shape[1]):
        copy = stack["copy"][:, k]
        rows.append({
            "k": k + 1,
            "mse_copy": float(copy.mean()),
            "mse_model": float(stack["model"][:, k].mean()),
            "mse_replay": float(stack["replay"][:, k].mean()),
            "sigma2": float(stack["sigma2"][:, k].mean()),
            "skill_model": float(1 - stack["model"][:, k].mean() / copy.mean()),
            "skill_model_ci": _bootstrap(stack["model"][:, k], copy, episode_of),
            "skill_one_replay": float(1 - stack["replay"][:, k].mean() / copy.mean()),
            "ceiling": float(1 - stack["sigma2"][:, k].mean() / copy.mean()),
            "ceiling_ci": _bootstrap(stack["sigma2"][:, k], copy, episode_of),
            "moved_mm": float(np.median(stack["moved_mm"][:, k])),
            "replay_off_mm": float(np.median(stack["replay_mm"][:, k])),
        })
    return rows


def add_window_arguments(ap: argparse.ArgumentParser, starts: str) -> None:
    """The run, the held-out data set and its windows (episodes x start frames x horizon)."""
    ap.add_argument("run_dir")
    ap.add_argument("--data", required=True, help="held-out data set of the run's scene (its pushes must replay: collected with float32 actions)")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--starts", default=starts, help="window start frames, comma separated")
    ap.add_argument("--horizon", type=int, default=5)


def open_run_and_data(args: argparse.Namespace, parts: tuple[str, ...]) -> tuple:
    """(model, data set, start frames) of :func:`add_window_arguments`' options; SystemExit naming what does not fit."""
    starts = [int(s) for s in args.starts.split(",")]
    model = load_checkpoint(args.run_dir, parts=parts)
    if model.config.history != 1 or model.config.frameskip != 1:
        raise SystemExit("this check handles history 1, frameskip 1 models only")
    data = open_dataset(args.data)
    if data.scene != model.config.scene:
        raise SystemExit(f"{args.data} is {data.scene}, the model {model.config.scene}")
    if max(starts) + args.horizon >= data.num_frames:
        raise SystemExit(f"--starts {args.starts} with --horizon {args.horizon} run past the {data.num_frames} frames of an episode")
    return model, data, starts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_window_arguments(ap, starts="0,5,10")
    ap.add_argument("--samples", type=int, default=3, help="nudged replays per window")
    ap.add_argument("--nudge", type=float, default=1e-7, help="sd of the nudge, metres")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the figures as JSON here")
    args = ap.parse_args()
    if args.samples < 1 or args.horizon < 1:
        raise SystemExit("--samples and --horizon must be >= 1")
    model, data, starts = open_run_and_data(args, parts=("transition",))
    windows = [
        {"episode": e, "start": t, "particles": np.asarray(data.particles[e, t], dtype=np.float64),
         "actions": np.asarray(data.actions[e, t : t + args.horizon], dtype=np.float64)}
        for e in range(min(args.episodes, data.num_episodes))
        for t in starts
    ]
    config = recorded_scene_config(data)
    jobs = [(data.scene, config, windows[i :: args.workers], args.samples, args.nudge, args.seed) for i in range(args.workers)]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        done = sorted((w for part in pool.map(_replay_windows, jobs) for w in part), key=lambda w: (w["episode"], w["start"]))
    sim_s = time.perf_counter() - t0
    with torch.no_grad():
        per_window = [_window_errors(model, data, w, args.samples) for w in done]
    data.close()

    episode_of = np.array([w["episode"] for w in done])
    rows = _rows(per_window, episode_of)
    print(f"{len(done)} windows x {args.samples} replays, nudge {args.nudge:g} m; simulation {sim_s:.0f} s on {args.workers} workers")
    print("k | copy MSE | model MSE | replay MSE | sigma2 | skill model [95% CI] | one replay | ceiling [95% CI] | moved mm | replay off mm")
    for row in rows:
        print(
            f"{row['k']} | {row['mse_copy']:.5f} | {row['mse_model']:.5f} | {row['mse_replay']:.5f} | {row['sigma2']:.5f} | "
            f"{row['skill_model']:.3f} [{row['skill_model_ci'][0]:.3f}, {row['skill_model_ci'][1]:.3f}] | {row['skill_one_replay']:.3f} | "
            f"{row['ceiling']:.3f} [{row['ceiling_ci'][0]:.3f}, {row['ceiling_ci'][1]:.3f}] | {row['moved_mm']:.2f} | {row['replay_off_mm']:.2f}"
        )
    if args.out:
        report = {
            "run_dir": args.run_dir, "data": args.data, "windows": len(done), "episodes": int(len(np.unique(episode_of))),
            "starts": starts, "samples": args.samples, "nudge_m": args.nudge, "encoder": model.config.encoder_weights_source,
            "simulation_s": round(sim_s, 1), "rows": rows,
        }
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
