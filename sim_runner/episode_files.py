"""What an MPC episode leaves in a benchmark folder: its JSON record, its figures (the Fig. 6
strip, GIF, video) and, with ``--record-data``, the episode as training data
(:mod:`sim_runner.bench_record`). Paths are ``episodes/SCENE/wW/epNNN.*``, relative to the folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sim_runner.episode_spec import CD_UNITS_PER_METRE

if TYPE_CHECKING:
    from client import PlannerClient
    from sim_runner.episode import EpisodeResult
    from sim_runner.episode_spec import EpisodeSpec


def episode_stem(spec: EpisodeSpec) -> str:
    return f"{spec.scene}/w{spec.novelty_weight:g}/ep{spec.episode:03d}"


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` atomically (a reader never sees half a record)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def save_episode_data(
    out_dir: Path, spec: "EpisodeSpec", frames: list[np.ndarray], actions: list[np.ndarray], particles: list[np.ndarray], reset_seed: int
) -> str:
    """Save the episode as one episode of a data set, ``episodes/SCENE/wW/epNNN.npz``: images
    (T, H, W, 3) uint8, actions (T - 1, 4) float32 as executed, particles (T, P, 3) and the reset
    seed, one frame per environment action; returns its path relative to ``out_dir``."""
    rel = (Path("episodes") / episode_stem(spec)).with_suffix(".npz")
    path = out_dir / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        images=np.stack(frames).astype(np.uint8),
        actions=np.stack(actions).astype(np.float32),
        particles=np.stack(particles).astype(np.float32),
        reset_seed=np.int64(reset_seed),
    )
    tmp.replace(path)
    return str(rel)


def save_figures(
    planner: "PlannerClient",
    result: "EpisodeResult",
    frames: list[np.ndarray],
    plan_starts: list[tuple[int, np.ndarray]],
    goal_image: np.ndarray,
    out_dir: Path,
    *,
    figures: bool,
    gif: bool,
    video: bool = False,
) -> None:
    """Name the episode's JSON record in ``result.files`` and draw its figures: the Fig. 6 strip
    (true frames over the decoded predictions, one rollout call per plan), GIF and video."""
    # Paths in the record are relative to out_dir, so that a results folder can be moved.
    rel = Path("episodes") / episode_stem(result.spec)
    stem = out_dir / rel
    stem.parent.mkdir(parents=True, exist_ok=True)
    result.files["json"] = str(rel.with_suffix(".json"))
    if not figures:
        return
    from sim_runner.figures import episode_gif, episode_strip, episode_video

    # Fig. 6's bottom row: what the model predicted for the executed actions, each plan's
    # prediction starting from the observation that plan was made from.
    predicted: list[np.ndarray | None] = [None]
    for frame_index, actions in plan_starts:
        rollout = planner.rollout(frames[frame_index], actions, model=result.model, decode=True)
        if rollout.images is None:
            predicted.extend([None] * len(actions))
        else:
            predicted.extend(list(rollout.images))
    spec = result.spec
    title = (
        f"{spec.scene} w={spec.novelty_weight:g} episode {spec.episode}: CD {result.initial_cd * CD_UNITS_PER_METRE:.1f} -> "
        f"{result.final_cd * CD_UNITS_PER_METRE:.1f} mm"
        + (f"   [{result.encoder}]" if result.encoder else "")
    )
    labels = ["start"] + [f"a{i + 1} {cd * CD_UNITS_PER_METRE:.1f}" for i, cd in enumerate(result.cd_per_step)]
    strip = episode_strip(frames, predicted, goal_image, title=title, labels=labels)
    png = stem.with_suffix(".png")
    strip.save(png)
    result.files["png"] = str(rel.with_suffix(".png"))
    if gif:
        episode_gif(frames, predicted, goal_image, stem.with_suffix(".gif"))
        result.files["gif"] = str(rel.with_suffix(".gif"))
    if video:
        episode_video(frames, predicted, goal_image, stem.with_suffix(".webm"))
        result.files["video"] = str(rel.with_suffix(".webm"))
