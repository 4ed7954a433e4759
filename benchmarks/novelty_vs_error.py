"""Does a novelty score predict the world model's real error? The simulator tells the truth.

``wmvae eval`` asks whether a score separates rollouts under the recorded actions from rollouts
under out-of-distribution actions. That is a proxy: what eq. 4 needs is a score that is high where
the model's prediction is WRONG, whatever the action. This check measures it directly. For
held-out windows (episode e, start frame t), it places the recorded particles of frame t in the
scene, executes K pushes of each family there (the recorded ones and those of
``wmvae.evaluation.novelty.family_actions``: ``miss``, ``inside``, ``sweep``), renders and encodes
every frame, and compares the model's open-loop prediction from frame t with those true latents.
Per family and step k it reports:

- the model's true error MSE(pred_k, z_k) and its skill against copying the start latent;
- the mean VAE score of the prediction (eq. 3) and the predictor's dropout disagreement
  (``--dropout-samples``), the two scores of ``wmvae eval``;
- ``combined``: the sum of the two, each in units of its mean under the recorded actions;
- over all rollouts of all families, how well each score ranks the true error: Spearman's rho
  and the AUROC of the score between the rollouts whose error is above the median and the rest
  (0.5: the score knows nothing of the error), with 95 % intervals resampling episodes;
- the AUROC of the true error itself between the recorded actions and each family: how much worse
  the model really is under that family, i.e. what a perfect error predictor would score on the
  separation that ``wmvae eval`` measures.

    python benchmarks/novelty_vs_error.py runs/granular --data data/granular-heldout-24x20.h5 \
        --starts 0,5,10,14 --horizon 5 --dropout-samples 8 --out docs/results/granular-novelty-vs-error.json

The data set's pushes must replay (collected by the current ``wmvae collect``, which executes the
float32 actions it stores), and the scene must render from its particles (Granular).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from sim_runner.goals import recorded_scene_config
from skill_ceiling import add_window_arguments, open_run_and_data, restorable_scene
from wmvae.evaluation.novelty import dropout_scores, family_actions
from wmvae.training.novelty import auroc

FAMILIES = ("recorded", "miss", "inside", "sweep")
BATCH = 64


def _simulate(job: tuple) -> list[dict]:
    """Execute every window's pushes from its recorded particles in a worker: frames (K, H, W, 3) each."""
    scene_name, config, windows = job
    out = []
    with restorable_scene(scene_name, config) as scene:
        for w in windows:
            scene.place_particles(w["particles"])
            out.append({**w, "frames": np.stack([scene.step(a)[0] for a in w["actions"]])})
    return out


def _chunked(fn, n: int) -> torch.Tensor:  # noqa: ANN001 - fn maps a slice to a tensor
    return torch.cat([fn(slice(i, min(i + BATCH, n))) for i in range(0, n, BATCH)])


def _bootstrap(stat, episode_of: np.ndarray, draws: int, seed: int) -> list[float]:  # noqa: ANN001 - stat(rows) -> float
    """95 % interval of ``stat`` over rows, resampling whole episodes."""
    rng = np.random.default_rng(seed)
    members = [np.flatnonzero(episode_of == e) for e in np.unique(episode_of)]
    values = [stat(np.concatenate([members[j] for j in rng.integers(0, len(members), len(members))])) for _ in range(draws)]
    return [float(np.nanquantile(values, 0.025)), float(np.nanquantile(values, 0.975))]


def _ranking(score: np.ndarray, error: np.ndarray, episode_of: np.ndarray, draws: int) -> dict:
    """How well ``score`` (R,) ranks ``error`` (R,): Spearman's rho and the AUROC for an error above the median."""
    def rho(rows: np.ndarray) -> float:
        return float(spearmanr(score[rows], error[rows]).statistic)

    def high_error_auroc(rows: np.ndarray) -> float:
        high = error[rows] > np.median(error[rows])
        return float(auroc(score[rows][~high], score[rows][high]))

    return {
        "spearman": rho(np.arange(len(score))), "spearman_ci": _bootstrap(rho, episode_of, draws, 1),
        "auroc_high_error": high_error_auroc(np.arange(len(score))),
        "auroc_high_error_ci": _bootstrap(high_error_auroc, episode_of, draws, 2),
    }


