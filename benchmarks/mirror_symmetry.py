"""Is a scene's physics symmetric, as ``wmvae augment --mirror / --dihedral`` assume?

For each seed: record 3 random actions from the reset scene; then replay, from the same start,
(a) the transformed actions from the transformed start (``--transform``: the mirror x -> -x by
default, or any element of the square's dihedral group), transformed back, and (b) the same
actions from the start moved by 1e-7 m (a float32 rounding of a push is ~3e-8 m): the
simulator's own sensitivity, below which no deterministic model can predict. Prints the Chamfer
distance of each replay to the recording after every action, and how far the recording moved.

Granular places the transformed heap (``place_particles``). A cloth cannot be placed, but its
reset is a flat sheet at a centre and heading, and the transformed sheet is the sheet reset at
the transformed centre and at the heading -yaw (reflections) or yaw (rotations), relabelled
(``sim_runner.scenes.cloth.grid_relabeling``); so ``--scene cloth`` replays from that reset.
Its mesh is not symmetric under every transform: each grid square is split along one diagonal,
which the x and y mirrors and the quarter turns map onto the other one. Every cloth run has a
fresh process of its own (the only place a cloth replay is exact).

    python benchmarks/mirror_symmetry.py --seeds 8
    python benchmarks/mirror_symmetry.py --seeds 12 --transform rot90
    python benchmarks/mirror_symmetry.py --scene cloth --seeds 12 --transform mirror_x
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from sim_runner.augment import ACTION_POINTS, SYMMETRIES
from sim_runner.metrics import chamfer_distance
from sim_runner.policy import RandomPolicy
from sim_runner.scenes import make_scene
from sim_runner.scenes.cloth import ClothScene

PUSHES = 3
NUDGE_M = 1e-7
TRANSFORMS = dict(zip(("identity", "rot90", "rot180", "rot270", "mirror_x", "mirror_y", "diag", "antidiag"), SYMMETRIES["dihedral"]))
"""The dihedral group's elements by name, in ``SYMMETRIES["dihedral"]``'s order (about the origin,
the workspace's centre)."""


def _apply(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """The (x, y) of (P, 3) particles transformed by the 2 x 2 matrix ``m``."""
    q = points.copy()
    q[:, :2] = q[:, :2] @ m.T
    return q


def _transform_action(action: np.ndarray, m: np.ndarray) -> np.ndarray:
    """A (4,) action with both of its (x, y) points transformed by the 2 x 2 matrix ``m``."""
    a = np.array(action, dtype=np.float64)
    for dims in ACTION_POINTS:
        a[list(dims)] = m @ a[list(dims)]
    return a


def _replay(scene, seed: int, start: np.ndarray, actions: list, m: np.ndarray | None) -> list:
    """Replay ``actions`` from ``start``; with ``m``, both transformed by it and the particles
    transformed back after every push (``start`` is then the transformed heap)."""
    scene.reset(seed)
    scene.place_particles(start)
    out = []
    for a in actions:
        _, _, _, _, info = scene.step(a if m is None else _transform_action(a, m))
        q = info["particles"].astype(np.float64)
        out.append(q if m is None else _apply(q, m.T))  # m is orthogonal: its inverse is m.T
    return out


def _granular_runs(seed: int, m: np.ndarray) -> tuple[list, list, list]:
    """The recorded particles (start and after each push), the transformed and the nudged replays."""
    with make_scene("granular", image_size=32) as scene:
        _, info = scene.reset(seed)
        policy = RandomPolicy(scene, np.random.default_rng([seed, 7]))
        recorded, actions = [info["particles"].astype(np.float64)], []
        for _ in range(PUSHES):
            _, _, _, _, step = scene.step(policy())
            actions.append(step["action"].astype(np.float64))
            recorded.append(step["particles"].astype(np.float64))
        transformed = _replay(scene, seed, _apply(recorded[0], m), actions, m)
        nudge = _replay(scene, seed, recorded[0] + NUDGE_M, actions, None)
    return recorded, transformed, nudge


class _LaidOutCloth(ClothScene):
    """A cloth reset at a given centre and heading instead of its seed's (None: the seed's,
    kept in ``layout``)."""

    def __init__(self, layout: tuple | None, **overrides) -> None:
        super().__init__(**overrides)
        self.layout = layout

    def _layout(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        if self.layout is None:
            self.layout = super()._layout(rng)
        return self.layout


def _cloth_run(job: tuple) -> tuple[tuple, list, list]:
    """One cloth episode in a fresh process: (layout, actions or None, m or None) -> the seed's
    layout, the actions executed and the particles (start, then after each action); with ``m``
    the actions are transformed by it and the particles transformed back."""
    seed, layout, actions, m = job
    with _LaidOutCloth(layout, image_size=32) as scene:
        _, info = scene.reset(seed)
        policy = RandomPolicy(scene, np.random.default_rng([seed, 7]))
        particles, executed = [info["particles"].astype(np.float64)], []
        for k in range(PUSHES):
            a = policy() if actions is None else np.array(actions[k], dtype=np.float64)
            _, _, _, _, step = scene.step(a if m is None else _transform_action(a, m))
            executed.append(step["action"].astype(np.float64))
            particles.append(step["particles"].astype(np.float64))
        layout = scene.layout
    if m is not None:
        particles = [_apply(q, m.T) for q in particles]
    return layout, executed, particles


def _cloth_runs(seed: int, m: np.ndarray, pool: ProcessPoolExecutor) -> tuple[list, list, list]:
    """As ``_granular_runs``, for the cloth (each run in a process of its own)."""
    (shift, yaw), actions, recorded = pool.submit(_cloth_run, (seed, None, None, None)).result()
    mirrored_heading = -yaw if np.linalg.det(m) < 0 else yaw
    transformed = pool.submit(_cloth_run, (seed, (m @ shift, mirrored_heading), actions, m))
    nudge = pool.submit(_cloth_run, (seed, (shift + NUDGE_M, yaw), actions, None))
    return recorded, transformed.result()[2][1:], nudge.result()[2][1:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("granular", "cloth"), default="granular")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--transform", choices=sorted(set(TRANSFORMS) - {"identity"}), default="mirror_x")
    args = ap.parse_args()
    m = np.asarray(TRANSFORMS[args.transform], dtype=np.float64)
    rows = []
    pool = None
    if args.scene == "cloth":
        pool = ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1)
    try:
        for seed in range(args.seeds):
            recorded, transformed, nudge = _cloth_runs(seed, m, pool) if pool else _granular_runs(seed, m)
            for k in range(PUSHES):
                rows.append(
                    {
                        "seed": seed,
                        "push": k + 1,
                        "moved_mm": chamfer_distance(recorded[k + 1], recorded[0]) * 1000,
                        "transformed_mm": chamfer_distance(transformed[k], recorded[k + 1]) * 1000,
                        "nudge_mm": chamfer_distance(nudge[k], recorded[k + 1]) * 1000,
                    }
                )
    finally:
        if pool is not None:
            pool.shutdown()
    for k in range(1, PUSHES + 1):
        sel = [r for r in rows if r["push"] == k]
        med = {key: float(np.median([r[key] for r in sel])) for key in ("moved_mm", "transformed_mm", "nudge_mm")}
        print(f"after action {k} (median of {len(sel)}): recording moved {med['moved_mm']:.2f} mm; "
              f"{args.transform} replay off by {med['transformed_mm']:.2f} mm; 1e-7 m nudge off by {med['nudge_mm']:.2f} mm")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
