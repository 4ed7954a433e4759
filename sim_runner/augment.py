"""``wmvae augment``: twice the episodes, each recorded one followed by its mirror image.

    wmvae augment --mirror data/granular-200x20.h5 --out data/granular-200x20-mirror.h5

The scene's physics is symmetric under the reflection x -> 2 * x0 - x about the vertical plane
through the workspace's centre x0 (the table, gravity and the workspace are; the pusher is a
cylinder). So every recorded episode reflected is an episode the simulator could have produced:
its particles and the x coordinates of its pushes are reflected, and its frames are rendered
again from the reflected particles with the recorded camera and light (flipping the image
would not do: the light and the renderer's optical centre are not symmetric, so a flipped frame
differs from the reflected scene's view by ~8 grey levels on average). Only scenes whose view
is a function of the particles alone can be re-rendered so (``Scene.renders_from_particles``:
Granular); before writing, the recorded frames of a few episodes are re-rendered from their own
particles and compared with the recording, and the command refuses a data set it cannot
reproduce.

The output holds episodes 0..E-1 as recorded and E + i as the mirror of episode i; its params
name the source (``augment``), so that training keeps an episode and its mirror on the same
side of the validation split and reachable goals refuse the mirrored episodes. Re-running the
same command after an interruption resumes, as ``collect`` does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim_runner.goals import recorded_scene_config
from sim_runner.scenes import Scene, make_scene
from wmvae.data import Dataset, DatasetError, DatasetSpec, open_dataset, write_data_set

CHECK_EPISODES = 4
"""Recorded episodes whose every frame is re-rendered from its particles before writing."""

RERENDER_TOLERANCE = 2.0
"""Largest mean |re-rendered - recorded| (grey levels of 255) accepted for those frames. A
Granular frame re-renders to within ~0.2 (the spheres' roll changes their shading slightly);
an episode step changes ~4.5 on average, a wrong scene config or image size tens."""

MIRROR_X_DIMS = (0, 2)
"""Action dimensions that are x coordinates (x_start, y_start, x_end, y_end)."""


def mirror_episode(actions: np.ndarray, particles: np.ndarray, x0: float) -> tuple[np.ndarray, np.ndarray]:
    """Reflect one episode about x = x0: actions (T-1, 4) and particles (T, P, 3), both float32."""
    actions = np.array(actions, dtype=np.float64)
    particles = np.array(particles, dtype=np.float64)
    actions[:, list(MIRROR_X_DIMS)] = 2.0 * x0 - actions[:, list(MIRROR_X_DIMS)]
    particles[..., 0] = 2.0 * x0 - particles[..., 0]
    return actions.astype(np.float32), particles.astype(np.float32)


def rerender(scene: Scene, particles: np.ndarray) -> np.ndarray:
    """uint8 (T, H, W, 3): the views of the particle states (T, P, 3)."""
    return np.stack([scene.render_particles(p) for p in particles])


def rerender_error(scene: Scene, images: np.ndarray, particles: np.ndarray) -> float:
    """Mean |re-rendered - recorded| in grey levels over the frames (T, H, W, 3) of one episode."""
    return float(np.abs(rerender(scene, particles).astype(np.int16) - images.astype(np.int16)).mean())


def mirror_data_set(src_path: str | Path, out: str | Path, progress: bool = True) -> Path:
    """Write ``out``: the episodes of ``src_path`` and their mirror images; see the module docstring."""
    src = open_dataset(src_path)
    try:
        if "augment" in src.params:
            raise ValueError(f"{src.path} is already augmented ({src.params['augment'].get('kind')}); mirror its source instead")
        config = recorded_scene_config(src)
        scene = make_scene(src.scene, config=config)
        try:
            x0, errors = _check_mirrorable(src, scene)
            spec = _mirror_spec(src, x0, errors)
            e = src.num_episodes

            def episode(index: int) -> tuple:
                source = index % e
                actions, particles = np.asarray(src.actions[source]), np.asarray(src.particles[source])
                if index < e:
                    return src.episode_images(source), actions, particles, int(src.seeds[source])
                actions, particles = mirror_episode(actions, particles, x0)
                return rerender(scene, particles), actions, particles, int(src.seeds[source])

            return write_data_set(out, spec, episode, progress=progress)
        finally:
            scene.close()
    finally:
        src.close()


def _check_mirrorable(src: Dataset, scene: Scene) -> tuple[float, list[float]]:
    """Refuse a data set whose mirror images ``scene`` cannot render; returns the mirror's x0 and
    the re-rendering error of each of the first ``CHECK_EPISODES`` episodes."""
    if not scene.renders_from_particles:
        raise ValueError(
            f"{src.path}: the {src.scene} scene's view is not a function of its particles, so its mirror "
            "images cannot be rendered; only scenes with renders_from_particles (granular) can be mirrored"
        )
    low, high = np.asarray(src.action_low, dtype=np.float64), np.asarray(src.action_high, dtype=np.float64)
    x0 = float((low[0] + high[0]) / 2.0)
    if not np.isclose(low[0], low[2]) or not np.isclose(high[0], high[2]):
        raise ValueError(f"{src.path}: x_start and x_end have different bounds ({low}, {high}); cannot mirror")
    scene.reset(int(src.seeds[0]))
    check = min(CHECK_EPISODES, src.num_episodes)
    errors = [rerender_error(scene, src.episode_images(i), src.particles[i]) for i in range(check)]
    worst = max(errors)
    if worst > RERENDER_TOLERANCE:
        raise ValueError(
            f"{src.path}: re-rendering the recorded particles differs from the recorded frames by {worst:.1f} grey "
            f"levels on average (tolerance {RERENDER_TOLERANCE}): this scene config or simulator build does not "
            "reproduce the data set's views"
        )
    return x0, errors


def _mirror_spec(src: Dataset, x0: float, errors: list[float]) -> DatasetSpec:
    """The output's spec: twice the episodes of ``src``, its params naming the source (``augment``)."""
    e = src.num_episodes
    params: dict[str, Any] = dict(src.params)
    params["augment"] = {
        "kind": "mirror_x",
        "about_x": x0,
        "source": src.path.name,
        "source_sha256": src.content_sha256(),
        "source_episodes": e,
        "rerender_mean_abs_error": [round(v, 4) for v in errors],
    }
    images0 = src.episode_images(0)
    return DatasetSpec(
        scene=src.scene,
        episodes=2 * e,
        frames=src.num_frames,
        image_size=tuple(images0.shape[1:3]),
        num_particles=int(src.particles.shape[2]),
        action_low=np.asarray(src.action_low, dtype=np.float64).tolist(),
        action_high=np.asarray(src.action_high, dtype=np.float64).tolist(),
        seeds=[int(s) for s in src.seeds] * 2,
        params=params,
    )


# ---------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``augment``."""
    parser.add_argument("--mirror", required=True, metavar="DATA", help="data set to mirror (HDF5 from `wmvae collect`)")
    parser.add_argument("--out", required=True, help="output HDF5 file (written as OUT.partial until complete)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``augment``; returns the exit status."""
    if not Path(args.mirror).expanduser().exists():
        print(f"error: --mirror {args.mirror}: no such file", file=sys.stderr)
        return 2
    try:
        path = mirror_data_set(args.mirror, args.out, progress=not args.no_progress)
    except (ValueError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: re-run the same command to resume {args.out}.partial", file=sys.stderr)
        return 130
    print(f"{path}: complete")
    return 0
