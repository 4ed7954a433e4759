"""Training of the world model: latent cache, the three trainers, presets, novelty report.

Entry points: :func:`train` (a Python call) and ``wmvae train`` (:mod:`wmvae.training.cli`).
:class:`TrainConfig` holds the schedule; :func:`train_preset` gives a preset's.
"""

from wmvae.training.config import TRAIN_PRESETS, TrainConfig, train_preset

__all__ = ["TRAIN_PRESETS", "TrainConfig", "TrainResult", "train", "train_preset"]


def __getattr__(name: str):
    # The trainer pulls in the encoders and matplotlib: import it only when it is used.
    if name in ("train", "TrainResult"):
        from wmvae.training import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module 'wmvae.training' has no attribute {name!r}")
