"""Is the Granular scene's physics symmetric, as ``wmvae augment --mirror / --dihedral`` assume?

For each seed: record 3 random pushes from the reset heap; then replay, from the same start,
(a) the transformed pushes from the transformed heap (``--transform``: the mirror x -> -x by
default, or any element of the square's dihedral group), transformed back, and (b) the same
pushes from the heap moved by 1e-7 m (a float32 rounding of a push is ~3e-8 m): the
simulator's own sensitivity, below which no deterministic model can predict. Prints the Chamfer
distance of each replay to the recording after every push, and how far the recording moved.

    python benchmarks/mirror_symmetry.py --seeds 8
    python benchmarks/mirror_symmetry.py --seeds 12 --transform rot90
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from sim_runner.augment import ACTION_POINTS, SYMMETRIES
from sim_runner.metrics import chamfer_distance
from sim_runner.policy import RandomPolicy
from sim_runner.scenes import make_scene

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


def _replay(scene, seed: int, start: np.ndarray, actions: list, m: np.ndarray | None) -> list:
    """Replay ``actions`` from ``start``; with ``m``, both transformed by it and the particles
    transformed back after every push (``start`` is then the transformed heap)."""
    scene.reset(seed)
    scene.place_particles(start)
    out = []
    for a in actions:
        a = a.copy()
        if m is not None:
            for dims in ACTION_POINTS:
                a[list(dims)] = m @ a[list(dims)]
        _, _, _, _, info = scene.step(a)
        q = info["particles"].astype(np.float64)
        out.append(q if m is None else _apply(q, m.T))  # m is orthogonal: its inverse is m.T
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--transform", choices=sorted(set(TRANSFORMS) - {"identity"}), default="mirror_x")
    args = ap.parse_args()
    m = np.asarray(TRANSFORMS[args.transform], dtype=np.float64)
    rows = []
    for seed in range(args.seeds):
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
    for k in range(1, PUSHES + 1):
        sel = [r for r in rows if r["push"] == k]
        med = {key: float(np.median([r[key] for r in sel])) for key in ("moved_mm", "transformed_mm", "nudge_mm")}
        print(f"after push {k} (median of {len(sel)}): recording moved {med['moved_mm']:.2f} mm; "
              f"{args.transform} replay off by {med['transformed_mm']:.2f} mm; 1e-7 m nudge off by {med['nudge_mm']:.2f} mm")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
