"""Is the Granular scene's physics mirror symmetric, as ``wmvae augment --mirror`` assumes?

For each seed: record 3 random pushes from the reset heap; then replay, from the same start,
(a) the reflected pushes from the reflected heap (x -> -x), reflected back, and (b) the same
pushes from the heap moved by 1e-7 m (a float32 rounding of a push is ~3e-8 m): the
simulator's own sensitivity, below which no deterministic model can predict. Prints the Chamfer
distance of each replay to the recording after every push, and how far the recording moved.

    python benchmarks/mirror_symmetry.py --seeds 8
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from sim_runner.metrics import chamfer_distance
from sim_runner.policy import RandomPolicy
from sim_runner.scenes import make_scene

PUSHES = 3
NUDGE_M = 1e-7


def _replay(scene, seed: int, start: np.ndarray, actions: list, mirror: bool) -> list:
    scene.reset(seed)
    scene.place_particles(start)
    out = []
    for a in actions:
        a = a.copy()
        if mirror:
            a[[0, 2]] *= -1
        _, _, _, _, info = scene.step(a)
        q = info["particles"].astype(np.float64)
        if mirror:
            q[:, 0] *= -1
        out.append(q)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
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
            mirrored_start = recorded[0].copy()
            mirrored_start[:, 0] *= -1
            mirror = _replay(scene, seed, mirrored_start, actions, mirror=True)
            nudge = _replay(scene, seed, recorded[0] + NUDGE_M, actions, mirror=False)
        for k in range(PUSHES):
            rows.append(
                {
                    "seed": seed,
                    "push": k + 1,
                    "moved_mm": chamfer_distance(recorded[k + 1], recorded[0]) * 1000,
                    "mirror_mm": chamfer_distance(mirror[k], recorded[k + 1]) * 1000,
                    "nudge_mm": chamfer_distance(nudge[k], recorded[k + 1]) * 1000,
                }
            )
    for k in range(1, PUSHES + 1):
        sel = [r for r in rows if r["push"] == k]
        med = {key: float(np.median([r[key] for r in sel])) for key in ("moved_mm", "mirror_mm", "nudge_mm")}
        print(f"after push {k} (median of {len(sel)}): recording moved {med['moved_mm']:.2f} mm; "
              f"mirrored replay off by {med['mirror_mm']:.2f} mm; 1e-7 m nudge off by {med['nudge_mm']:.2f} mm")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