@torch.no_grad()
def _errors_and_scores(model, data, rollouts: list[dict], dropout_samples: int) -> dict[str, np.ndarray]:  # noqa: ANN001
    """Per rollout and step: the true error, copy-last error, VAE score and dropout score; each (R, K)."""
    starts = sorted({(r["episode"], r["start"]) for r in rollouts})  # each window's families share its start frame
    z_start = dict(zip(starts, model.encode(np.stack([data.episode_images(e)[t] for e, t in starts]))))
    z0 = torch.stack([z_start[r["episode"], r["start"]] for r in rollouts])  # (R, N, D)
    frames = np.stack([r["frames"] for r in rollouts])  # (R, K, H, W, 3)
    r_count = len(frames)
    z_true = torch.stack([model.encode(frames[i]) for i in range(r_count)])  # (R, K, N, D)
    actions = model.normalize_actions(torch.as_tensor(np.stack([r["actions"] for r in rollouts]), dtype=torch.float32))
    zh, past = z0[:, None], actions[:, :0]
    pred = _chunked(lambda s: model.rollout(zh[s], actions[s], past[s]).float(), r_count)  # (R, K, N, D)
    out = {
        "error": (pred - z_true).pow(2).mean(dim=(-2, -1)).numpy(),
        "copy": (z0[:, None] - z_true).pow(2).mean(dim=(-2, -1)).numpy(),
        "vae": _chunked(lambda s: model.novelty(pred[s]).float(), r_count).numpy(),
        "vae_true": _chunked(lambda s: model.novelty(z_true[s]).float(), r_count).numpy(),
    }
    if dropout_samples:
        out["dropout"] = dropout_scores(model, zh, past, actions, _chunked, dropout_samples)
    return {key: np.asarray(v, dtype=np.float64) for key, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_window_arguments(ap, starts="0,5,10,14")
    ap.add_argument("--dropout-samples", type=int, default=8, help="0: the VAE's score only")
    ap.add_argument("--bootstrap", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the figures as JSON here")
    args = ap.parse_args()
    if args.horizon < 1 or args.workers < 1 or args.dropout_samples == 1:
        raise SystemExit("--horizon and --workers must be >= 1, --dropout-samples 0 or >= 2")
    model, data, starts = open_run_and_data(args, parts=("transition", "vae"))
    cfg = model.config
    low, high = np.asarray(cfg.action_low, np.float64), np.asarray(cfg.action_high, np.float64)
    rollouts = []
    for e in range(min(args.episodes, data.num_episodes)):
        for t in starts:
            particles = np.asarray(data.particles[e, t], dtype=np.float64)
            for i, family in enumerate(FAMILIES):
                if family == "recorded":
                    actions = np.asarray(data.actions[e, t : t + args.horizon], dtype=np.float64)
                else:
                    rng = np.random.default_rng([args.seed, e, t, i])
                    actions = family_actions(family, particles[:, :2], args.horizon, low, high, rng)
                rollouts.append({"episode": e, "start": t, "family": family, "particles": particles,
                                 "actions": actions.astype(np.float32)})
    config = recorded_scene_config(data)
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        parts = pool.map(_simulate, [(data.scene, config, rollouts[i :: args.workers]) for i in range(args.workers)])
    done = sorted((r for part in parts for r in part), key=lambda r: (r["episode"], r["start"], FAMILIES.index(r["family"])))
    sim_s = time.perf_counter() - t0
    figures = _errors_and_scores(model, data, done, args.dropout_samples)
    data.close()
    report = _report(done, figures, args)
    report.update(run_dir=args.run_dir, data=args.data, simulation_s=round(sim_s, 1), encoder=cfg.encoder_weights_source)
    _print(report)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


def _report(done: list[dict], figures: dict[str, np.ndarray], args: argparse.Namespace) -> dict:
    family_of = np.array([r["family"] for r in done])
    episode_of = np.array([r["episode"] for r in done])
    recorded = family_of == "recorded"
    if "dropout" in figures:  # both scores, each in units of its mean under the recorded actions at that step
        figures = {**figures, "combined": figures["vae"] / figures["vae"][recorded].mean(0)
                   + figures["dropout"] / figures["dropout"][recorded].mean(0)}
    scores = [s for s in ("vae", "dropout", "combined") if s in figures]
    k = figures["error"].shape[1]
    report: dict = {"rollouts": len(done), "windows": int((family_of == "recorded").sum()),
                    "episodes": int(len(np.unique(episode_of))), "horizon": k, "families": {}, "ranking": {}}
    for family in FAMILIES:
        rows = family_of == family
        entry = {
            "error": figures["error"][rows].mean(0).tolist(),
            "skill": (1 - figures["error"][rows].mean(0) / figures["copy"][rows].mean(0)).tolist(),
            "copy_error": figures["copy"][rows].mean(0).tolist(),
            "vae_score_of_true_latents": figures["vae_true"][rows].mean(0).tolist(),
            **{f"{s}_score": figures[s][rows].mean(0).tolist() for s in scores},
        }
        if family != "recorded":
            entry["error_auroc_vs_recorded"] = [float(auroc(figures["error"][recorded, j], figures["error"][rows, j])) for j in range(k)]
            entry.update({f"{s}_auroc_vs_recorded": [float(auroc(figures[s][recorded, j], figures[s][rows, j])) for j in range(k)]
                          for s in scores})
        report["families"][family] = entry
    for s in scores:
        report["ranking"][s] = {
            "per_step": [_ranking(figures[s][:, j], figures["error"][:, j], episode_of, args.bootstrap) for j in range(k)],
            "sum": _ranking(figures[s].sum(1), figures["error"].sum(1), episode_of, args.bootstrap),
        }
    return report


def _print(report: dict) -> None:
    print(f"{report['rollouts']} rollouts ({report['windows']} windows of {report['episodes']} episodes x "
          f"{len(report['families'])} families), simulation {report['simulation_s']:.0f} s")
    scores = list(report["ranking"])
    print("family | true error k=1 / k=K | skill k=1 / k=K | " + " | ".join(f"{s} score k=1" for s in scores)
          + " | AUROC vs recorded k=1: true error, " + ", ".join(scores))
    for family, f in report["families"].items():
        vs = (f"{f['error_auroc_vs_recorded'][0]:.2f}, " + ", ".join(f"{f[f'{s}_auroc_vs_recorded'][0]:.2f}" for s in scores)
              if family != "recorded" else "-")
        print(f"{family} | {f['error'][0]:.5f} / {f['error'][-1]:.5f} | {f['skill'][0]:.3f} / {f['skill'][-1]:.3f} | "
              + " | ".join(f"{f[f'{s}_score'][0]:.5f}" for s in scores) + f" | {vs}")
    for s in scores:
        rows = report["ranking"][s]["per_step"] + [report["ranking"][s]["sum"]]
        for name, r in zip([f"k={j + 1}" for j in range(len(rows) - 1)] + ["sum"], rows):
            print(f"{s} ranks the true error, {name}: Spearman {r['spearman']:.2f} [{r['spearman_ci'][0]:.2f}, {r['spearman_ci'][1]:.2f}], "
                  f"AUROC(error > median) {r['auroc_high_error']:.2f} [{r['auroc_high_error_ci'][0]:.2f}, {r['auroc_high_error_ci'][1]:.2f}]")


if __name__ == "__main__":
    main()
