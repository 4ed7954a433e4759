"""The epoch loop every training stage shares: shuffling, the learning-rate schedule, mixed
precision, gradient clipping, a moving average of the weights, validation, metrics, and the
checkpoint and resumable state written after every epoch (so a killed run continues from its
last finished epoch)."""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
from torch.optim.swa_utils import AveragedModel
from tqdm.auto import tqdm

from wmvae.checkpoint import save_part
from wmvae.training.cache import autocast_context
from wmvae.training.config import TrainConfig, lr_factor
from wmvae.training.data import TrainingData
from wmvae.training.report import CURVES_FILE, MetricsLog, plot_curves
from wmvae.training.state import STAGES, StageState, load_stage, save_stage
from wmvae.world_model import WorldModel

log = logging.getLogger(__name__)

PLOT_EVERY_SECONDS = 60.0

Step = Callable[[torch.Tensor], dict[str, torch.Tensor]]
"""A training step: item indices (B,) -> losses, with ``"loss"`` the one to minimise."""


def stage_seed(seed: int, stage: str) -> int:
    """The seed of one stage."""
    # Each stage starts from its own seed, so a stage's result does not depend on how many
    # random numbers an earlier stage (or an earlier, interrupted run) drew.
    return (int(seed) * 1_000_003 + 7919 * (STAGES.index(stage) + 1)) % (2**63 - 1)


def moving_average(module: torch.nn.Module, decay: float) -> AveragedModel:
    """An exponential moving average of ``module``'s parameters, updated in place by
    ``update_parameters(module)``. After n updates the new weights count 1 - d with
    d = min(decay, (1 + n) / (10 + n)), so the first updates do not stay tied to the
    initialisation (the ramp of TensorFlow's ExponentialMovingAverage)."""

    def update(averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor) -> None:
        n = float(num_averaged)
        weight = 1.0 - min(decay, (1.0 + n) / (10.0 + n))
        for mean, value in zip(averaged, current, strict=True):
            mean.lerp_(value, weight)

    return AveragedModel(module, multi_avg_fn=update)


def _copy_parameters(source: torch.nn.Module, target: torch.nn.Module) -> None:
    with torch.no_grad():
        for p_target, p_source in zip(target.parameters(), source.parameters(), strict=True):
            p_target.copy_(p_source)


@contextmanager
def holding_average(module: torch.nn.Module, averaged: AveragedModel | None) -> Iterator[dict[str, torch.Tensor] | None]:
    """Inside, ``module`` holds the averaged weights (for validation and the checkpoint); it gets
    its own back on exit. Yields a copy of its own state (None without an average)."""
    if averaged is None:
        yield None
        return
    own = {k: v.detach().clone() for k, v in module.state_dict().items()}
    _copy_parameters(averaged.module, module)
    try:
        yield own
    finally:
        module.load_state_dict(own)


