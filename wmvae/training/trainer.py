"""Training of the world model in three stages on one data set, resumable by epoch.

1. ``transition``: the ViT predictor with its action encoder, one-step teacher forcing on
   windows of H model steps, MSE on the visual channels against detached targets (DINO-WM),
   AdamW.
2. ``vae``: the novelty VAE on the training latents (reconstruction MSE + beta * KL), after
   standardising its input with their per-channel statistics. ``novelty_train_mean`` is its
   mean score on those latents.
3. ``decoder``: the visualisation decoder on detached latents against the frames resized to
   the encoder's image size and normalised (mean 0.5, std 0.5), Adam.

The stages are in :mod:`wmvae.training.stages`, their losses in :mod:`wmvae.training.losses`,
the epoch loop they share in :mod:`wmvae.training.fit`, and the resume checks in
:mod:`wmvae.training.resume`. The encoder is frozen: its latents come from
:mod:`wmvae.training.cache`, computed once per data set and encoder. Each stage writes its checkpoint part (:func:`wmvae.checkpoint.save_part`)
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
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wmvae.checkpoint import save_config
from wmvae.config import WorldModelConfig
from wmvae.training import novelty as novelty_mod
from wmvae.training.cache import CacheInfo, cached_latents
from wmvae.training.config import TrainConfig
from wmvae.training.data import TrainingData, open_training_data
from wmvae.training.fit import TrainingRun
from wmvae.training.report import CURVES_FILE, STRIP_FILE, finite_or_none, plot_curves, save_strip
from wmvae.training.finetune import init_from_run
from wmvae.training.resume import architecture, check_resume
from wmvae.training.stages import Targets, train_decoder, train_transition, train_vae
from wmvae.training.state import write_run_info
from wmvae.training.windows import EpisodeSplit, action_stats, gather_rollouts, max_rollout_steps, split_episodes, step_actions, window_starts
from wmvae.world_model import WorldModel, resolve_precision

log = logging.getLogger(__name__)

SUMMARY_FILE = "train_summary.json"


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
        model, split, info = _prepare(data, run_dir, config, tc, device, preset=preset, encoder=encoder)
        config = model.config
        latents, acts, cache_info = _latents_and_actions(model, data, tc, device)
        save_config(config, run_dir)

        run = TrainingRun(data, run_dir, model, tc, device, precision)
        epochs = tc.stage_epochs
        train_transition(run, latents, acts, split, epochs["transition"])
        train_vae(run, latents, acts, split, epochs["vae"], info)
        images = Targets(data, model)
        train_decoder(run, latents, images, split, epochs["decoder"])
        save_config(config, run_dir)

        horizon = min(tc.rollout_horizon, max_rollout_steps(data.num_frames, config.history, config.frameskip))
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


def _prepare(
    data: TrainingData,
    run_dir: Path,
    config: WorldModelConfig,
    tc: TrainConfig,
    device: torch.device,
    *,
    preset: str,
    encoder: torch.nn.Module | None,
) -> tuple[WorldModel, EpisodeSplit, dict[str, Any]]:
    """Check the data and the run against each other, build the model with the data's scene,
    action size, statistics and bounds, and write the run's identity (training/run.json)."""
    # A deep copy with the data's scene and action size; from_dict re-validates it.
    config = WorldModelConfig.from_dict({**config.to_dict(), "scene": data.scene, "action_dim": int(data.actions.shape[-1])})
    try:
        window_starts(np.arange(1), data.num_frames, config.history, config.frameskip)
    except ValueError as exc:
        raise ValueError(f"data set {data.path}: {exc}") from None
    previous = check_resume(run_dir, data, config, tc)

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

    fit = max_rollout_steps(data.num_frames, config.history, config.frameskip)
    if tc.rollout_loss_steps > fit:  # refused before the latent cache is built
        raise ValueError(
            f"rollout_loss_steps={tc.rollout_loss_steps} needs episodes of more than {data.num_frames} frames "
            f"(at most {fit} model steps fit after {config.history} history frames)"
        )
    split = split_episodes(data.num_episodes, tc.val_fraction, tc.seed, groups=data.episode_groups)
    if tc.init_from:
        init_from_run(model, tc.init_from)  # its weights and its action statistics
    else:
        mean, std = action_stats(data.actions, split.train, config.frameskip)
        model.set_action_stats(mean.to(device), std.to(device))
    if data.action_low is not None and data.action_high is not None:
        model.set_action_bounds(list(data.action_low), list(data.action_high))
    config.data_sha256 = data.sha256

    run_dir.mkdir(parents=True, exist_ok=True)
    info = _run_info(data, config, tc, split, preset or (previous or {}).get("preset", ""))
    write_run_info(run_dir, info)
    return model, split, info


def _run_info(data: TrainingData, config: WorldModelConfig, tc: TrainConfig, split: EpisodeSplit, preset: str) -> dict[str, Any]:
    """The run's identity, training/run.json: what it was trained on, how, and its episode split."""
    return {
        "data_path": str(data.path),
        "data_sha256": data.sha256,
        "scene": data.scene,
        "preset": preset,
        "architecture": architecture(config),
        "world_model": config.to_dict(),
        "train": tc.to_dict(),
        "encoder_weights_sha256": config.encoder_weights_sha256,
        "encoder_weights_source": config.encoder_weights_source,
        "split": {"train": split.train.tolist(), "val": split.val.tolist()},
        "novelty_train_mean": config.novelty_train_mean,
        "dropout_train_mean": config.dropout_train_mean,
    }


def _latents_and_actions(model: WorldModel, data: TrainingData, tc: TrainConfig, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, CacheInfo]:
    """The frozen encoder's latents (E, T, N, D) of every frame, from the cache or encoded now,
    and the normalised model-step actions (E, T - F, A)."""
    latents, cache_info = cached_latents(
        model.encoder,
        data.images,
        data_sha256=data.sha256,
        cache_dir=tc.cache_dir or None,
        precision=tc.encode_precision,
        batch_size=tc.encode_batch_size,
        progress=tc.progress,
    )
    if tuple(latents.shape[2:]) != model.latent_shape or latents.shape[:2] != (data.num_episodes, data.num_frames):
        raise ValueError(f"cached latents {cache_info.path} have shape {tuple(latents.shape)}, not this data set's")
    latents = latents.to(device)
    acts = torch.as_tensor(step_actions(data.actions, model.config.frameskip), dtype=torch.float32, device=device)
    return latents, model.normalize_actions(acts), cache_info


@torch.no_grad()
def _write_strip(run: TrainingRun, latents: torch.Tensor, acts: torch.Tensor, targets: Targets, split: EpisodeSplit, horizon: int) -> None:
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
        "dropout_train_mean": result.config.dropout_train_mean,
        "final_metrics": result.final_metrics,
        "train_config": tc.to_dict(),
        "invocations": invocations,
    }
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=finite_or_none))
    os.replace(tmp, path)
