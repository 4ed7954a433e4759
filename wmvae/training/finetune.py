"""``wmvae train --init-from RUN``: start a run from another run's trained weights.

Fine-tuning is how new data reaches a model without training it again from scratch: the
planner's own episodes (``wmvae bench --record-data``, on-policy data) merged with the
collection, trained for a fraction of the original steps. The source run must have the same
architecture and the same encoder weights. Its action normalisation is kept, not recomputed
from the new data: the action encoder learned the source's normalised actions, and new
statistics would move every action it has learned.
"""

from __future__ import annotations

from pathlib import Path

from wmvae.checkpoint import PARTS, CheckpointError, load_checkpoint
from wmvae.training.resume import architecture, diff_configs
from wmvae.world_model import WorldModel


def init_from_run(model: WorldModel, source: str | Path) -> None:
    """Copy the transition model, VAE and decoder weights and the action statistics of the run
    ``source`` into ``model``; ValueError naming the run and what differs when they do not fit."""
    source = Path(source)
    try:
        trained = load_checkpoint(source, encoder=model.encoder)
    except CheckpointError as exc:
        raise ValueError(f"--init-from {source}: {exc}") from None
    changed = diff_configs(architecture(trained.config), architecture(model.config))
    if changed:
        raise ValueError(f"--init-from {source}: its world-model config differs from this run's ({'; '.join(changed)})")
    if trained.config.scene != model.config.scene:
        raise ValueError(f"--init-from {source} is a {trained.config.scene!r} model; this data set is {model.config.scene!r}")
    device = model.action_mean.device
    for part in PARTS:
        getattr(model, part).load_state_dict(getattr(trained, part).state_dict())
    model.set_action_stats(trained.action_mean.to(device), trained.action_std.to(device))
    model.to(device)


__all__ = ["init_from_run"]
