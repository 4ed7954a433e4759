"""Resumable training state, one file per stage, plus the run's identity.

    RUN_DIR/training/run.json          what the run was started on: data set hash and scene,
                                       world-model architecture, training config
    RUN_DIR/training/<stage>.pt        after every finished epoch: epoch, module and optimizer
                                       state, RNG states (global torch, CUDA when training on a
                                       GPU, and the shuffling generator), and the weights'
                                       moving average where the stage keeps one

Stage files hold tensors, numbers and strings only (``torch.save`` of plain containers) and
are read back with ``torch.load(weights_only=True)``: no pickled code runs on resume. Both are
written to a temporary name and renamed, so an interrupted write leaves the previous epoch's
state intact.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

STAGES = ("transition", "vae", "decoder")
"""The training stages, in the order they run; each has its own state file."""
STATE_DIR = "training"
RUN_FILE = "run.json"
STATE_FORMAT_VERSION = 1


def state_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / STATE_DIR


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


@dataclass
class StageState:
    """Where one stage stopped: ``epoch`` finished epochs and everything needed to continue."""

    epoch: int
    module: dict[str, torch.Tensor]
    optimizer: dict[str, Any]
    torch_rng: torch.Tensor
    shuffle_rng: torch.Tensor
    cuda_rng: torch.Tensor | None = None  # the current CUDA device's generator (dropout on a GPU)
    averaged: dict[str, torch.Tensor] | None = None  # the moving average's state (TrainConfig.ema_decay)


def save_stage(run_dir: str | Path, stage: str, state: StageState) -> Path:
    directory = state_dir(run_dir)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{stage}.pt"
    payload = {
        "format_version": STATE_FORMAT_VERSION,
        "stage": stage,
        "epoch": int(state.epoch),
        "module": {k: v.detach().cpu() for k, v in state.module.items()},
        "optimizer": state.optimizer,
        "torch_rng": state.torch_rng,
        "shuffle_rng": state.shuffle_rng,
    }
    if state.cuda_rng is not None:
        payload["cuda_rng"] = state.cuda_rng
    if state.averaged is not None:
        payload["averaged"] = {k: v.detach().cpu() for k, v in state.averaged.items()}
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_stage(run_dir: str | Path, stage: str) -> StageState | None:
    """The saved state of ``stage``, or None when the stage has not finished an epoch yet."""
    path = state_dir(run_dir) / f"{stage}.pt"
    if not path.is_file():
        return None
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a damaged file
        raise ValueError(f"training state {path} is unreadable ({exc}); delete it to restart the {stage} stage") from exc
    if not isinstance(payload, dict) or payload.get("format_version") != STATE_FORMAT_VERSION or payload.get("stage") != stage:
        raise ValueError(f"training state {path} is not a {stage} state of format {STATE_FORMAT_VERSION}")
    return StageState(
        epoch=int(payload["epoch"]),
        module=payload["module"],
        optimizer=payload["optimizer"],
        torch_rng=payload["torch_rng"],
        shuffle_rng=payload["shuffle_rng"],
        cuda_rng=payload.get("cuda_rng"),
        averaged=payload.get("averaged"),
    )


def read_run_info(run_dir: str | Path) -> dict[str, Any] | None:
    path = state_dir(run_dir) / RUN_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); delete the run directory to start over") from exc


def write_run_info(run_dir: str | Path, info: dict[str, Any]) -> None:
    directory = state_dir(run_dir)
    directory.mkdir(parents=True, exist_ok=True)
    _atomic_write(directory / RUN_FILE, json.dumps(info, indent=2, sort_keys=True).encode())
