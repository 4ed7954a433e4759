"""May a run directory be continued? The run's identity (data set, architecture, split) against
this invocation's, with a message that names what differs.

A run is continued only on the data set, world-model architecture and split it was started
with; other training settings (more epochs, another learning rate) may change, with a warning.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from wmvae.checkpoint import CONFIG_FILE
from wmvae.config import WorldModelConfig
from wmvae.training.config import TrainConfig
from wmvae.training.data import TrainingData
from wmvae.training.state import STAGES, read_run_info, state_dir

log = logging.getLogger(__name__)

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
    "dropout_train_mean",
    "data_sha256",
)
# Changing these on resume would change the split or the initial weights, and with them the action statistics.
RESUME_FIXED_TRAIN_FIELDS = ("seed", "val_fraction", "init_from")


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


def diff_configs(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Every leaf where ``a`` and ``b`` differ, as 'key.sub: old -> new'."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff_configs(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}: {va!r} -> {vb!r}")
    return out


def check_resume(run_dir: Path, data: TrainingData, config: WorldModelConfig, tc: TrainConfig) -> dict[str, Any] | None:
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
    changed = diff_configs(info.get("architecture", {}), architecture(config))
    if changed:
        raise ValueError(f"{run_dir}: the world-model config differs from the run's ({'; '.join(changed)}); use a new --out")
    old_train = info.get("train", {})
    for name in RESUME_FIXED_TRAIN_FIELDS:
        if name in old_train and old_train[name] != getattr(tc, name):
            raise ValueError(f"{run_dir}: {name} was {old_train[name]!r} when the run started, now {getattr(tc, name)!r}; use a new --out")
    others = [d for d in diff_configs(old_train, tc.to_dict()) if not d.split(":")[0].endswith("epochs")]
    if others:
        log.warning("resuming %s with changed training settings: %s", run_dir, "; ".join(others))
    return info
