"""``wmvae augment``: more episodes without the simulator, from the scene's symmetries.

    wmvae augment --mirror data/granular-200x20.h5 --out data/granular-200x20-mirror.h5      # 2 x
    wmvae augment --axes data/granular-100x20.h5 --out data/granular-100x20-axes.h5          # 4 x
    wmvae augment --diagonals data/cloth-100x5.h5 --out data/cloth-100x5-diagonals.h5        # 4 x
    wmvae augment --dihedral data/granular-100x20.h5 --out data/granular-100x20-d4.h5        # 8 x

The scene's physics is symmetric under the reflection x -> 2 * x0 - x about the vertical plane
through the workspace's centre x0 (the table, gravity and the workspace are; the pusher is a
cylinder, the gripper a point). On a square workspace it is symmetric under the whole dihedral group of the square
too: the rotations by 90, 180 and 270 degrees about the centre and the four reflections
(``--dihedral``; the reset heap, a jittered grid on the axes, is drawn from a distribution that
is invariant under them as well). So every recorded episode transformed is an episode the
physics could have produced. PyBullet itself keeps only the x mirror as well as it keeps its own
replays: replayed from the transformed heap, one push departs from the recording by 0.87 mm
(median) under the x mirror, as a 1e-7 m nudge of the heap does (0.73 mm), but by 1.7-2.0 mm
under the transforms that reflect y or swap the axes, where the push moved the heap 6.1 mm;
after three pushes the chaos makes them all alike (7.1-7.9 mm against 6.7;
``benchmarks/mirror_symmetry.py --transform``). Each episode's particles and the (x, y) of its
pushes are transformed, and its frames are rendered again from the transformed particles with
the recorded camera and light (transforming the image would not do: the camera looks at the table from one side at 60
degrees, and even a mirror-flipped frame differs from the reflected scene's view by ~8 grey
levels on average, the light and the renderer's optical centre not being symmetric). Only
scenes whose view is a function of the particles alone can be re-rendered so
(``Scene.renders_from_particles``: Granular, whose spheres all look alike, and Cloth, whose
mesh is drawn again at its nodes); before writing, the recorded frames of a few episodes are
re-rendered from their own particles and compared with the recording, and the command refuses
a data set it cannot reproduce.

A cloth's nodes are the labelled vertices of one textured mesh, so a transformed cloth is also
relabelled (``Scene.relabel``): node (i, j) takes the label that reset gives the node at its
place on a cloth laid out at the transformed centre and heading. Otherwise a reflected cloth
would be drawn from the back of its triangles with its checker mirrored, a cloth that no
reset lays out. The cloth's physics is symmetric under a transform up to its mesh: each grid
square is split along the diagonal from node (i, j) to (i + 1, j + 1), which the rotation by
180 degrees and the diagonal reflections keep, while the x and y mirrors and the quarter turns
map it onto the other diagonal (``benchmarks/mirror_symmetry.py --scene cloth`` measures what
that and the solver change).

The output holds episodes 0..E-1 as recorded and g * E + i as the g-th transform of episode i
(g = 1 for the mirror, 1..3 for ``--axes`` and ``--diagonals``, 1..7 for the dihedral group,
in the order of ``SYMMETRIES``); its params name the source and the transforms (``augment``), so that training
keeps an episode and its transforms on the same side of the validation split and reachable
goals refuse the transformed episodes. Re-running the same command after an interruption
resumes, as ``collect`` does.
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

SYMMETRIES: dict[str, tuple[tuple[tuple[int, int], tuple[int, int]], ...]] = {
    # 2 x 2 matrices acting on (x - x0, y - y0); the identity first (the recorded episodes).
    "mirror_x": (((1, 0), (0, 1)), ((-1, 0), (0, 1))),
    # The reflections that keep each axis an axis: x -> -x, y -> -y and both (rotation by 180).
    "axes": (((1, 0), (0, 1)), ((-1, 0), (0, 1)), ((1, 0), (0, -1)), ((-1, 0), (0, -1))),
    # The transforms that keep the diagonal y = x an axis: the rotation by 180 degrees and the
    # reflections about both diagonals. They map a Cloth's mesh onto itself (module docstring).
    "diagonals": (((1, 0), (0, 1)), ((-1, 0), (0, -1)), ((0, 1), (1, 0)), ((0, -1), (-1, 0))),
    "dihedral": (
        ((1, 0), (0, 1)),
        ((0, -1), (1, 0)),  # rotation by 90 degrees
        ((-1, 0), (0, -1)),  # 180
        ((0, 1), (-1, 0)),  # 270
        ((-1, 0), (0, 1)),  # reflection x -> -x
        ((1, 0), (0, -1)),  # y -> -y
        ((0, 1), (1, 0)),  # about the diagonal y = x
        ((0, -1), (-1, 0)),  # about the diagonal y = -x
    ),
}
"""The transforms of each ``augment`` kind, in the order the output's episode blocks follow."""

