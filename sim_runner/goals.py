"""Goals taken from recorded episodes (the alternative to a scene's ``sample_goal``).

A goal from a later frame of a collected episode is reachable by construction: the random
policy reached it from that episode's first frame. The benchmark's episode goals
(``wmvae bench --goals episode``) start from frame 0 of a held-out episode, re-simulated
from the episode's reset seed with the data set's recorded scene config, and aim at its
frame K; :func:`check_goal_data` validates a data set for that use.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from wmvae.data import Dataset

from sim_runner.metrics import chamfer_distance
from sim_runner.scenes.config import Goal

START_TOLERANCE_M = 1e-3
"""Largest |reset particle - recorded frame-0 particle| accepted, metres (a particle's
radius is 10 mm). Rigid scenes replay bit-exactly; a larger gap means the data came from
another scene config or simulator build, and its goals would not be the recorded ones."""


def goal_from_episode(dataset: Dataset, episode: int, frame: int = -1) -> Goal:
    """The image (H, W, 3) and particles (P, 3) of ``frame`` of ``episode`` (default: the last)."""
    image = dataset.frame(episode, frame)
    particles = dataset.particles[episode, frame]  # frame() above checked both indices
    return Goal(image, particles.copy())


def recorded_scene_config(dataset: Dataset) -> dict[str, Any]:
    """The scene config the data set was collected with (``collect`` stores it in its params)."""
    config = dataset.params.get("scene_config")
    if not isinstance(config, dict):
        raise ValueError(f"{dataset.path} has no recorded scene config (params['scene_config']): collect it with `wmvae collect`")
    return dict(config)


def episode_start(scene: Any, dataset: Dataset, episode: int) -> tuple[np.ndarray, dict, float]:
    """Reset ``scene`` to frame 0 of ``episode`` of ``dataset``: (obs, info, max deviation in metres).

    The scene is reset with the episode's recorded seed; its particles must match the
    recorded frame 0 within :data:`START_TOLERANCE_M`, else ValueError naming file and episode.
    """
    if not 0 <= episode < dataset.num_episodes:
        raise ValueError(f"episode {episode} is outside the {dataset.num_episodes} episodes of {dataset.path}")
    obs, info = scene.reset(int(dataset.seeds[episode]))
    recorded = np.asarray(dataset.particles[episode, 0], dtype=np.float64)
    now = np.asarray(info["particles"], dtype=np.float64)
    if now.shape != recorded.shape:
        raise ValueError(
            f"{dataset.path}, episode {episode}: the reset scene has particles of shape {now.shape}, "
            f"the recording {recorded.shape}: the data set was collected with another scene config"
        )
    deviation = float(np.max(np.abs(now - recorded)))
    if not deviation <= START_TOLERANCE_M:
        raise ValueError(
            f"{dataset.path}, episode {episode}: resetting the scene with the recorded seed {int(dataset.seeds[episode])} "
            f"does not reproduce the recorded frame 0 (particles differ by up to {deviation * 1000:.2f} mm, "
            f"tolerance {START_TOLERANCE_M * 1000:g} mm): the data set was collected with another scene config "
            "or simulator build"
        )
    return obs, info, deviation


def check_goal_data(dataset: Dataset, scenes: tuple[str, ...], episodes: int, steps: int, scene_kwargs: dict[str, Any]) -> None:
    """Refuse a held-out data set that cannot give ``episodes`` start/goal pairs K = ``steps`` apart.

    Raises ValueError naming the file and the offending value: a scene outside ``scenes``,
    K outside [1, frames - 1], more benchmark episodes than the file holds, or a scene
    override in ``scene_kwargs`` that differs from the recorded scene config.
    """
    path = dataset.path
    if dataset.scene not in scenes:
        raise ValueError(f"--goal-data {path} holds {dataset.scene!r} episodes, but --scenes is {','.join(scenes)}")
    last = dataset.num_frames - 1
    if not 1 <= steps <= last:
        raise ValueError(
            f"--goal-steps {steps} is out of range for {path}: its episodes have {dataset.num_frames} frames, "
            f"so K must be in [1, {last}]"
        )
    if episodes > dataset.num_episodes:
        raise ValueError(f"--episodes {episodes} exceeds the {dataset.num_episodes} episodes in {path}")
    if "augment" in dataset.params:
        raise ValueError(
            f"{path} is an augmented data set (`wmvae augment`): its mirrored episodes cannot be re-simulated "
            "from their seeds; take goals from a collected held-out data set"
        )
    recorded = recorded_scene_config(dataset)
    for key, value in scene_kwargs.items():
        # Compare as JSON reads them back: the recording's tuples are lists.
        if key in recorded and json.loads(json.dumps(value)) != recorded[key]:
            raise ValueError(
                f"scene parameter {key}={value!r} (--scene-param / --image-size) differs from the one {path} "
                f"was collected with ({key}={recorded[key]!r}); episode goals use the data set's scene config: "
                "drop the override, or collect the goal data with it"
            )


def unmoved_episodes(dataset: Dataset, episodes: int, steps: int, min_cd: float = 1e-4) -> list[int]:
    """Those of the first ``episodes`` episodes whose frame ``steps`` is within ``min_cd`` metres
    (Chamfer distance) of frame 0: every recorded action up to the goal missed the object."""
    particles = dataset.particles
    return [e for e in range(episodes) if chamfer_distance(particles[e, 0], particles[e, steps]) < min_cd]
