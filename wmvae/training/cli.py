"""``wmvae train``: train the transition model, the novelty VAE and the decoder on one data set.

    wmvae train --data data/granular.h5 --out runs/granular --preset cpu --encoder.weights random
    wmvae train --data data/granular.h5 --out runs/granular --epochs 60     # resume and extend
    wmvae train --data data/rope.h5 --out runs/rope --steps 2000             # a step budget, whatever the data size

Every field of :class:`wmvae.training.config.TrainConfig` is an option (``--epochs``,
``--batch-size``, ``--lr``, ``--cache-dir``, ...), and so is every architecture field of the
world-model config (``--history``, ``--frameskip``, ``--encoder.weights``,
``--predictor.depth``, ...). Options given override the preset; the rest keep its values.
A preset's schedule may differ per scene where that was measured (the data set's scene picks
it: ``SCENE_TRAIN_PRESETS``, e.g. the cpu preset's lower rate on Rope).
Re-running into an existing RUN_DIR resumes each stage after its last finished epoch; without
``--preset`` a resumed run keeps the settings it was started with.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path

from wmvae.cliargs import add_dataclass_arguments, apply_overrides
from wmvae.config import WorldModelConfig
from wmvae.presets import PRESETS, world_model_preset
from wmvae.training.config import SCENE_TRAIN_PRESETS, TrainConfig, train_preset
from wmvae.training.state import read_run_info
from wmvae.training.resume import DERIVED_FIELDS

log = logging.getLogger(__name__)

DEFAULT_PRESET = "cpu"
# World-model fields the trainer derives from the data set and the encoder, not options.
_DERIVED = DERIVED_FIELDS + ("format_version",)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="HDF5 data set to train on (see wmvae.data)")
    parser.add_argument("--out", required=True, help="run directory: the checkpoint, metrics, plots and resumable state")
    parser.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help=f"model sizes and schedule: tiny (tests), cpu (2 cores, minutes), paper (DINO-WM, a GPU); "
        f"default {DEFAULT_PRESET}, or the run's own settings when resuming",
    )
    group = parser.add_argument_group("training (override the preset's schedule)")
    add_dataclass_arguments(group, TrainConfig)
    group = parser.add_argument_group("world model (override the preset's sizes)")
    add_dataclass_arguments(group, WorldModelConfig, skip=_DERIVED)


def configs_from_args(args: argparse.Namespace) -> tuple[str, WorldModelConfig, TrainConfig]:
    """(preset, world-model config, train config) from the preset, or a resumed run, plus the options given."""
    info = read_run_info(args.out) if Path(args.out).is_dir() else None
    if args.preset is None and info is not None:
        preset = info.get("preset", "")
        config = WorldModelConfig.from_dict(info["world_model"])
        train_cfg = TrainConfig.from_dict(info["train"])
    else:
        preset = args.preset or DEFAULT_PRESET
        config = world_model_preset(preset, scene="granular")
        scene = _data_scene(args.data)
        train_cfg = train_preset(preset, scene=scene)
        changed = SCENE_TRAIN_PRESETS.get(preset, {}).get(scene or "", {})
        if changed:
            log.info("preset %s on %s: %s (its per-scene schedule, SCENE_TRAIN_PRESETS)", preset, scene, ", ".join(f"{k}={v}" for k, v in changed.items()))
    config = apply_overrides(config, args)
    train_cfg = apply_overrides(train_cfg, args)
    if hasattr(args, "epochs") and not hasattr(args, "steps") and train_cfg.steps:
        # --epochs given alone means epochs: the preset's step count would otherwise decide.
        train_cfg = dataclasses.replace(train_cfg, steps=0)
    for stage in ("vae", "decoder"):  # the same for the VAE's and the decoder's step caps
        if hasattr(args, f"{stage}_epochs") and not hasattr(args, f"{stage}_max_steps"):
            train_cfg = dataclasses.replace(train_cfg, **{f"{stage}_max_steps": 0})
    return preset, config, train_cfg


def _data_scene(path: str) -> str | None:
    """The scene ``path`` was collected in, for the preset's per-scene schedule; None where the
    file cannot be read (the trainer then says why, naming it)."""
    from wmvae.data import open_dataset

    try:
        with open_dataset(path) as dataset:
            return dataset.scene
    except (OSError, ValueError):
        return None


def run(args: argparse.Namespace) -> int:
    from wmvae.training.trainer import train

    preset, config, train_cfg = configs_from_args(args)
    result = train(args.data, args.out, config, train_cfg, preset=preset)
    auroc = result.novelty.get("auroc", {})
    ran = ", ".join(f"{s} {len(e)}" for s, e in result.epochs_run.items())
    print(f"trained {result.run_dir} in {result.seconds:.1f} s (epochs run now: {ran}; latent cache {'hit' if result.cache.hit else 'built'})")
    for stage, record in result.final_metrics.items():
        shown = {k: v for k, v in record.items() if k.startswith(("train_loss", "val_")) and not isinstance(v, list)}
        print(f"  {stage:<10} epoch {record['epoch']}: {json.dumps(shown)}")
    print(
        "  novelty AUROC: validation vs OOD actions {0}, validation vs other scene {1}".format(
            _fmt(auroc.get("validation_vs_predicted_ood")), _fmt(auroc.get("validation_vs_other_scene"))
        )
    )
    return 0


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"
