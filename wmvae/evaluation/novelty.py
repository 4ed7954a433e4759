"""Does the novelty score flag predictions under actions the model never saw? (``wmvae eval``)

From every held-out window, the world model rolls out K steps under the recorded actions and
under actions of each out-of-distribution family, and the VAE scores every predicted latent
(eq. 3). The AUROC at step k is P(score under the family > score under the recorded actions)
over all pairs of windows (0.5: the score cannot tell them apart; the planner needs ~1), with a
95 % bootstrap interval over episodes. ``sum`` is the same for the sum over steps 1..K, the
quantity eq. 4 adds to the goal cost.

The families, as a user meets them (scene units, from the particles of the window's start
frame and the data set's action bounds; each model step's ``frameskip`` actions all from the
family):

- ``miss``: pushes of the data's lengths whose whole path stays at least ``MISS_CLEARANCE_M``
  from every particle (they move nothing);
- ``inside``: pushes that start on a particle, inside the object;
- ``sweep``: long straight sweeps from one side of the workspace to the other through the
  object's centre (another policy than the data's short pushes);
- ``beyond``: normalised actions of magnitude 5 to 10 per dimension, outside the action range
  (the probe of the training report; a planner clamped to the bounds never sends them).

A family can be the data's own kind of action on a scene (:data:`POLICY_FAMILIES`): Cloth's
collection policy grasps a random node and carries it 5 to 20 cm, which is what ``inside``
draws. It is still measured, as a check that the score calls it in distribution (AUROC ~0.5),
and left out of ``min_auroc``, the figure the target reads.

Beside the VAE's score, the same AUROCs can be measured for a score that needs no VAE: the
disagreement of the predictor with itself under dropout (``--dropout-samples S``). The
rollout is repeated S times with the predictor's dropout on (Monte Carlo dropout, Gal &
Ghahramani 2016), and a step's score is the variance of its S predicted latents, averaged
over patches and channels. It asks the model whether it knows what the action does, where
the VAE asks whether the predicted latent looks like the training latents. It is the score
the planner uses with ``--novelty-source dropout``: each draw is one sub-network shared by
every window (:mod:`wmvae.models.disagreement`).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from wmvae.models.disagreement import DROPOUT_SEED, disagreement, dropout_predictor
from wmvae.training.novelty import auroc, ood_actions

FAMILIES = ("miss", "inside", "sweep", "beyond")
MISS_CLEARANCE_M = 0.04
"""Pusher radius (0.02 m) + a sphere's (0.01 m) + a 0.01 m margin."""
PUSH_LENGTH_M = (0.06, 0.2)
"""The lengths of the data's random pushes (``sim_runner.policy``), for ``miss`` and ``inside``."""
MISS_TRIES = 64
POLICY_FAMILIES = {"cloth": ("inside",)}
"""Per scene, the families that the collection policy itself draws (``sim_runner.policy``: a
pick-and-place grasps a random node and carries it ``place_distance`` = 5-20 cm away; a push
starts outside the object), so in distribution there."""


