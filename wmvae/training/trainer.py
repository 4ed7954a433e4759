"""Training of the world model in three stages on one data set, resumable by epoch.

1. ``transition``: the ViT predictor with its action encoder, one-step teacher forcing on
   windows of H model steps, MSE on the visual channels against detached targets (DINO-WM),
   AdamW.
2. ``vae``: the novelty VAE on the training latents (reconstruction MSE + beta * KL), after
   standardising its input with their per-channel statistics. ``novelty_train_mean`` is its
   mean score on those latents.
3. ``decoder``: the visualisation decoder on detached latents against the frames resized to
   the encoder's image size and normalised (mean 0.5, std 0.5), Adam.

The encoder is frozen: its latents come from :mod:`wmvae.training.cache`, computed once per
data set and encoder. Each stage writes its checkpoint part (:func:`wmvae.checkpoint.save_part`)
and its resumable state after every epoch, so a re-run continues from the last finished epoch
of each stage. The run directory::

    RUN_DIR/config.json, transition/vae/decoder.safetensors   the checkpoint (wmvae.checkpoint)
    RUN_DIR/metrics.jsonl, curves.png, val_rollout.png         see wmvae.training.report
    RUN_DIR/novelty_report.json, novelty_hist.png              see wmvae.training.novelty
    RUN_DIR/train_summary.json                                 wall times, cache, final metrics
    RUN_DIR/training/run.json, <stage>.pt                      see wmvae.training.state
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from wmvae.checkpoint import CONFIG_FILE, save_config, save_part
from wmvae.config import WorldModelConfig
from wmvae.training import novelty as novelty_mod
from wmvae.training.cache import CacheInfo, autocast_context, cached_latents
from wmvae.training.config import TrainConfig, lr_factor
from wmvae.training.data import TrainingData, open_training_data
from wmvae.training.report import CURVES_FILE, STRIP_FILE, MetricsLog, finite_or_none, plot_curves, save_strip
from wmvae.training.state import StageState, load_stage, read_run_info, save_stage, state_dir, write_run_info
from wmvae.training.windows import (
    EpisodeSplit,
    action_stats,
    batched,
    gather_rollouts,
    gather_windows,
    max_rollout_steps,
    split_episodes,
    step_actions,
    subsample,
    window_starts,
)
from wmvae.world_model import WorldModel, resolve_precision

log = logging.getLogger(__name__)

STAGES = ("transition", "vae", "decoder")
SUMMARY_FILE = "train_summary.json"
# Config fields the trainer fills in from the data and the encoder; the rest is the architecture.
DERIVED_FIELDS = (
    "scene",
    "action_dim",
    "latent_shape",
    "encoder_weights_source",
    "encoder_weights_sha256",
    "action_mean",
    "action_std",
    "action_low",
    "action_high",
    "novelty_train_mean",
    "data_sha256",
)
# Changing these on resume would change the split, and with it the action statistics.
RESUME_FIXED_TRAIN_FIELDS = ("seed", "val_fraction")
PLOT_EVERY_SECONDS = 60.0


@dataclass
class TrainResult:
    """What :func:`train` did."""

    run_dir: Path
    config: WorldModelConfig
    epochs_run: dict[str, list[int]]
    stage_seconds: dict[str, float]
    cache: CacheInfo
    novelty: dict[str, Any]
    final_metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    seconds: float = 0.0


def architecture(config: WorldModelConfig) -> dict[str, Any]:
    """The parts of ``config`` that fix the trained modules' shapes and meaning.

    The encoder's ``weights`` string is left out: its identity is compared by sha256 instead,
    so a moved weights file still resumes.
    """
    data = config.to_dict()
    for name in DERIVED_FIELDS + ("format_version",):
        data.pop(name, None)
    data["encoder"] = {k: v for k, v in data["encoder"].items() if k != "weights"}
    return data


def _diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}: {va!r} -> {vb!r}")
    return out


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _warn_if_oversubscribed() -> None:
    # Intra-op threads wait for each other at every op: when other processes hold the cores,
    # a multi-threaded step can take many times longer than a single-threaded one.
    cores = os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if torch.get_num_threads() > 1 and load > cores:
        log.warning(
            "load average %.1f on %d cores: %d torch threads will wait on each other; --threads 1 may train faster",
            load, cores, torch.get_num_threads(),
        )


def _stage_seed(seed: int, stage: str) -> int:
    # Each stage starts from its own seed, so a stage's result does not depend on how many
    # random numbers an earlier stage (or an earlier, interrupted run) drew.
    return (int(seed) * 1_000_003 + 7919 * (STAGES.index(stage) + 1)) % (2**63 - 1)


class _Run:
    """One invocation of :func:`train`: the data, the model and the shared bookkeeping."""

    def __init__(self, data: TrainingData, run_dir: Path, model: WorldModel, tc: TrainConfig, device: torch.device, precision: str):
        self.data = data
        self.run_dir = run_dir
        self.model = model
        self.tc = tc
        self.device = device
        self.precision = precision
        self.metrics = MetricsLog(run_dir)
        self.epochs_run: dict[str, list[int]] = {s: [] for s in STAGES}
        self.stage_seconds: dict[str, float] = {}

    def fit(
        self,
        stage: str,
        module: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        epochs: int,
        num_items: int,
        step: Callable[[torch.Tensor], dict[str, torch.Tensor]],
        validate: Callable[[], dict[str, Any]],
        on_start: Callable[[], None] | None = None,
    ) -> None:
        """Train ``module`` for epochs ``(done, epochs]`` on ``num_items`` shuffled items.

        ``step(indices)`` returns a dict of losses with ``"loss"`` to minimise; ``validate()``
        returns the epoch's validation metrics (run in eval mode, without gradients).
        ``on_start`` runs once when the stage starts from scratch (not on resume).
        """
        tc = self.tc
        shuffle = torch.Generator().manual_seed(_stage_seed(tc.seed, stage))
        for group in optimizer.param_groups:  # saved with the optimiser, so a resumed run keeps it
            group.setdefault("base_lr", group["lr"])
        state = load_stage(self.run_dir, stage)
        done = 0
        if state is not None:
            module.load_state_dict(state.module)
            optimizer.load_state_dict(state.optimizer)
            torch.set_rng_state(state.torch_rng)
            if state.cuda_rng is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state(state.cuda_rng, self.device)
            shuffle.set_state(state.shuffle_rng)
            done = state.epoch
        else:
            torch.manual_seed(_stage_seed(tc.seed, stage))
            if on_start is not None:
                on_start()
        self.metrics.truncate(stage, done)
        if done >= epochs:
            log.info("%s: %d epochs already trained (asked for %d); nothing to do", stage, done, epochs)
            module.eval()
            return
        if done:
            log.info("%s: resuming after epoch %d of %d", stage, done, epochs)
        steps_per_epoch = math.ceil(num_items / tc.batch_size)
        total_steps = epochs * steps_per_epoch
        step_index = done * steps_per_epoch
        bar = tqdm(
            total=(epochs - done) * steps_per_epoch,
            desc=f"{stage} epoch {done + 1}/{epochs}",
            unit="step",
            disable=not tc.progress,
            dynamic_ncols=True,
        )
        t_stage = last_plot = time.perf_counter()
        for epoch in range(done + 1, epochs + 1):
            bar.set_description(f"{stage} epoch {epoch}/{epochs}")
            module.train()
            t0 = time.perf_counter()
            sums: dict[str, float] = defaultdict(float)
            order = torch.randperm(num_items, generator=shuffle)
            for idx in order.split(tc.batch_size):
                factor = lr_factor(tc.lr_schedule, step_index, total_steps, tc.warmup_steps)
                for group in optimizer.param_groups:
                    group["lr"] = group["base_lr"] * factor
                step_index += 1
                with autocast_context(self.precision, self.device):
                    losses = step(idx)
                optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()
                if tc.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(module.parameters(), tc.grad_clip)
                optimizer.step()
                for key, value in losses.items():
                    sums[key] += float(value.detach()) * len(idx)
                bar.set_postfix(loss=f"{float(losses['loss'].detach()):.4g}")
                bar.update(1)
            train_seconds = time.perf_counter() - t0
            module.eval()
            with torch.no_grad(), autocast_context(self.precision, self.device):
                val = validate()
            record = {
                "stage": stage,
                "epoch": epoch,
                "steps": step_index,
                "lr": optimizer.param_groups[0]["lr"],
                **{f"train_{k}" if k != "loss" else "train_loss": v / num_items for k, v in sums.items()},
                **val,
                "train_seconds": round(train_seconds, 3),
                "epoch_seconds": round(time.perf_counter() - t0, 3),
                "samples_per_second": round(num_items / max(train_seconds, 1e-9), 2),
                "precision": self.precision,
            }
            self.metrics.append(record)
            save_part(self.model, self.run_dir, stage)
            save_stage(
                self.run_dir,
                stage,
                StageState(
                    epoch,
                    module.state_dict(),
                    optimizer.state_dict(),
                    torch.get_rng_state(),
                    shuffle.get_state(),
                    torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
                ),
            )
            self.epochs_run[stage].append(epoch)
            if time.perf_counter() - last_plot > PLOT_EVERY_SECONDS:
                # Drawing costs about a second: refresh the curves now and then during a long
                # stage; train() draws the final ones.
                plot_curves(self.metrics.records(), self.run_dir / CURVES_FILE)
                last_plot = time.perf_counter()
            bar.set_postfix(loss=f"{record['train_loss']:.4g}", val=_short(val))
        bar.close()
        self.stage_seconds[stage] = round(time.perf_counter() - t_stage, 2)
        module.eval()


def _short(val: dict[str, Any]) -> str:
    for key, value in val.items():
        if isinstance(value, float):
            return f"{key}={value:.4g}"
    return ""


def _check_resume(run_dir: Path, data: TrainingData, config: WorldModelConfig, tc: TrainConfig) -> dict[str, Any] | None:
    """Refuse to continue a run on another data set, architecture or split."""
    info = read_run_info(run_dir)
    if info is None:
        if (run_dir / CONFIG_FILE).is_file():
            raise ValueError(
                f"{run_dir} holds a checkpoint that was not written by 'wmvae train' (no training/run.json); "
                "choose another --out"
            )
        return None
    if not any((state_dir(run_dir) / f"{stage}.pt").is_file() for stage in STAGES):
        log.info("%s: no epoch finished yet; starting the run afresh", run_dir)
        return None
    started = f"run {run_dir} was started on {info.get('data_path')!r}"
    if info.get("scene") != data.scene:
        raise ValueError(
            f"data set {data.path} is from scene {data.scene!r}, but {started} (scene {info.get('scene')!r}); "
            "use the original data set or a new --out"
        )
    if info.get("data_sha256") != data.sha256:
        raise ValueError(
            f"data set {data.path} (content sha256 {data.sha256[:12]}) differs from the one {started} "
            f"(sha256 {str(info.get('data_sha256'))[:12]}); use the original data set or a new --out"
        )
    changed = _diff(info.get("architecture", {}), architecture(config))
    if changed:
        raise ValueError(f"{run_dir}: the world-model config differs from the run's ({'; '.join(changed)}); use a new --out")
    old_train = info.get("train", {})
    for name in RESUME_FIXED_TRAIN_FIELDS:
        if name in old_train and old_train[name] != getattr(tc, name):
            raise ValueError(f"{run_dir}: {name} was {old_train[name]!r} when the run started, now {getattr(tc, name)!r}; use a new --out")
    others = [d for d in _diff(old_train, tc.to_dict()) if not d.split(":")[0].endswith("epochs")]
    if others:
        log.warning("resuming %s with changed training settings: %s", run_dir, "; ".join(others))
    return info


def train(
    data_path: str | Path,
    run_dir: str | Path,
    config: WorldModelConfig,
    train_config: TrainConfig,
    *,
    preset: str = "",
    encoder: torch.nn.Module | None = None,
) -> TrainResult:
    """Train (or resume) a world model on ``data_path`` into ``run_dir``; see the module docstring.

    ``config`` gives the architecture (its scene, action_dim, action statistics and data hash
    are filled in from the data); ``encoder`` replaces the one the config names (tests).
    Raises FileNotFoundError / ValueError, naming the file, for a missing or malformed data
    set and for a data set other than the one the run was started on.
    """
    t_start = time.perf_counter()
    tc = train_config
    run_dir = Path(run_dir)
    if tc.threads:
        torch.set_num_threads(tc.threads)
    _warn_if_oversubscribed()
    device = resolve_device(tc.device)
    precision = str(resolve_precision(tc.precision, device, require_native=True)).removeprefix("torch.")
    with open_training_data(data_path) as data:
        # A deep copy with the data's scene and action size; from_dict re-validates it.
        config = WorldModelConfig.from_dict({**config.to_dict(), "scene": data.scene, "action_dim": int(data.actions.shape[-1])})
        try:
            window_starts(np.arange(1), data.num_frames, config.history, config.frameskip)
        except ValueError as exc:
            raise ValueError(f"data set {data.path}: {exc}") from None
        previous = _check_resume(run_dir, data, config, tc)

        torch.manual_seed(tc.seed)
        model = WorldModel.build(config, device=device, encoder=encoder)
        config = model.config
        if previous is not None and previous.get("encoder_weights_sha256") not in (None, config.encoder_weights_sha256):
            raise ValueError(
                f"{run_dir}: the encoder weights ({config.encoder_weights_source}) differ from the ones the run "
                f"was started with ({previous.get('encoder_weights_source')}); use a new --out"
            )
        if model.encoder_random_init:
            log.warning("training on a RANDOM-INIT encoder (%s): not a pretrained %s; recorded in the checkpoint", config.encoder_weights_source, config.encoder.name)

        frames = data.num_frames
        fit = max_rollout_steps(frames, config.history, config.frameskip)
        if tc.rollout_loss_steps > fit:  # refused before the latent cache is built
            raise ValueError(
                f"rollout_loss_steps={tc.rollout_loss_steps} needs episodes of more than {frames} frames "
                f"(at most {fit} model steps fit after {config.history} history frames)"
            )
        split = split_episodes(data.num_episodes, tc.val_fraction, tc.seed, groups=data.episode_groups)
        mean, std = action_stats(data.actions, split.train, config.frameskip)
        model.set_action_stats(mean.to(device), std.to(device))
        if data.action_low is not None and data.action_high is not None:
            model.set_action_bounds(list(data.action_low), list(data.action_high))
        config.data_sha256 = data.sha256

        run_dir.mkdir(parents=True, exist_ok=True)
        info = {
            "data_path": str(data.path),
            "data_sha256": data.sha256,
            "scene": data.scene,
            "preset": preset or (previous or {}).get("preset", ""),
            "architecture": architecture(config),
            "world_model": config.to_dict(),
            "train": tc.to_dict(),
            "encoder_weights_sha256": config.encoder_weights_sha256,
            "encoder_weights_source": config.encoder_weights_source,
            "split": {"train": split.train.tolist(), "val": split.val.tolist()},
            "novelty_train_mean": config.novelty_train_mean,
        }
        write_run_info(run_dir, info)

        latents, cache_info = cached_latents(
            model.encoder,
            data.images,
            data_sha256=data.sha256,
            cache_dir=tc.cache_dir or None,
            precision=tc.encode_precision,
            batch_size=tc.encode_batch_size,
            progress=tc.progress,
        )
        if tuple(latents.shape[2:]) != model.latent_shape or latents.shape[:2] != (data.num_episodes, frames):
            raise ValueError(f"cached latents {cache_info.path} have shape {tuple(latents.shape)}, not this data set's")
        latents = latents.to(device)
        acts = torch.as_tensor(step_actions(data.actions, config.frameskip), dtype=torch.float32, device=device)
        acts = model.normalize_actions(acts)  # (E, T-F, A)
        save_config(config, run_dir)

        run = _Run(data, run_dir, model, tc, device, precision)
        epochs = tc.stage_epochs
        _train_transition(run, latents, acts, split, epochs["transition"])
        _train_vae(run, latents, acts, split, epochs["vae"], info)
        images = _Targets(data, model)
        _train_decoder(run, latents, images, split, epochs["decoder"])
        save_config(config, run_dir)

        horizon = min(tc.rollout_horizon, max_rollout_steps(frames, config.history, config.frameskip))
        _write_strip(run, latents, acts, images, split, horizon)
        novelty = novelty_mod.novelty_report(run.model, run.tc, run.data, run.run_dir, latents, acts, split)
        plot_curves(run.metrics.records(), run_dir / CURVES_FILE)

    final = {}
    for record in run.metrics.records():
        final[record["stage"]] = record
    result = TrainResult(
        run_dir=run_dir,
        config=config,
        epochs_run=run.epochs_run,
        stage_seconds=run.stage_seconds,
        cache=cache_info,
        novelty=novelty,
        final_metrics=final,
        seconds=round(time.perf_counter() - t_start, 2),
    )
    _write_summary(result, tc, precision, device)
    return result


def _train_transition(run: _Run, latents: torch.Tensor, acts: torch.Tensor, split: EpisodeSplit, epochs: int) -> None:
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
        return {
            "val_one_step_mse": float(one),
            "val_rollout_mse": [round(float(v), 6) for v in roll],
            "val_rollout_mse_last": float(roll[-1]),
        }

    optimizer = torch.optim.AdamW(transition.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    epochs = tc.transition_epochs(math.ceil(len(train_idx) / tc.batch_size)) if tc.steps else epochs
    run.fit("transition", transition, optimizer, epochs, len(train_idx), step, validate)


@torch.no_grad()
def _predicted_latents(model: WorldModel, latents: torch.Tensor, acts: torch.Tensor, episodes: np.ndarray, count: int, horizon: int, seed: int) -> torch.Tensor:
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


def _train_vae(run: _Run, latents: torch.Tensor, acts: torch.Tensor, split: EpisodeSplit, epochs: int, info: dict[str, Any]) -> None:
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
        predicted = _predicted_latents(model, latents, acts, split.train, len(encoded_z), tc.rollout_horizon, _stage_seed(tc.seed, "vae"))
        train_z = torch.cat([encoded_z, predicted])

    def step(idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return vae.loss(train_z[idx.to(train_z.device)])

    def validate() -> dict[str, Any]:
        recon = batched(lambda s: vae.loss(val_z[s])["recon"].reshape(1).float(), len(val_z)).mean()
        score = batched(lambda s: vae.score(val_z[s]).float(), len(val_z)).mean()
        return {"val_recon": float(recon), "val_score": float(score)}

    optimizer = torch.optim.Adam(vae.parameters(), lr=tc.vae_lr)
    run.fit("vae", vae, optimizer, epochs, len(train_z), step, validate, on_start=lambda: vae.set_input_stats(train_z))
    with torch.no_grad():  # on the encoded frames, whatever the targets: the scale of a real state
        train_score = batched(lambda s: vae.score(encoded_z[s]).float(), len(encoded_z)).mean()
    model.config.novelty_train_mean = float(train_score)
    info["novelty_train_mean"] = model.config.novelty_train_mean
    write_run_info(run.run_dir, info)
    save_config(model.config, run.run_dir)


class _Targets:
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


def _normalise(images_u8: torch.Tensor, device: torch.device) -> torch.Tensor:
    """uint8 (B, 3, S, S) -> float (B, 3, S, S) with mean 0.5 and std 0.5 (DINO-WM's normalisation)."""
    return (images_u8.to(device, torch.float32) / 255.0 - 0.5) / 0.5


def transition_loss(transition: torch.nn.Module, z: torch.Tensor, actions: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """One-step teacher forcing: z (B, H, N, D), normalised actions (B, H, A), targets (B, H, N, D).

    The predictor's output is already cut to the D visual channels (the action channels are
    not predicted); the target is detached, as the encoder is frozen.
    """
    return F.mse_loss(transition(z, actions).float(), target.detach().float())


def rollout_loss(
    transition: torch.nn.Module, z_history: torch.Tensor, past_actions: torch.Tensor, actions: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Open-loop K-step loss: history (B, H, N, D), past actions (B, H-1, A), actions (B, K, A),
    targets (B, K, N, D). Gradients flow through the fed-back predictions, so the model learns
    to correct the drift of its own rollouts, which is what the planner scores."""
    return F.mse_loss(transition.rollout(z_history, actions, past_actions).float(), target.detach().float())


def decoder_loss(decoder: torch.nn.Module, z: torch.Tensor, images_u8: torch.Tensor) -> torch.Tensor:
    """Pixel MSE of decoding detached latents (B, N, D) against uint8 frames (B, 3, S, S)."""
    target = _normalise(images_u8, z.device)
    return F.mse_loss(decoder(z.detach()).float(), target)


def _train_decoder(run: _Run, latents: torch.Tensor, targets: _Targets, split: EpisodeSplit, epochs: int) -> None:
    model, tc, device = run.model, run.tc, run.device
    n, d = model.latent_shape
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
        mse = batched(lambda s: (decoder(val_z[s]).float() - _normalise(val_x[s], device)).pow(2).mean(dim=(1, 2, 3)), len(val_z))
        return {"val_pixel_mse": float(mse.mean())}

    optimizer = torch.optim.Adam(decoder.parameters(), lr=tc.decoder_lr)
    run.fit("decoder", decoder, optimizer, epochs, len(train_z), step, validate)


@torch.no_grad()
def _write_strip(run: _Run, latents: torch.Tensor, acts: torch.Tensor, targets: _Targets, split: EpisodeSplit, horizon: int) -> None:
    """Decoded true latents and, under them, the decoded open-loop rollout of the first validation episode."""
    model, cfg = run.model, run.model.config
    h, f = cfg.history, cfg.frameskip
    e = int(split.val[0])
    index = np.array([[e, 0]])
    zh, past, a, _ = gather_rollouts(latents, acts, index, h, f, horizon)
    pred = model.rollout(zh, a, past)[0]  # (K, N, D)
    t = np.arange(h + horizon) * f
    true_z = latents[e, torch.as_tensor(t, device=latents.device)]
    decoded_true = model.decode(true_z).cpu().numpy()
    decoded_pred = model.decode(pred).cpu().numpy()
    frames = targets.episode(e)[torch.as_tensor(t)].permute(0, 2, 3, 1).numpy()
    save_strip(
        frames,
        decoded_true,
        decoded_pred,
        run.run_dir / STRIP_FILE,
        history=h,
        title=f"validation episode {e}: open-loop rollout of {horizon} model steps (frameskip {f})",
    )


def _write_summary(result: TrainResult, tc: TrainConfig, precision: str, device: torch.device) -> None:
    """train_summary.json: the latest results, and one entry per invocation (a resumed run's
    earlier invocations keep their wall times there)."""
    path = result.run_dir / SUMMARY_FILE
    invocations: list[dict[str, Any]] = []
    if path.is_file():
        try:
            invocations = list(json.loads(path.read_text()).get("invocations", []))
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            invocations = []
    invocations.append(
        {
            "seconds": result.seconds,
            "stage_seconds": result.stage_seconds,
            "epochs_run": {stage: [min(e), max(e)] if e else [] for stage, e in result.epochs_run.items()},
            "device": str(device),
            "precision": precision,
            "threads": torch.get_num_threads(),
            "load_average": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
            "cache_hit": result.cache.hit,
            "encode_seconds": result.cache.encode_seconds,
        }
    )
    summary = {
        "seconds": result.seconds,
        "stage_seconds": result.stage_seconds,
        "epochs_run": result.epochs_run,
        "device": str(device),
        "precision": precision,
        "threads": torch.get_num_threads(),
        "cache": dataclasses.asdict(result.cache),
        "auroc": result.novelty.get("auroc", {}),
        "novelty_train_mean": result.config.novelty_train_mean,
        "final_metrics": result.final_metrics,
        "train_config": tc.to_dict(),
        "invocations": invocations,
    }
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=finite_or_none))
    os.replace(tmp, path)
