"""Training hyperparameters: :class:`TrainConfig` and the per-preset schedules.

The world model's sizes are in :mod:`wmvae.presets`; how long and how fast each stage
trains is here. Every field's ``help`` is its documentation and its ``wmvae train`` option
(``epochs`` -> ``--epochs``). Defaults follow DINO-WM where it has one (AdamW 5e-4 for the
predictor and action encoder, Adam 3e-4 for the decoder, batch 32, 100 epochs, 90/10 split).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from wmvae.config import PRECISIONS, doc

LR_SCHEDULES = ("constant", "cosine")
VAE_TARGETS = ("encoded", "encoded+predicted")


def lr_factor(schedule: str, step: int, total_steps: int, warmup_steps: int) -> float:
    """Multiplier of the base learning rate at optimiser step ``step`` (0-based) of ``total_steps``."""
    if schedule == "constant":
        return 1.0
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    floor = 0.01
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class TrainConfig:
    """How the three stages (transition model, novelty VAE, decoder) are trained."""

    seed: int = doc("seed of the split, the initialisation, the batch order and dropout", 0)
    epochs: int = doc("epochs of the transition model (ViT predictor + action encoder)", 100)
    steps: int = doc(
        "optimiser steps of the transition model; when set it decides the epochs, ceil(steps / steps per "
        "epoch), so that a schedule trains as long on 100 episodes as on 1,000 (0: --epochs decides)",
        0,
    )
    vae_epochs: int = doc("epochs of the novelty VAE (0: same as --epochs)", 0)
    decoder_epochs: int = doc("epochs of the visualisation decoder (0: same as --epochs)", 0)
    vae_max_steps: int = doc(
        "at most this many optimiser steps of the novelty VAE: fewer epochs where the data set is large "
        "(0: the epochs alone decide)",
        0,
    )
    decoder_max_steps: int = doc("at most this many optimiser steps of the decoder (0: the epochs alone decide)", 0)
    batch_size: int = doc("samples per optimisation step, in every stage", 32)
    lr: float = doc("AdamW learning rate of the predictor and action encoder (DINO-WM: 5e-4)", 5e-4)
    weight_decay: float = doc("AdamW weight decay of the predictor (PyTorch's default, as DINO-WM)", 0.01)
    vae_lr: float = doc("Adam learning rate of the novelty VAE", 1e-3)
    vae_targets: str = doc(
        "what the novelty VAE learns to reconstruct: 'encoded' (the paper: encoded training frames) or "
        "'encoded+predicted' (those and as many of the world model's own open-loop predictions, steps "
        "1..rollout_horizon, from training windows under their recorded actions)",
        "encoded",
    )
    decoder_lr: float = doc("Adam learning rate of the decoder (DINO-WM: 3e-4)", 3e-4)
    lr_schedule: str = doc(
        "learning-rate schedule of every stage: constant (DINO-WM) or cosine (linear warm-up, then cosine "
        "decay to a hundredth of the rate by the stage's last step)",
        "constant",
    )
    warmup_steps: int = doc("optimiser steps of linear warm-up with lr_schedule=cosine", 100)
    grad_clip: float = doc("clip the gradient norm of every step to this (0: no clipping, as DINO-WM)", 0.0)
    ema_decay: float = doc(
        "decay of an exponential moving average of the transition model's weights, updated after every optimiser "
        "step; validation, the checkpoint and the later stages use the average (0: off, the last weights; e.g. "
        "0.995). The decay ramps up as (1 + n) / (10 + n) over the first n updates",
        0.0,
    )
    val_fraction: float = doc("fraction of episodes held out for validation (at least one episode)", 0.1)
    rollout_horizon: int = doc("model steps of the open-loop validation rollout (cut to what the episodes allow)", 5)
    rollout_loss_steps: int = doc(
        "K: model steps of the transition loss. 1 is DINO-WM's one-step teacher forcing; K > 1 rolls the "
        "predictor out open-loop for K steps from the true history (each step from its own previous "
        "prediction, as the planner does) and averages the MSE over the K steps",
        1,
    )
    precision: str = doc(
        "matmul precision of training: float32, bfloat16 (autocast; on a CPU only with AMX/avx512_bf16), "
        "or auto (bfloat16 where the device runs it natively, else float32)",
        "float32",
    )
    encode_precision: str = doc(
        "precision of encoding the latent cache: float32, bfloat16 or auto (bfloat16 on AMX/avx512_bf16 CPUs "
        "if a sample of latents differs from float32 by < 1e-2 relative, else float32)",
        "auto",
    )
    encode_batch_size: int = doc("images per encoder call when the latent cache is built", 32)
    device: str = doc("torch device to train on: cpu, cuda, cuda:N, or auto (cuda when available)", "auto")
    val_rollouts: int = doc("validation windows of the open-loop rollout metric (evenly spaced)", 128)
    init_from: str = doc(
        "a trained run directory whose transition model, VAE and decoder start this run (fine-tuning, e.g. on data "
        "with the planner's own episodes added); same architecture and encoder weights; its action normalisation "
        "is kept (empty: a fresh initialisation)",
        "",
    )
    cache_dir: str = doc("latent cache directory (empty: $WMVAE_CACHE, else ~/.cache/wmvae/latents)", "")
    threads: int = doc("torch intra-op threads (0: torch's default)", 0)
    progress: bool = doc("show tqdm progress bars", True)
    novelty_ood_low: float = doc("smallest |normalised action| per dimension of the out-of-distribution probe", 5.0)
    novelty_ood_high: float = doc("largest |normalised action| per dimension of the out-of-distribution probe", 10.0)
    novelty_samples: int = doc("at most this many latents per group in the novelty report", 256)
    novelty_other_data: str = doc(
        "HDF5 data set of another scene for the novelty report's other-scene group, e.g. made with "
        "'wmvae collect --scene rope --episodes 8 --frames 2' (empty: synthetic images derived from "
        "the validation frames: colour-inverted, patch-shuffled and noise)",
        "",
    )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        """The config recorded in a run directory; fields that were since retired are dropped
        (and refused where they were set, with what replaces them)."""
        values = dict(values)
        if values.pop("novelty_other_scene", ""):
            raise ValueError(
                "this run was trained with novelty_other_scene, which training no longer renders itself: collect "
                "frames of that scene ('wmvae collect --scene NAME --episodes 8 --frames 2 --out F.h5') and pass "
                "--novelty-other-data F.h5"
            )
        values.pop("novelty_scene_frames", None)
        return cls(**values)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "rollout_horizon", "rollout_loss_steps", "encode_batch_size", "novelty_samples", "val_rollouts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        for name in ("vae_epochs", "decoder_epochs", "threads", "warmup_steps", "steps", "vae_max_steps", "decoder_max_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "vae_lr", "decoder_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("weight_decay and grad_clip must be non-negative")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("precision", "encode_precision"):
            if getattr(self, name) not in PRECISIONS:
                raise ValueError(f"{name} must be one of {PRECISIONS}, got {getattr(self, name)!r}")
        if self.vae_targets not in VAE_TARGETS:
            raise ValueError(f"vae_targets must be one of {', '.join(VAE_TARGETS)}, got {self.vae_targets!r}")
        if not 0 < self.novelty_ood_low <= self.novelty_ood_high:
            raise ValueError("need 0 < novelty_ood_low <= novelty_ood_high")

    def transition_epochs(self, steps_per_epoch: int) -> int:
        """Epochs of the transition model: ``epochs``, or those that make ``steps`` when it is set."""
        return math.ceil(self.steps / steps_per_epoch) if self.steps else self.epochs

    def capped_epochs(self, stage: str, epochs: int, items: int) -> int:
        """``epochs`` of the ``vae`` or ``decoder`` stage on ``items`` samples an epoch, or fewer
        where its ``*_max_steps`` comes first (the epoch that crosses it is run whole)."""
        cap = {"vae": self.vae_max_steps, "decoder": self.decoder_max_steps}[stage]
        if not cap:
            return epochs
        return max(1, min(epochs, math.ceil(cap / math.ceil(items / self.batch_size))))

    @property
    def stage_epochs(self) -> dict[str, int]:
        """Epochs of each stage, keyed by checkpoint part."""
        return {
            "transition": self.epochs,
            "vae": self.vae_epochs or self.epochs,
            "decoder": self.decoder_epochs or self.epochs,
        }

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# Per-preset schedules: overrides of the TrainConfig defaults (which are DINO-WM's).
TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    # Seconds on the tiny synthetic data of the tests.
    "tiny": dict(epochs=2, batch_size=8, rollout_horizon=3, novelty_samples=64, encode_batch_size=16, lr=1e-3),
    # The paper's Granular size (100 x 20) in under 20 minutes on 2 CPU cores (see
    # benchmarks/bench_training.py). bfloat16 autocast where the CPU has it: in CPU time a
    # transition step is ~1.6x faster, the VAE's ~2x, and the losses after the same steps match
    # float32's to 0.1 % (transition, decoder) and 2 % (VAE). Fewer rollout windows keep
    # validation under a tenth of an epoch.
    # The transition model: 1,080 optimiser steps (20 epochs at Granular 100 x 20), a cosine
    # schedule from 4x DINO-WM's rate. On the paper's Granular data the held-out loss flattens
    # by then at 5e-4, and 2e-3 ends lower; five times the steps overfit (docs/world-model.md).
    # Rope trains at half that rate (SCENE_TRAIN_PRESETS below).
    # Counted in steps, not epochs, so that Cloth's 100 x 5 (12 steps an epoch) is not
    # undertrained and Rope's 1,000 x 20 (594 an epoch) fits the 2 cores' half hour.
    # The VAE and the decoder count epochs up to a step cap: the caps are what 40 and 30 epochs
    # are on Rope 200 x 20 (113 steps an epoch), so no smaller data set trains them less, and
    # Rope's 1,000 x 20 trains them 8 and 7 epochs rather than 40 and 30 (on 200 x 20 the two took
    # 10 min on 2 cores, so uncapped they would take five times that).
    "cpu": dict(
        epochs=20, steps=1080, vae_epochs=40, decoder_epochs=30, vae_max_steps=4500, decoder_max_steps=3400,
        batch_size=32, precision="auto", val_rollouts=64,
        lr_schedule="cosine", warmup_steps=100, lr=2e-3,
    ),
    # The cpu sizes with DINO-WM's architecture and schedule (constant rate), for comparison.
    "cpu-dinowm": dict(epochs=20, vae_epochs=40, decoder_epochs=30, batch_size=32, precision="auto", val_rollouts=64),
    # DINO-WM's schedule, for a GPU.
    "paper": dict(epochs=100, batch_size=32),
}
# The ResNet-18 ablation trains like the cpu preset.
TRAIN_PRESETS["cpu-resnet"] = dict(TRAIN_PRESETS["cpu"])

# Where one scene needs another schedule than its preset's, measured on that scene: on Rope,
# whose latents change least from frame to frame, the cpu preset's 2e-3 left the predictor at
# copying the last latent for 4-11 epochs on 3 of 3 seeds, and 1e-3 trained on all 3
# (docs/world-model.md section 29); Cloth and Granular keep 2e-3, which suits them better.
SCENE_TRAIN_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {"rope": dict(lr=1e-3)},
}
# The ResNet-18 ablation takes the cpu preset's schedule whole, its per-scene rates included:
# the comparison is of backbones, not of schedules (not measured on ResNet latents themselves).
SCENE_TRAIN_PRESETS["cpu-resnet"] = SCENE_TRAIN_PRESETS["cpu"]


def train_preset(name: str, scene: str | None = None) -> TrainConfig:
    """The training schedule of preset ``name`` (tiny, cpu or paper), with the changes measured
    for ``scene`` (:data:`SCENE_TRAIN_PRESETS`) where it is given."""
    try:
        overrides = dict(TRAIN_PRESETS[name])
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(TRAIN_PRESETS)}") from None
    overrides.update(SCENE_TRAIN_PRESETS.get(name, {}).get(scene or "", {}))
    return TrainConfig(**overrides)
