"""Checkpoints: a directory of ``config.json`` plus one ``.safetensors`` file per trained module.

    RUN_DIR/
      config.json             WorldModelConfig.to_dict(): every hyperparameter, format version,
                              encoder name, weights source and sha256, latent shape, action stats
      transition.safetensors  action encoder + ViT predictor
      vae.safetensors         novelty detector
      decoder.safetensors     visualisation decoder

The encoder is frozen and never saved: it is rebuilt from its named source and checked
against the recorded sha256. Every ``.safetensors`` file carries the encoder hash and latent
shape in its metadata, so parts of different runs cannot be mixed silently. Loading is
weights-only (safetensors, no pickle).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from wmvae.config import CONFIG_FORMAT_VERSION, WorldModelConfig
from wmvae.world_model import WorldModel, encoder_from_config

log = logging.getLogger(__name__)

PARTS = ("transition", "vae", "decoder")
CONFIG_FILE = "config.json"


class CheckpointError(ValueError):
    """A checkpoint directory is missing, corrupt, or its parts do not fit together."""


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _part_metadata(config: WorldModelConfig, part: str) -> dict[str, str]:
    return {
        "part": part,
        "format_version": str(CONFIG_FORMAT_VERSION),
        "encoder_sha256": config.encoder_weights_sha256,
        "latent_shape": ",".join(str(v) for v in config.latent_shape),
        "scene": config.scene,
    }


def save_config(config: WorldModelConfig, run_dir: str | Path) -> None:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(run_dir / CONFIG_FILE, json.dumps(config.to_dict(), indent=2).encode())


def save_part(model: WorldModel, run_dir: str | Path, part: str) -> Path:
    """Write one trained module (``transition``, ``vae`` or ``decoder``) atomically."""
    if part not in PARTS:
        raise ValueError(f"unknown checkpoint part {part!r}; expected one of {PARTS}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    module: torch.nn.Module = getattr(model, part)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in module.state_dict().items()}
    path = run_dir / f"{part}.safetensors"
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=_part_metadata(model.config, part))
    os.replace(tmp, path)
    return path


def save_checkpoint(model: WorldModel, run_dir: str | Path, parts: tuple[str, ...] = PARTS) -> Path:
    """Write config.json and the given parts; returns the directory."""
    run_dir = Path(run_dir)
    for part in parts:
        save_part(model, run_dir, part)
    save_config(model.config, run_dir)
    return run_dir


def load_config(run_dir: str | Path) -> WorldModelConfig:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"checkpoint directory {str(run_dir)!r} does not exist")
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: not a checkpoint directory")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} must hold a JSON object")
    version = data.get("format_version")
    if version != CONFIG_FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {version!r} is not supported (expected {CONFIG_FORMAT_VERSION})")
    try:
        return WorldModelConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid config: {exc}") from exc


def _load_part(model: WorldModel, run_dir: Path, part: str) -> None:
    path = run_dir / f"{part}.safetensors"
    if not path.is_file():
        raise CheckpointError(f"{path} is missing")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path} is corrupt or not a safetensors file: {exc}") from exc
    expected = _part_metadata(model.config, part)
    for key in ("encoder_sha256", "latent_shape", "part"):
        if metadata.get(key) != expected[key]:
            raise CheckpointError(
                f"{path} does not fit this checkpoint: its {key} is {metadata.get(key)!r}, "
                f"config.json says {expected[key]!r} (parts of different runs?)"
            )
    module: torch.nn.Module = getattr(model, part)
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    wrong = sorted(k for k in set(own) & set(tensors) if own[k].shape != tensors[k].shape)
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path} does not match the architecture in config.json: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, wrong shape {wrong[:5]}"
        )
    module.load_state_dict(tensors, strict=True)


def load_checkpoint(
    run_dir: str | Path,
    *,
    device: torch.device | str | None = None,
    parts: tuple[str, ...] = PARTS,
    encoder_weights: str | None = None,
    encoder: torch.nn.Module | None = None,
) -> WorldModel:
    """Rebuild a trained world model from ``run_dir``.

    ``parts`` are the modules that must be present (a run in progress may lack the VAE or the
    decoder); ``encoder_weights`` overrides where the encoder's weights are looked for (the
    recorded sha256 must still match). Raises CheckpointError with a clear message on any
    missing, corrupt or mismatched file.
    """
    run_dir = Path(run_dir)
    config = load_config(run_dir)
    if encoder is None:
        try:
            encoder = encoder_from_config(config, "cpu", weights=encoder_weights)
        except (FileNotFoundError, ValueError) as exc:
            raise CheckpointError(f"{run_dir}: cannot load encoder {config.encoder.name!r}: {exc}") from exc
    if config.encoder_weights_sha256 and encoder.weights_sha256 != config.encoder_weights_sha256:
        raise CheckpointError(
            f"{run_dir}: encoder weights ({encoder.weights_source}, sha256 {encoder.weights_sha256[:12]}) differ from "
            f"the ones this model was trained on ({config.encoder_weights_source}, sha256 {config.encoder_weights_sha256[:12]})"
        )
    try:
        model = WorldModel(config, encoder)
    except ValueError as exc:
        raise CheckpointError(f"{run_dir}: {exc}") from exc
    for part in parts:
        _load_part(model, run_dir, part)
    if model.encoder_random_init:
        log.warning("checkpoint %s uses a RANDOM-INIT encoder (%s), not a pretrained %s", run_dir, config.encoder_weights_source, config.encoder.name)
    return model.to(device or "cpu").eval()
