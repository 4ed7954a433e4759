"""``wmvae bench --record-data FILE``: the planner's own episodes as a training data set.

A world model trained on random pushes is wrong where the planner goes: CEM picks the pushes
the model likes best, which are the ones it predicts worst (``docs/world-model.md``). Adding
the planner's executed episodes to the training data (on-policy data, as DAgger does for a
policy) teaches the model those pushes. With ``--record-data`` every MPC episode of the run
also saves ``episodes/SCENE/wW/epNNN.npz`` (one frame per environment action, the executed
actions as float32, the particles, the reset seed); when the run ends they are written, in
the order of the run's episodes, into one data set of the ``wmvae collect`` layout, which
``wmvae data merge`` joins with the collected data. The bench must have one scene, and its
budget gives the frames (budget x frameskip + 1): to merge with a 20-frame collection, plan
19 actions per episode.

Its ``params`` record where it came from (``policy.kind = "mpc"``, the planner settings, the
goal source, the served model), and ``scene_config`` is the scene's, so that merge checks the
physics as for any collection. Actions are stored as float32 and the MPC episode executed
the planner's float64 ones, so a granular replay of the stored actions drifts a few mm, as
for data collected before ``collect`` stored what it executed.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from sim_runner.bench_config import BenchConfig
from sim_runner.bench_results import RESULTS_FILE, load_results
from wmvae.data import DatasetSpec
from wmvae.data.writer import write_data_set

log = logging.getLogger("sim_runner.bench")


def check_record_data(cfg: BenchConfig) -> None:
    """Refuse ``--record-data`` where its data set cannot be written; ValueError naming the value."""
    if cfg.record_data is None:
        return
    if len(cfg.scenes) != 1:
        raise ValueError(f"--record-data writes one scene's data set; --scenes is {','.join(cfg.scenes)}: give one scene")
    path = Path(cfg.record_data)
    if path.suffix not in (".h5", ".hdf5"):
        raise ValueError(f"--record-data {path}: the data set file must end in .h5")
    if path.exists():
        raise ValueError(f"--record-data {path} exists; choose a new path (a data set is written once, when the run ends)")


def write_recorded_data(cfg: BenchConfig, model: dict[str, str] | None = None) -> Path:
    """Write ``cfg.record_data`` from the recorded episodes of ``cfg.out``'s results; returns its path.
    ``model``: what identifies the served model, recorded in the data set's params.

    Raises ValueError when an episode of the run was not recorded (run before ``--record-data``
    was given: rerun it in a new ``--out``) or the episodes differ in length.
    """
    assert cfg.record_data is not None
    done = load_results(cfg.out / RESULTS_FILE)
    records = [done[s.key] for s in cfg.specs() if s.key in done]
    if not records:
        raise ValueError(f"--record-data: no MPC episode finished in {cfg.out}")
    missing = [r["key"] for r in records if not r.get("files", {}).get("data")]
    if missing:
        raise ValueError(
            f"--record-data: {len(missing)} episode(s) of {cfg.out} were run without --record-data "
            f"(first: {missing[0]}); record into a new --out"
        )
    episodes = [_load(cfg.out / r["files"]["data"]) for r in records]
    frames = {len(e["images"]) for e in episodes}
    if len(frames) != 1:
        raise ValueError(f"--record-data: the recorded episodes have {sorted(frames)} frames; one length is needed")
    spec = _spec(cfg, records, episodes, model or {})

    def episode(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        e = episodes[i]
        return e["images"], e["actions"], e["particles"], int(e["reset_seed"])

    path = write_data_set(cfg.record_data, spec, episode, progress=False)
    log.info("wrote %d planned episodes (%d frames each) to %s", len(episodes), frames.pop(), path)
    return path


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in ("images", "actions", "particles", "reset_seed")}


def _spec(cfg: BenchConfig, records: list[dict], episodes: list[dict[str, np.ndarray]], model: dict[str, str]) -> DatasetSpec:
    from sim_runner.episode import make_scene  # pybullet: only needed here for the scene's config

    first = cfg.specs()[0]
    scene = make_scene(first)
    try:
        scene_config, low, high, particles = scene.config.to_dict(), scene.action_low.tolist(), scene.action_high.tolist(), scene.num_particles
    finally:
        scene.close()
    goal = first.goal
    params: dict[str, Any] = {
        "scene_config": scene_config,
        "policy": {"kind": "mpc", "settings": asdict(first.settings), "weights": list(cfg.weights), "model": model},
        "seed": cfg.seed,
        "goal": {"mode": goal.mode, "data": Path(goal.data).name if goal.data else "", "sha256": goal.data_sha256, "steps": goal.steps},
        "episode_keys": [r["key"] for r in records],
    }
    image = episodes[0]["images"]
    return DatasetSpec(
        scene=first.scene,
        episodes=len(episodes),
        frames=len(image),
        image_size=tuple(image.shape[1:3]),
        num_particles=particles,
        action_low=low,
        action_high=high,
        seeds=[int(e["reset_seed"]) for e in episodes],
        params=json.loads(json.dumps(params)),
    )
