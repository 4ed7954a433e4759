"""Splits, action statistics and training windows over a data set's episodes.

Shapes: E episodes, T frames per episode, F frameskip, H history, N patches, D channels,
a numbers per environment action, A = F * a numbers per model step.

A *model step* starting at frame t spans the F environment actions a[t : t + F]
(concatenated to A numbers) and ends at frame t + F. A training *window* starting at t0
holds H model steps: latents z[t0 + i F] for i < H, their actions, and the H targets
z[t0 + (i + 1) F] (teacher forcing: every frame of the window predicts its successor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch


@dataclass(frozen=True)
class EpisodeSplit:
    """Episode indices of the training and validation splits (sorted)."""

    train: np.ndarray
    val: np.ndarray


def split_episodes(num_episodes: int, val_fraction: float, seed: int, groups: np.ndarray | None = None) -> EpisodeSplit:
    """Seeded split by trajectory: ``round(E * val_fraction)`` validation episodes, at least one.

    Splitting by episode (not by frame) keeps validation frames out of every training window.
    ``groups`` (E,) int, optional: episodes of one group (a recorded episode and its mirror
    image) fall on the same side. The groups are split as the episodes would be, and only the
    first episode of a validation group validates (the others are left out of both sides), so
    that a data set and its augmented copy validate on the same recorded episodes.
    """
    if groups is None:
        if num_episodes < 2:
            raise ValueError(f"need at least 2 episodes (one to train on, one to validate on), got {num_episodes}")
        n_val = min(max(1, int(round(num_episodes * val_fraction))), num_episodes - 1)
        order = np.random.default_rng(seed).permutation(num_episodes)
        return EpisodeSplit(train=np.sort(order[n_val:]), val=np.sort(order[:n_val]))
    groups = np.asarray(groups)
    if groups.shape != (num_episodes,):
        raise ValueError(f"groups must have one entry per episode ({num_episodes}), got shape {groups.shape}")
    names, index = np.unique(groups, return_inverse=True)
    by_group = split_episodes(len(names), val_fraction, seed)
    in_val = np.isin(index, by_group.val)
    _, first = np.unique(index, return_index=True)
    leads = np.zeros(num_episodes, dtype=bool)
    leads[first] = True
    episodes = np.arange(num_episodes)
    return EpisodeSplit(train=episodes[~in_val], val=episodes[in_val & leads])


def step_actions(actions: np.ndarray, frameskip: int) -> np.ndarray:
    """Environment actions (E, T-1, a) -> model-step actions (E, T-F, F*a) starting at each frame."""
    e, steps, a = actions.shape
    if steps < frameskip:
        raise ValueError(f"episodes of {steps + 1} frames are too short for frameskip {frameskip}")
    starts = steps - frameskip + 1
    return np.concatenate([actions[:, k : k + starts] for k in range(frameskip)], axis=-1).reshape(e, starts, frameskip * a)


def action_stats(actions: np.ndarray, episodes: np.ndarray, frameskip: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension mean and std (A,) of the model-step actions of ``episodes`` (the training split)."""
    steps = step_actions(actions[episodes], frameskip).reshape(-1, frameskip * actions.shape[-1]).astype(np.float64)
    return torch.tensor(steps.mean(0), dtype=torch.float32), torch.tensor(steps.std(0), dtype=torch.float32)


def max_rollout_steps(frames: int, history: int, frameskip: int) -> int:
    """Longest open-loop rollout (model steps) an episode of ``frames`` frames allows after H history frames."""
    return (frames - 1) // frameskip - history + 1


def window_starts(episodes: np.ndarray, frames: int, history: int, frameskip: int, extra_steps: int = 0) -> np.ndarray:
    """(M, 2) int64 (episode, t0) of every window of H model steps (+ ``extra_steps``) that fits.

    A window starting at t0 needs frames up to t0 + (H + extra_steps) F <= T - 1.
    """
    last = frames - 1 - (history + extra_steps) * frameskip
    if last < 0:
        raise ValueError(
            f"episodes of {frames} frames are too short for history {history} x frameskip {frameskip}"
            + (f" plus {extra_steps} rollout steps" if extra_steps else "")
        )
    t0 = np.arange(last + 1)
    return np.stack(np.broadcast_arrays(np.asarray(episodes)[:, None], t0[None, :]), axis=-1).reshape(-1, 2).astype(np.int64)


def gather_windows(
    latents: torch.Tensor, actions: torch.Tensor, index: np.ndarray, history: int, frameskip: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Teacher-forcing batch of windows ``index`` (B, 2).

    latents (E, T, N, D); actions: normalised model-step actions (E, T-F, A).
    Returns z (B, H, N, D), actions (B, H, A) and targets (B, H, N, D).
    """
    ep = torch.as_tensor(index[:, 0])[:, None]
    t = torch.as_tensor(index[:, 1])[:, None] + torch.arange(history + 1)[None, :] * frameskip  # (B, H+1)
    frames = latents[ep, t]  # (B, H+1, N, D)
    return frames[:, :-1], actions[ep, t[:, :-1]], frames[:, 1:]


def gather_rollouts(
    latents: torch.Tensor, actions: torch.Tensor, index: np.ndarray, history: int, frameskip: int, steps: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Open-loop batch of windows ``index`` (B, 2) for ``steps`` model steps after H history frames.

    Returns z_history (B, H, N, D), past_actions (B, H-1, A), actions (B, K, A) with
    actions[:, 0] taken at the last history frame, and targets (B, K, N, D).
    """
    ep = torch.as_tensor(index[:, 0])[:, None]
    t = torch.as_tensor(index[:, 1])[:, None] + torch.arange(history + steps)[None, :] * frameskip  # (B, H+K)
    frames = latents[ep, t]
    acts = actions[ep, t[:, :-1]]  # (B, H+K-1, A)
    return frames[:, :history], acts[:, : history - 1], acts[:, history - 1 :], frames[:, history:]


EVAL_CHUNK = 64
"""Windows per model call when evaluating: bounds memory whatever the data set's size."""


def batched(fn: Callable[[slice], torch.Tensor], n: int, chunk: int = EVAL_CHUNK) -> torch.Tensor:
    """``fn`` over ``range(n)`` in slices of ``chunk``, concatenated along the first axis."""
    return torch.cat([fn(slice(i, min(i + chunk, n))) for i in range(0, n, chunk)])


def subsample(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` evenly spaced indices of ``range(n)``: deterministic, spread over episodes."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))