ACTION_POINTS = ((0, 1), (2, 3))
"""The (x, y) action dimensions of a push's start and end (x_start, y_start, x_end, y_end)."""


def transform_episode(
    actions: np.ndarray, particles: np.ndarray, matrix, centre: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Apply the 2 x 2 orthogonal ``matrix`` about ``centre`` (x0, y0) to one episode's pushes
    (T-1, 4) and particles (T, P, 3): the (x, y) of both move, heights stay; float32 out."""
    m = np.asarray(matrix, dtype=np.float64)
    c = np.asarray(centre, dtype=np.float64)
    actions = np.array(actions, dtype=np.float64)
    particles = np.array(particles, dtype=np.float64)
    for dims in ACTION_POINTS:
        actions[:, list(dims)] = (actions[:, list(dims)] - c) @ m.T + c
    particles[..., :2] = (particles[..., :2] - c) @ m.T + c
    return actions.astype(np.float32), particles.astype(np.float32)


def mirror_episode(actions: np.ndarray, particles: np.ndarray, x0: float) -> tuple[np.ndarray, np.ndarray]:
    """Reflect one episode about x = x0: actions (T-1, 4) and particles (T, P, 3), both float32."""
    return transform_episode(actions, particles, SYMMETRIES["mirror_x"][1], (x0, 0.0))


def rerender(scene: Scene, particles: np.ndarray) -> np.ndarray:
    """uint8 (T, H, W, 3): the views of the particle states (T, P, 3)."""
    return np.stack([scene.render_particles(p) for p in particles])


def rerender_error(scene: Scene, images: np.ndarray, particles: np.ndarray) -> float:
    """Mean |re-rendered - recorded| in grey levels over the frames (T, H, W, 3) of one episode."""
    return float(np.abs(rerender(scene, particles).astype(np.int16) - images.astype(np.int16)).mean())


def augment_data_set(src_path: str | Path, out: str | Path, kind: str = "mirror_x", progress: bool = True) -> Path:
    """Write ``out``: the episodes of ``src_path`` followed by each of their transforms under
    ``kind`` (a key of ``SYMMETRIES``); see the module docstring."""
    if kind not in SYMMETRIES:
        raise ValueError(f"unknown augmentation {kind!r}; expected one of {sorted(SYMMETRIES)}")
    transforms = SYMMETRIES[kind]
    src = open_dataset(src_path)
    try:
        if "augment" in src.params:
            raise ValueError(f"{src.path} is already augmented ({src.params['augment'].get('kind')}); augment its source instead")
        config = recorded_scene_config(src)
        scene = make_scene(src.scene, config=config)
        try:
            centre, errors = _check_augmentable(src, scene, kind)
            spec = _augmented_spec(src, kind, centre, errors)
            e = src.num_episodes

            def episode(index: int) -> tuple:
                g, source = divmod(index, e)
                actions, particles = np.asarray(src.actions[source]), np.asarray(src.particles[source])
                if g == 0:
                    return src.episode_images(source), actions, particles, int(src.seeds[source])
                actions, particles = transform_episode(actions, particles, transforms[g], centre)
                particles = scene.relabel(particles, transforms[g])
                return rerender(scene, particles), actions, particles, int(src.seeds[source])

            return write_data_set(out, spec, episode, progress=progress)
        finally:
            scene.close()
    finally:
        src.close()


def mirror_data_set(src_path: str | Path, out: str | Path, progress: bool = True) -> Path:
    """Write ``out``: the episodes of ``src_path`` and their mirror images (``augment --mirror``)."""
    return augment_data_set(src_path, out, "mirror_x", progress=progress)


def _check_augmentable(src: Dataset, scene: Scene, kind: str) -> tuple[tuple[float, float], list[float]]:
    """Refuse a data set whose transforms under ``kind`` ``scene`` cannot render; returns the
    workspace centre (x0, y0) and the re-rendering error of each of the first ``CHECK_EPISODES``
    episodes."""
    if not scene.renders_from_particles:
        raise ValueError(
            f"{src.path}: the {src.scene} scene's view is not a function of its particles, so its transformed "
            "episodes cannot be rendered; only scenes with renders_from_particles (granular, cloth) can be augmented"
        )
    low, high = np.asarray(src.action_low, dtype=np.float64), np.asarray(src.action_high, dtype=np.float64)
    centre = (float((low[0] + high[0]) / 2.0), float((low[1] + high[1]) / 2.0))
    if not np.allclose(low[[0, 1]], low[[2, 3]]) or not np.allclose(high[[0, 1]], high[[2, 3]]):
        raise ValueError(f"{src.path}: a push's start and end have different bounds ({low}, {high}); cannot augment")
    if kind in ("dihedral", "diagonals") and not np.isclose(high[0] - low[0], high[1] - low[1]):
        raise ValueError(
            f"{src.path}: the workspace is not square (x in [{low[0]}, {high[0]}], y in [{low[1]}, {high[1]}]): "
            "its quarter turns and diagonal reflections leave it; use --mirror or --axes"
        )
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
    return centre, errors


def _augmented_spec(src: Dataset, kind: str, centre: tuple[float, float], errors: list[float]) -> DatasetSpec:
    """The output's spec: ``len(SYMMETRIES[kind])`` times the episodes of ``src``, its params
    naming the source and the transforms (``augment``)."""
    e = src.num_episodes
    copies = len(SYMMETRIES[kind])
    params: dict[str, Any] = dict(src.params)
    params["augment"] = {
        "kind": kind,
        "about_x": centre[0],
        "about_y": centre[1],
        "transforms": [[list(row) for row in m] for m in SYMMETRIES[kind]],
        "source": src.path.name,
        "source_sha256": src.content_sha256(),
        "source_episodes": e,
        "rerender_mean_abs_error": [round(v, 4) for v in errors],
    }
    images0 = src.episode_images(0)
    return DatasetSpec(
        scene=src.scene,
        episodes=copies * e,
        frames=src.num_frames,
        image_size=tuple(images0.shape[1:3]),
        num_particles=int(src.particles.shape[2]),
        action_low=np.asarray(src.action_low, dtype=np.float64).tolist(),
        action_high=np.asarray(src.action_high, dtype=np.float64).tolist(),
        seeds=[int(s) for s in src.seeds] * copies,
        params=params,
    )


# ---------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``augment``."""
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--mirror", metavar="DATA", help="2 x: each episode and its mirror image (HDF5 from `wmvae collect`)")
    which.add_argument(
        "--axes", metavar="DATA",
        help="4 x: each episode, its mirror images in x and in y, and its rotation by 180 degrees",
    )
    which.add_argument(
        "--diagonals", metavar="DATA",
        help="4 x: each episode, its reflections about the square workspace's two diagonals and its rotation by 180 degrees "
        "(the transforms that keep a cloth's mesh)",
    )
    which.add_argument(
        "--dihedral", metavar="DATA",
        help="8 x: each episode under the rotations and reflections of the square workspace",
    )
    parser.add_argument("--out", required=True, help="output HDF5 file (written as OUT.partial until complete)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``augment``; returns the exit status."""
    kinds = (("mirror", "mirror_x"), ("axes", "axes"), ("diagonals", "diagonals"), ("dihedral", "dihedral"))
    option, kind = next((o, k) for o, k in kinds if getattr(args, o))
    option, source = f"--{option}", getattr(args, option)
    if not Path(source).expanduser().exists():
        print(f"error: {option} {source}: no such file", file=sys.stderr)
        return 2
    try:
        path = augment_data_set(source, args.out, kind, progress=not args.no_progress)
    except (ValueError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: re-run the same command to resume {args.out}.partial", file=sys.stderr)
        return 130
    print(f"{path}: complete")
    return 0