def _segment_distance(start: np.ndarray, end: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Smallest distance from each of the segments (C, 2) -> (C, 2) to the points (P, 2): (C,)."""
    d = end - start  # (C, 2)
    rel = points[None] - start[:, None]  # (C, P, 2)
    t = np.clip((rel * d[:, None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)[:, None], 0.0, 1.0)
    nearest = start[:, None] + t[..., None] * d[:, None]
    return np.linalg.norm(points[None] - nearest, axis=-1).min(axis=1)


def _push_from(start: np.ndarray, rng: np.random.Generator, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(C, 4) pushes of the data's lengths in random directions from ``start`` (C, 2), kept in bounds."""
    angle = rng.uniform(0.0, 2.0 * np.pi, size=len(start))
    length = rng.uniform(*PUSH_LENGTH_M, size=len(start))
    end = np.clip(start + length[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1), low[2:], high[2:])
    return np.concatenate([start, end], axis=1)


def family_actions(
    family: str, particles_xy: np.ndarray, count: int, low: np.ndarray, high: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(count, 4) scene-unit actions (x_start, y_start, x_end, y_end) of ``family`` for one state.

    ``particles_xy`` (P, 2): the object's particles in the table plane; ``low`` / ``high`` (4,):
    the action bounds. ``beyond`` is not a scene-unit family (see :func:`rollout_novelty`).
    """
    if family == "miss":
        out = np.empty((count, 4))
        for i in range(count):
            start = rng.uniform(low[:2], high[:2], size=(MISS_TRIES, 2))
            cand = _push_from(start, rng, low, high)
            dist = _segment_distance(cand[:, :2], cand[:, 2:], particles_xy)
            out[i] = cand[int(np.argmax(dist >= MISS_CLEARANCE_M)) if (dist >= MISS_CLEARANCE_M).any() else int(np.argmax(dist))]
        return out
    if family == "inside":
        start = particles_xy[rng.integers(0, len(particles_xy), size=count)]
        return _push_from(np.clip(start, low[:2], high[:2]), rng, low, high)
    if family == "sweep":
        centre = particles_xy.mean(axis=0)
        angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
        u = np.stack([np.cos(angle), np.sin(angle)], axis=1)
        reach = float(np.linalg.norm(high[:2] - low[:2]))  # beyond the far side: clipped to it
        start = np.clip(centre - reach * u, low[:2], high[:2])
        end = np.clip(centre + reach * u, low[2:], high[2:])
        return np.concatenate([start, end], axis=1)
    raise ValueError(f"unknown out-of-distribution family {family!r}; known: {', '.join(FAMILIES)}")


def _bootstrap_auroc(neg: np.ndarray, pos: np.ndarray, episode_of: np.ndarray, draws: int, rng: np.random.Generator) -> list[float]:
    """95 % interval of auroc(neg, pos) resampling whole episodes (neg, pos, episode_of: (W,))."""
    episodes = np.unique(episode_of)
    members = [np.flatnonzero(episode_of == e) for e in episodes]
    values = []
    for _ in range(draws):
        pick = np.concatenate([members[j] for j in rng.integers(0, len(episodes), size=len(episodes))])
        values.append(auroc(neg[pick], pos[pick]))
    return [float(np.quantile(values, 0.025)), float(np.quantile(values, 0.975))]


Chunked = Callable[[Callable[[slice], torch.Tensor], int], torch.Tensor]
"""``chunked(fn, n)``: ``fn`` over slices of 0..n, concatenated (bounds the memory of a batch)."""


def vae_scores(model: Any, zh: torch.Tensor, past: torch.Tensor, actions: torch.Tensor, chunked: Chunked) -> np.ndarray:
    """The VAE's score (eq. 3) of each predicted latent: (W, H, N, D), (W, H-1, A), (W, K, A) -> (W, K)."""
    w = actions.shape[0]
    z = chunked(lambda s: model.rollout(zh[s], actions[s], past[s]).float(), w)
    return chunked(lambda s: model.novelty(z[s]).float(), w).numpy().astype(np.float64)


def dropout_scores(
    model: Any, zh: torch.Tensor, past: torch.Tensor, actions: torch.Tensor, chunked: Chunked, samples: int,
    seed: int = DROPOUT_SEED,
) -> np.ndarray:
    """Monte Carlo dropout disagreement of each step: (W, H, N, D), (W, H-1, A), (W, K, A) -> (W, K).

    The planner's score (``--novelty-source dropout``, :mod:`wmvae.models.disagreement`):
    ``samples`` seeded float32 rollouts of a dropout copy of the predictor, each draw one
    sub-network shared by every window; the variance over the samples of each predicted
    latent, averaged over patches and channels. The model's predictor is not touched.
    """
    net = dropout_predictor(model.transition)
    scores = chunked(lambda s: disagreement(net, samples, zh[s], actions[s], past[s], seed=seed), actions.shape[0])
    return scores.numpy().astype(np.float64)


@torch.no_grad()
def rollout_novelty(
    model: Any,
    zh: torch.Tensor,
    past: torch.Tensor,
    recorded: torch.Tensor,
    start_particles: np.ndarray,
    episode_of: np.ndarray,
    *,
    families: tuple[str, ...] = FAMILIES,
    in_distribution: tuple[str, ...] = (),
    seed: int = 0,
    bootstrap: int = 1000,
    chunked: Chunked,
    dropout_samples: int = 0,
) -> dict[str, Any]:
    """AUROC per family and step of the novelty of K-step rollouts; see the module docstring.

    zh (W, H, N, D) history latents, past (W, H-1, A) normalised past actions, recorded
    (W, K, A) normalised recorded actions of W windows; start_particles (W, P, 3) metres;
    episode_of (W,) the episode of each window, for the intervals. The VAE's score by default;
    with ``dropout_samples`` S >= 2, the predictor's dropout disagreement over S rollouts instead
    (:func:`dropout_scores`). The report's ``score`` names which. Families in
    ``in_distribution`` (the data policy's own actions, :data:`POLICY_FAMILIES`) are measured
    and marked so, and left out of ``min_auroc``.
    """
    cfg = model.config
    w, k, a = recorded.shape
    f = cfg.frameskip
    low = np.asarray(cfg.action_low, dtype=np.float64)
    high = np.asarray(cfg.action_high, dtype=np.float64)
    rng = np.random.default_rng(seed)

    def scores(actions: torch.Tensor) -> np.ndarray:  # (W, K, A) normalised -> (W, K)
        if dropout_samples:
            return dropout_scores(model, zh, past, actions, chunked, dropout_samples, seed)
        return vae_scores(model, zh, past, actions, chunked)

    reference = scores(recorded)
    score = f"dropout disagreement over {dropout_samples} samples" if dropout_samples else "VAE reconstruction error"
    report: dict[str, Any] = {
        "score": score, "windows": int(w), "steps": int(k), "families": {},
        "in_distribution": [f for f in families if f in in_distribution],
    }
    for family in families:
        if family == "beyond":
            actions = torch.as_tensor(ood_actions((w, k, a), 5.0, 10.0, rng), dtype=torch.float32)
        else:
            env = np.stack([family_actions(family, start_particles[i, :, :2], k * f, low, high, rng) for i in range(w)])
            actions = model.normalize_actions(torch.as_tensor(env.reshape(w, k, f * 4), dtype=torch.float32))
        ood = scores(actions)
        per_step = [auroc(reference[:, j], ood[:, j]) for j in range(k)]
        ci = [_bootstrap_auroc(reference[:, j], ood[:, j], episode_of, bootstrap, rng) for j in range(k)]
        total = auroc(reference.sum(1), ood.sum(1))
        report["families"][family] = {
            "auroc": [float(v) for v in per_step],
            "auroc_ci": ci,
            "auroc_sum": float(total),
            "auroc_sum_ci": _bootstrap_auroc(reference.sum(1), ood.sum(1), episode_of, bootstrap, rng),
            "mean_score": [float(v) for v in ood.mean(0)],
        }
    report["recorded_mean_score"] = [float(v) for v in reference.mean(0)]
    targeted = [v for f, v in report["families"].items() if f not in in_distribution]
    report["min_auroc"] = float(min(min(v["auroc"]) for v in targeted)) if targeted else float("nan")
    return report
