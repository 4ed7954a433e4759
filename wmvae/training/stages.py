"""The three training stages (see :mod:`wmvae.training.trainer`): what each trains on, its
step and its validation. The epoch loop they share is :class:`wmvae.training.fit.TrainingRun`.

Shapes: ``E`` episodes, ``T`` frames, ``N`` patches, ``D`` latent channels, ``A`` numbers in
one normalised model-step action.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import torch

from wmvae.checkpoint import save_config
from wmvae.models.disagreement import disagreement, dropout_predictor, has_dropout
from wmvae.training.data import TrainingData
from wmvae.training.fit import TrainingRun, stage_seed
from wmvae.training.losses import decoder_loss, normalise_images, rollout_loss, transition_loss
from wmvae.training.state import load_stage, write_run_info
from wmvae.training.windows import (
    EpisodeSplit,
    batched,
    gather_rollouts,
    gather_windows,
    max_rollout_steps,
    subsample,
    window_starts,
)
from wmvae.world_model import WorldModel

log = logging.getLogger(__name__)

# A validation one-step MSE at or above this fraction of copying the last latent's means the
# predictor has learnt nothing of the change (or lost it: the collapse of docs/world-model.md).
COPY_WARNING = 0.99
COPY_BEATEN = 0.95  # ... after an epoch below this fraction: it had learnt and lost it
COLLAPSE_ADVICE = "docs/world-model.md section 29: a lower --lr (1e-3 trained Rope) or --predictor.normalize-latents true"


# Within this fraction of copying's MSE at every epoch for this many optimiser steps after the
# warm-up: the predictor is stuck at copying, even if it learns later (2e-3 on Rope's seeds 1
# and 2 sat at 0.99-1.01 of it for 4 epochs, ~430 steps, then ended at a skill of 0.14-0.19
# where 1e-3 reaches 0.25; the runs that trained were 11-23 % below copying's 200 steps after it).
STALL_RATIO = 0.98
STALL_STEPS = 200


def stalled_at_copying(history: list[tuple[int, float]], warmup_steps: int) -> bool:
    """Whether every epoch that ended after the warm-up (``history``: (optimiser steps,
    validation MSE over copying's) per epoch) stayed within 2 % of copying, for at least
    ``STALL_STEPS`` steps after it."""
    after = [(steps, ratio) for steps, ratio in history if steps > warmup_steps]
    return bool(after) and after[-1][0] - warmup_steps >= STALL_STEPS and all(r >= STALL_RATIO for _, r in after)


def collapsed_to_copying(ratios: list[float]) -> bool:
    """Whether the latest of the epochs' validation MSEs over copying's (``ratios``) is no better
    than copying although an earlier epoch was clearly better: the predictor learnt and lost it."""
    return len(ratios) > 1 and ratios[-1] >= COPY_WARNING and min(ratios[:-1]) < COPY_BEATEN


def train_transition(run: TrainingRun, latents: torch.Tensor, acts: torch.Tensor, split: EpisodeSplit, epochs: int) -> None:
    """The predictor on windows of the training episodes (latents (E, T, N, D), actions
    (E, T - F, A)); validated by one-step and open-loop rollout MSE on the validation episodes.
    With ``TrainConfig.steps`` the epochs follow from the optimiser steps asked for."""
    model, tc, cfg = run.model, run.tc, run.model.config
    h, f = cfg.history, cfg.frameskip
    frames = latents.shape[1]
    loss_steps = tc.rollout_loss_steps  # checked against the episodes in train()
    train_idx = window_starts(split.train, frames, h, f, extra_steps=loss_steps - 1)
    val_idx = window_starts(split.val, frames, h, f)
    horizon = min(tc.rollout_horizon, max_rollout_steps(frames, h, f))
    roll_idx = window_starts(split.val, frames, h, f, extra_steps=horizon - 1)
    roll_idx = roll_idx[subsample(len(roll_idx), tc.val_rollouts)]
    transition = model.transition

    def copy_last(s: slice) -> torch.Tensor:  # the baseline every epoch is held against
        z, _, target = gather_windows(latents, acts, val_idx[s], h, f)
        return (z.float() - target).pow(2).mean(dim=(1, 2, 3))

    copy_mse = float(batched(copy_last, len(val_idx)).mean())
    # (optimiser steps, validation MSE / copying's) per epoch of this invocation
    history: list[tuple[int, float]] = []
    stall_told = False

    def step(idx: torch.Tensor) -> dict[str, torch.Tensor]:
        if loss_steps == 1:
            z, a, target = gather_windows(latents, acts, train_idx[idx.numpy()], h, f)
            return {"loss": transition_loss(transition, z, a, target)}
        zh, past, a, target = gather_rollouts(latents, acts, train_idx[idx.numpy()], h, f, loss_steps)
        return {"loss": rollout_loss(transition, zh, past, a, target)}

    def validate() -> dict[str, Any]:
        def one_step(s: slice) -> torch.Tensor:
            z, a, target = gather_windows(latents, acts, val_idx[s], h, f)
            return (transition(z, a).float() - target).pow(2).mean(dim=(1, 2, 3))

        def rollout(s: slice) -> torch.Tensor:
            zh, past, a, target = gather_rollouts(latents, acts, roll_idx[s], h, f, horizon)
            return (model.rollout(zh, a, past).float() - target).pow(2).mean(dim=(2, 3))  # (B, K)

        one = batched(one_step, len(val_idx)).mean()
        roll = batched(rollout, len(roll_idx)).mean(0)
        history.append((optimizer_steps(), float(one) / max(copy_mse, 1e-12)))
        ratios = [ratio for _, ratio in history]
        nonlocal stall_told
        warmup = tc.warmup_steps if tc.lr_schedule == "cosine" else 0  # a constant rate has no warm-up
        if not stall_told and stalled_at_copying(history, warmup):
            stall_told = True
            log.warning(
                "transition: the validation one-step MSE has stayed within 2 %% of copying the last latent for "
                "%d optimiser steps after the warm-up (%.3g of it now): the predictor is not learning the change, "
                "and one that starts late ends weaker (%s)", history[-1][0] - warmup, ratios[-1], COLLAPSE_ADVICE,
            )
        if collapsed_to_copying(ratios):
            log.warning(
                "transition: the validation one-step MSE rose to %.5g, no better than copying the last latent "
                "(%.5g), after reaching %.3g of it: the predictor has collapsed to copying (%s)", float(one), copy_mse,
                min(ratios), COLLAPSE_ADVICE,
            )
        return {
            "val_one_step_mse": float(one),
            "val_copy_mse": copy_mse,
            "val_rollout_mse": [round(float(v), 6) for v in roll],
            "val_rollout_mse_last": float(roll[-1]),
        }

    optimizer = torch.optim.AdamW(transition.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)

    def optimizer_steps() -> int:  # AdamW's own count, restored with its state when a run resumes
        states = [optimizer.state[p] for p in transition.parameters() if "step" in optimizer.state[p]]
        return int(states[0]["step"]) if states else 0

    epochs = tc.transition_epochs(math.ceil(len(train_idx) / tc.batch_size)) if tc.steps else epochs

    def set_latent_stats() -> None:  # a fine-tuned model keeps the statistics its weights were trained with
        if transition.normalize_latents and not tc.init_from:
            transition.set_latent_stats(latents[torch.as_tensor(split.train, device=latents.device)])

    run.fit("transition", transition, optimizer, epochs, len(train_idx), step, validate, on_start=set_latent_stats,
            ema_decay=tc.ema_decay)
    if history and history[-1][1] >= COPY_WARNING:
        log.warning(
            "transition: the trained predictor is no better than copying the last latent on the validation "
            "episodes (MSE %.3g of copying's): it will not plan (%s)", history[-1][1], COLLAPSE_ADVICE,
        )


@torch.no_grad()
def predicted_latents(model: WorldModel, latents: torch.Tensor, acts: torch.Tensor, episodes: np.ndarray, count: int, horizon: int, seed: int) -> torch.Tensor:
    """(count, N, D): open-loop predictions of the trained transition model under the recorded
    actions, from windows of ``episodes``, each at a step drawn uniformly from 1..horizon."""
    cfg = model.config
    h, f = cfg.history, cfg.frameskip
    horizon = min(horizon, max_rollout_steps(latents.shape[1], h, f))
    windows = window_starts(episodes, latents.shape[1], h, f, extra_steps=horizon - 1)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(windows), size=count)
    step = torch.as_tensor(rng.integers(0, horizon, size=count))

    def chunk(s: slice) -> torch.Tensor:
        zh, past, a, _ = gather_rollouts(latents, acts, windows[pick[s]], h, f, horizon)
        return model.rollout(zh, a, past)[torch.arange(len(zh)), step[s]].float()

    return batched(chunk, count).to(latents.device)


DROPOUT_UNIT_WINDOWS = 128
"""Training windows whose dropout disagreement sets ``dropout_train_mean`` (evenly spread)."""
DROPOUT_UNIT_SAMPLES = 8
"""Dropout rollouts per window for ``dropout_train_mean``: the score is an unbiased variance,
so its mean does not depend on how many samples the server later draws."""


@torch.no_grad()
def dropout_train_mean(model: WorldModel, latents: torch.Tensor, acts: torch.Tensor, episodes: np.ndarray, horizon: int) -> float:
    """The mean dropout disagreement (:func:`wmvae.models.disagreement.disagreement`) of the
    predictor's open-loop predictions under the recorded actions of up to
    :data:`DROPOUT_UNIT_WINDOWS` windows of ``episodes``, over steps 1..horizon: a typical
    in-distribution score, the unit of ``novelty_scale`` train_mean / calibrated with
    ``--novelty-source dropout``. 0.0 for a predictor without dropout or episodes too short."""
    cfg = model.config
    h, f = cfg.history, cfg.frameskip
    horizon = min(horizon, max_rollout_steps(latents.shape[1], h, f))
    if not has_dropout(model.transition) or horizon < 1:
        return 0.0
    windows = window_starts(episodes, latents.shape[1], h, f, extra_steps=horizon - 1)
    windows = windows[subsample(len(windows), DROPOUT_UNIT_WINDOWS)]
    if len(windows) == 0:
        return 0.0
    net = dropout_predictor(model.transition)

    def chunk(s: slice) -> torch.Tensor:
        zh, past, a, _ = gather_rollouts(latents, acts, windows[s], h, f, horizon)
        return disagreement(net, DROPOUT_UNIT_SAMPLES, zh, a, past)  # (B, K)

    return float(batched(chunk, len(windows)).mean())


def train_vae(run: TrainingRun, latents: torch.Tensor, acts: torch.Tensor, split: EpisodeSplit, epochs: int, info: dict[str, Any]) -> None:
    """The novelty VAE on the training latents (and, with ``vae_targets="encoded+predicted"``,
    the predictor's own open-loop predictions); records the typical score of each novelty
    source, ``novelty_train_mean`` (the VAE's) and ``dropout_train_mean`` (the predictor's
    dropout disagreement), in the run's identity ``info`` and the checkpoint's config."""
    model, tc = run.model, run.tc
    n, d = model.latent_shape
    encoded_z = latents[torch.as_tensor(split.train, device=latents.device)].reshape(-1, n, d)
    val_z = latents[torch.as_tensor(split.val, device=latents.device)].reshape(-1, n, d)
    vae = model.vae
    train_z = encoded_z
    if tc.vae_targets == "encoded+predicted":
        # The planner scores predictions, which an MSE-trained predictor smooths: teach the VAE
        # what in-distribution predictions look like, so that only unfamiliar ones score high.
        model.transition.eval()
        predicted = predicted_latents(model, latents, acts, split.train, len(encoded_z), tc.rollout_horizon, stage_seed(tc.seed, "vae"))
        train_z = torch.cat([encoded_z, predicted])

    def step(idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return vae.loss(train_z[idx.to(train_z.device)])

    def validate() -> dict[str, Any]:
        recon = batched(lambda s: vae.loss(val_z[s])["recon"].reshape(1).float(), len(val_z)).mean()
        score = batched(lambda s: vae.score(val_z[s]).float(), len(val_z)).mean()
        return {"val_recon": float(recon), "val_score": float(score)}

    optimizer = torch.optim.Adam(vae.parameters(), lr=tc.vae_lr)
    epochs = tc.capped_epochs("vae", epochs, len(train_z))
    run.fit("vae", vae, optimizer, epochs, len(train_z), step, validate, on_start=lambda: vae.set_input_stats(train_z))
    with torch.no_grad():  # on the encoded frames, whatever the targets: the scale of a real state
        train_score = batched(lambda s: vae.score(encoded_z[s]).float(), len(encoded_z)).mean()
    model.config.novelty_train_mean = float(train_score)
    model.config.dropout_train_mean = dropout_train_mean(model, latents, acts, split.train, tc.rollout_horizon)
    info["novelty_train_mean"] = model.config.novelty_train_mean
    info["dropout_train_mean"] = model.config.dropout_train_mean
    write_run_info(run.run_dir, info)
    save_config(model.config, run.run_dir)


class Targets:
    """Frames resized to the encoder's image size, uint8 (E, T, 3, S, S), loaded per episode on demand.

    They are the decoder's targets; they use the encoder's own resize (centre crop, antialiased
    bilinear) so the decoder learns to draw exactly what the encoder saw.
    """

    def __init__(self, data: TrainingData, model: WorldModel) -> None:
        self.data = data
        self.encoder = model.encoder
        self._episodes: dict[int, torch.Tensor] = {}

    def episode(self, e: int) -> torch.Tensor:
        if e not in self._episodes:
            frames = np.asarray(self.data.images[e])
            with torch.no_grad():
                x = self.encoder.preprocess(frames).float()  # (T, 3, S, S) normalised
            self._episodes[e] = ((x * 0.5 + 0.5) * 255.0).round().clamp(0, 255).to(torch.uint8).cpu()
        return self._episodes[e]

    def stack(self, episodes: np.ndarray) -> torch.Tensor:
        """uint8 (len(episodes) * T, 3, S, S)."""
        return torch.cat([self.episode(int(e)) for e in episodes])


def train_decoder(run: TrainingRun, latents: torch.Tensor, targets: Targets, split: EpisodeSplit, epochs: int) -> None:
    """The visualisation decoder from detached latents to the frames the encoder saw."""
    model, tc, device = run.model, run.tc, run.device
    n, d = model.latent_shape
    epochs = tc.capped_epochs("decoder", epochs, len(split.train) * latents.shape[1])
    state = load_stage(run.run_dir, "decoder")
    if state is not None and state.epoch >= epochs:
        # Done already: skip reading and resizing the images.
        model.decoder.load_state_dict(state.module)
        model.decoder.eval()
        return
    train_z = latents[torch.as_tensor(split.train, device=latents.device)].reshape(-1, n, d)
    val_sel = subsample(len(split.val) * latents.shape[1], 256)
    val_z = latents[torch.as_tensor(split.val, device=latents.device)].reshape(-1, n, d)[torch.as_tensor(val_sel, device=latents.device)]
    train_x = targets.stack(split.train)
    val_x = targets.stack(split.val)[torch.as_tensor(val_sel)]
    decoder = model.decoder

    def step(idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"loss": decoder_loss(decoder, train_z[idx.to(train_z.device)], train_x[idx])}

    def validate() -> dict[str, Any]:
        mse = batched(lambda s: (decoder(val_z[s]).float() - normalise_images(val_x[s], device)).pow(2).mean(dim=(1, 2, 3)), len(val_z))
        return {"val_pixel_mse": float(mse.mean())}

    optimizer = torch.optim.Adam(decoder.parameters(), lr=tc.decoder_lr)
    run.fit("decoder", decoder, optimizer, epochs, len(train_z), step, validate)