class TrainingRun:
    """One invocation of :func:`wmvae.training.trainer.train`: the data, the model and the
    shared bookkeeping (metrics, epochs run, seconds per stage)."""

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
        step: Step,
        validate: Callable[[], dict[str, Any]],
        on_start: Callable[[], None] | None = None,
        ema_decay: float = 0.0,
    ) -> None:
        """Train ``module`` for epochs ``(done, epochs]`` on ``num_items`` shuffled items.

        ``step(indices)`` returns a dict of losses with ``"loss"`` to minimise; ``validate()``
        returns the epoch's validation metrics (run in eval mode, without gradients).
        ``on_start`` runs once when the stage starts from scratch (not on resume). With
        ``ema_decay`` > 0 a moving average of the weights (:func:`moving_average`) is what is
        validated, checkpointed and left in ``module`` at the end; training goes on from the
        module's own weights, which the resumable state keeps beside the average.
        """
        shuffle = torch.Generator().manual_seed(stage_seed(self.tc.seed, stage))
        for group in optimizer.param_groups:  # saved with the optimiser, so a resumed run keeps it
            group.setdefault("base_lr", group["lr"])
        done, saved_average = self._resume(stage, module, optimizer, shuffle, on_start)
        averaged = moving_average(module, ema_decay) if ema_decay > 0 else None
        if averaged is not None and saved_average is not None:
            averaged.load_state_dict(saved_average)
        self.metrics.truncate(stage, done)
        if done >= epochs:
            log.info("%s: %d epochs already trained (asked for %d); nothing to do", stage, done, epochs)
            if averaged is not None and saved_average is not None:
                _copy_parameters(averaged.module, module)
            module.eval()
            return
        if done:
            log.info("%s: resuming after epoch %d of %d", stage, done, epochs)
        steps_per_epoch = math.ceil(num_items / self.tc.batch_size)
        total_steps = epochs * steps_per_epoch
        step_index = done * steps_per_epoch
        bar = tqdm(total=(epochs - done) * steps_per_epoch, desc=f"{stage} epoch {done + 1}/{epochs}", unit="step",
                   disable=not self.tc.progress, dynamic_ncols=True)
        t_stage = last_plot = time.perf_counter()
        for epoch in range(done + 1, epochs + 1):
            bar.set_description(f"{stage} epoch {epoch}/{epochs}")
            t0 = time.perf_counter()
            sums, step_index = self._train_epoch(module, optimizer, step, num_items, shuffle, (step_index, total_steps), bar, averaged)
            train_seconds = time.perf_counter() - t0
            module.eval()
            with holding_average(module, averaged) as own_state:
                with torch.no_grad(), autocast_context(self.precision, self.device):
                    val = validate()
                record = {
                    "stage": stage, "epoch": epoch, "steps": step_index, "lr": optimizer.param_groups[0]["lr"],
                    **{f"train_{k}" if k != "loss" else "train_loss": v / num_items for k, v in sums.items()},
                    **val, **self._timing_fields(num_items, train_seconds, time.perf_counter() - t0),
                }
                self._save_epoch(stage, epoch, module, optimizer, shuffle, record, own_state, averaged)
            if time.perf_counter() - last_plot > PLOT_EVERY_SECONDS:
                # Drawing costs about a second: refresh the curves now and then during a long
                # stage; train() draws the final ones.
                plot_curves(self.metrics.records(), self.run_dir / CURVES_FILE)
                last_plot = time.perf_counter()
            bar.set_postfix(loss=f"{record['train_loss']:.4g}", val=_first_number(val))
        bar.close()
        self.stage_seconds[stage] = round(time.perf_counter() - t_stage, 2)
        if averaged is not None:
            _copy_parameters(averaged.module, module)
        module.eval()

    def _timing_fields(self, num_items: int, train_seconds: float, epoch_seconds: float) -> dict[str, Any]:
        return {
            "train_seconds": round(train_seconds, 3),
            "epoch_seconds": round(epoch_seconds, 3),
            "samples_per_second": round(num_items / max(train_seconds, 1e-9), 2),
            "precision": self.precision,
        }

    def _resume(
        self, stage: str, module: torch.nn.Module, optimizer: torch.optim.Optimizer, shuffle: torch.Generator, on_start: Callable[[], None] | None
    ) -> tuple[int, dict[str, torch.Tensor] | None]:
        """Restore the stage's last finished epoch (module, optimiser, RNGs) and return its
        number with the saved moving average's state (None if it kept none), or seed a fresh
        stage and return (0, None)."""
        state = load_stage(self.run_dir, stage)
        if state is None:
            torch.manual_seed(stage_seed(self.tc.seed, stage))
            if on_start is not None:
                on_start()
            return 0, None
        module.load_state_dict(state.module)
        optimizer.load_state_dict(state.optimizer)
        torch.set_rng_state(state.torch_rng)
        if state.cuda_rng is not None and self.device.type == "cuda":
            torch.cuda.set_rng_state(state.cuda_rng, self.device)
        shuffle.set_state(state.shuffle_rng)
        return state.epoch, state.averaged

    def _train_epoch(
        self,
        module: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        step: Step,
        num_items: int,
        shuffle: torch.Generator,
        schedule: tuple[int, int],
        bar: Any,
        averaged: AveragedModel | None = None,
    ) -> tuple[dict[str, float], int]:
        """One pass over the items in a shuffled order; ``schedule`` is (optimiser steps so far,
        steps in all) for the learning-rate factor; ``averaged`` is updated after every step.
        Returns the item-weighted loss sums and the optimiser steps after the epoch."""
        tc = self.tc
        step_index, total_steps = schedule
        module.train()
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
            if averaged is not None:
                averaged.update_parameters(module)
            for key, value in losses.items():
                sums[key] += float(value.detach()) * len(idx)
            bar.set_postfix(loss=f"{float(losses['loss'].detach()):.4g}")
            bar.update(1)
        return sums, step_index

    def _save_epoch(
        self,
        stage: str,
        epoch: int,
        module: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        shuffle: torch.Generator,
        record: dict[str, Any],
        own_state: dict[str, torch.Tensor] | None = None,
        averaged: AveragedModel | None = None,
    ) -> None:
        """The epoch's metrics, the checkpoint part (of the weights ``module`` holds now) and the
        state to resume from (``own_state``, the weights training goes on from, where they differ,
        and the moving average's state)."""
        self.metrics.append(record)
        save_part(self.model, self.run_dir, stage)
        cuda_rng = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        state = StageState(
            epoch, own_state if own_state is not None else module.state_dict(), optimizer.state_dict(), torch.get_rng_state(),
            shuffle.get_state(), cuda_rng, averaged.state_dict() if averaged is not None else None,
        )
        save_stage(self.run_dir, stage, state)
        self.epochs_run[stage].append(epoch)


def _first_number(val: dict[str, Any]) -> str:
    """'name=value' of the first float metric, for the progress bar."""
    for key, value in val.items():
        if isinstance(value, float):
            return f"{key}={value:.4g}"
    return ""
