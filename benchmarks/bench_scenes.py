"""Benchmark of the PyBullet scenes and of data collection.

    python benchmarks/bench_scenes.py [--scenes granular,rope,cloth] [--steps 10]
        [--image-size 224] [--collect-episodes 4] [--collect-frames 5] [--json OUT.json]

Measures, with each scene's default config:

- seconds per ``step`` (one action executed and settled, plus the frame's render), median
  over ``--steps`` random-policy actions after a reset, in wall time and in CPU time (the
  latter is less inflated when other processes share the cores; the load average is shown);
- seconds per ``render`` alone (ER_TINY_RENDERER), median over ``--renders`` calls;
- collection throughput of Granular with 1 and with 2 worker processes
  (``--collect-episodes`` x ``--collect-frames``, wall time including process start-up).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

from sim_runner.collect import CollectConfig, collect
from sim_runner.policy import RandomPolicy
from sim_runner.scenes import SCENES, make_scene


def bench_scene(name: str, steps: int, renders: int, image_size: int, seed: int = 0) -> dict:
    """Median seconds per step and per render of scene ``name``."""
    with make_scene(name, image_size=image_size) as scene:
        scene.reset(seed)
        policy = RandomPolicy(scene, np.random.default_rng(seed))
        step_s, step_cpu = [], []
        for _ in range(steps):
            action = policy()
            t0, c0 = time.perf_counter(), time.process_time()
            scene.step(action)
            step_s.append(time.perf_counter() - t0)
            step_cpu.append(time.process_time() - c0)
        render_s = []
        for _ in range(renders):
            t0 = time.perf_counter()
            scene.render()
            render_s.append(time.perf_counter() - t0)
    return {
        "scene": name,
        "step_s_median": statistics.median(step_s),
        "step_s_min": min(step_s),
        "step_s_max": max(step_s),
        "step_cpu_s_median": statistics.median(step_cpu),  # CPU time: less sensitive to a busy machine
        "render_s_median": statistics.median(render_s),
        "steps": steps,
    }


def bench_collect(workers: int, episodes: int, frames: int, image_size: int) -> dict:
    """Wall time of collecting a Granular set with ``workers`` processes."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = CollectConfig(
            scene="granular", episodes=episodes, frames=frames, out=os.path.join(tmp, "g.h5"), workers=workers, image_size=image_size
        )
        t0 = time.perf_counter()
        collect(cfg, progress=False)
        wall = time.perf_counter() - t0
    return {
        "workers": workers,
        "episodes": episodes,
        "frames": frames,
        "wall_s": wall,
        "episodes_per_s": episodes / wall,
        "actions_per_s": episodes * (frames - 1) / wall,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="granular,rope,cloth", help="comma-separated scene names")
    parser.add_argument("--steps", type=int, default=10, help="timed actions per scene")
    parser.add_argument("--renders", type=int, default=20, help="timed renders per scene")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--collect-episodes", type=int, default=4, help="0 skips the collection benchmark")
    parser.add_argument("--collect-frames", type=int, default=5)
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    names = [s for s in args.scenes.split(",") if s]
    unknown = sorted(set(names) - set(SCENES))
    if unknown:
        parser.error(f"unknown scenes {unknown}; known: {sorted(SCENES)}")

    results: dict = {"image_size": args.image_size, "cpu_count": os.cpu_count(), "load_before": os.getloadavg()[0]}
    results.update(scenes=[], collect=[])
    print(f"cpus {os.cpu_count()}, load average {results['load_before']:.1f}")
    print(f"{'scene':<10} {'step s (median)':>16} {'min':>7} {'max':>7} {'cpu s':>7} {'render ms':>10}")
    for name in names:
        r = bench_scene(name, args.steps, args.renders, args.image_size)
        results["scenes"].append(r)
        print(
            f"{name:<10} {r['step_s_median']:>16.3f} {r['step_s_min']:>7.3f} {r['step_s_max']:>7.3f} "
            f"{r['step_cpu_s_median']:>7.3f} {1e3 * r['render_s_median']:>10.1f}",
            flush=True,
        )
    if args.collect_episodes > 0:
        print(f"\ncollection: granular {args.collect_episodes} episodes x {args.collect_frames} frames at {args.image_size} px")
        print(f"{'workers':>7} {'wall s':>8} {'episodes/s':>11} {'actions/s':>10}")
        for workers in (1, 2):
            r = bench_collect(workers, args.collect_episodes, args.collect_frames, args.image_size)
            results["collect"].append(r)
            print(f"{workers:>7} {r['wall_s']:>8.1f} {r['episodes_per_s']:>11.3f} {r['actions_per_s']:>10.2f}", flush=True)
    results["load_after"] = os.getloadavg()[0]
    print(f"load average after: {results['load_after']:.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
