"""Collect a data set of random actions in a PyBullet scene (the ``collect`` subcommand).

    python -m sim_runner.collect --scene granular --episodes 100 --frames 20 \\
        --workers 2 --seed 0 --out data/granular.h5 [--image-size 224]

Each episode resets the scene with its own seed, derived from ``--seed`` and the episode's
index alone (so the data does not depend on ``--workers``), and runs the random policy of
:mod:`sim_runner.policy` for ``frames - 1`` actions. Episodes run in ``--workers`` processes
(spawn context); the parent writes them through :class:`wmvae.data.DatasetWriter`, so the
file is ``OUT.partial`` until every episode is in, then renamed to ``OUT``. Re-running the
same command after an interruption resumes: finished episodes are kept. A command that
differs in what the data would be (scene, episodes, frames, image size, scene parameters,
policy, seed) is refused rather than mixed in. Cloth episodes each get a fresh worker
process, the only place a cloth replay is exact.

An episode whose physics blows up (:class:`~sim_runner.scenes.SimulationDiverged`: soft
bodies occasionally explode) is redrawn with a redraw seed derived from the collection seed,
the index and the attempt, up to ``MAX_REDRAWS`` times; the file's ``seeds`` attribute holds
the seed each episode was actually reset with, so replays and reachable goals stay exact.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

import numpy as np

from sim_runner.fanout import add_ray_argument
from sim_runner.policy import PolicyConfig, RandomPolicy
from sim_runner.scenes import SCENES, Scene, SimulationDiverged, make_scene
from wmvae.data import DatasetError, DatasetSpec, DatasetWriter

if TYPE_CHECKING:
    from sim_runner.fanout import RayFanout


@dataclass
class CollectConfig:
    """What to collect and where; see the module docstring."""

    scene: str
    episodes: int
    frames: int
    out: str
    seed: int = 0
    workers: int = 1
    image_size: int = 224
    scene_params: dict = field(default_factory=dict)  # overrides of the scene's config fields
    random_fraction: float = PolicyConfig.random_fraction
    compression: str = "gzip"
    ray: str | None = None
    """Run the episodes as Ray tasks on this cluster (an address, or ``wmvae.cluster.LOCAL``)
    instead of ``workers`` local processes; the data set is the same."""

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise ValueError(f"unknown scene {self.scene!r}; known scenes: {sorted(SCENES)}")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.frames < 2:
            raise ValueError(f"--frames must be >= 2 (one action needs two frames), got {self.frames}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.image_size < 8:
            raise ValueError(f"--image-size must be >= 8, got {self.image_size}")


@dataclass
class Episode:
    """One collected episode."""

    index: int
    images: np.ndarray  # uint8 (T, H, W, 3)
    actions: np.ndarray  # float32 (T-1, 4), the executed (clipped) actions
    particles: np.ndarray  # float32 (T, P, 3)
    seed: int  # the reset seed


@dataclass
class Diverged:
    """An attempt at episode ``index`` whose physics blew up (to be redrawn)."""

    index: int
    attempt: int
    reason: str


# How often a diverged episode is redrawn before the collection gives up on it.
MAX_REDRAWS = 5


def episode_seed(seed: int, index: int, attempt: int = 0) -> int:
    """The reset seed of episode ``index`` of a collection seeded with ``seed``.

    ``attempt`` > 0 gives the seed of the attempt-th redraw of a diverged episode.
    """
    entropy = [int(seed), int(index)] + ([int(attempt)] if attempt else [])
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def record_episode(scene: Scene, index: int, seed: int, frames: int, policy: PolicyConfig) -> Episode:
    """Reset ``scene`` with ``seed`` and run ``frames - 1`` random actions."""
    obs, info = scene.reset(seed)
    rng = np.random.default_rng([seed, 1])  # the policy's stream, apart from the layout's
    act = RandomPolicy(scene, rng, policy)
    images = np.empty((frames, *obs.shape), dtype=np.uint8)
    particles = np.empty((frames, *info["particles"].shape), dtype=np.float32)
    actions = np.empty((frames - 1, 4), dtype=np.float32)
    images[0], particles[0] = obs, info["particles"]
    for t in range(frames - 1):
        # Execute the action as it is stored (float32): a granular heap amplifies even float
        # rounding, so replaying the stored actions must run exactly the same pushes.
        obs, _, _, _, info = scene.step(np.asarray(act(), dtype=np.float32))
        images[t + 1], particles[t + 1], actions[t] = obs, info["particles"], info["action"]
    return Episode(index, images, actions, particles, seed)


# ---------------------------------------------------------------- worker processes
_scene: Scene | None = None
_task: dict = {}


def _init_worker(scene: str, scene_params: dict, task: dict) -> None:
    global _scene, _task
    _scene = make_scene(scene, **scene_params)
    _task = task


def _work_on(scene: str, task: dict, item: tuple[int, int]) -> Episode | Diverged:
    """:func:`_work` in a Ray worker, whose scene is built on its first episode (or again, for
    another collection's: ``task`` holds the scene parameters too)."""
    if _scene is None or _task != task or _scene.name != scene:
        if _scene is not None:
            _scene.close()
        _init_worker(scene, task["scene_params"], task)
    return _work(item)


def _work(item: tuple[int, int]) -> Episode | Diverged:
    index, attempt = item
    assert _scene is not None
    seed = episode_seed(_task["seed"], index, attempt)
    try:
        return record_episode(_scene, index, seed, _task["frames"], PolicyConfig(**_task["policy"]))
    except SimulationDiverged as exc:
        return Diverged(index, attempt, str(exc))


# ---------------------------------------------------------------- collection
def _spec(cfg: CollectConfig, scene: Scene, policy: PolicyConfig) -> DatasetSpec:
    params = {"scene_config": scene.config.to_dict(), "policy": asdict(policy), "seed": cfg.seed}
    return DatasetSpec(
        scene=cfg.scene,
        episodes=cfg.episodes,
        frames=cfg.frames,
        image_size=(cfg.image_size, cfg.image_size),
        num_particles=scene.num_particles,
        action_low=scene.action_low.tolist(),
        action_high=scene.action_high.tolist(),
        seeds=[episode_seed(cfg.seed, i) for i in range(cfg.episodes)],
        params=json.loads(json.dumps(params)),  # tuples -> lists, as they read back
    )


def collect(cfg: CollectConfig, progress: bool = True, stop_after: int | None = None) -> Path | None:
    """Collect (or resume, or confirm) the data set ``cfg`` describes.

    Returns the final path, or None when ``stop_after`` new episodes were written first
    (the file then stays ``.partial``, as after an interruption).
    """
    from tqdm import tqdm

    scene_params = {**cfg.scene_params, "image_size": cfg.image_size}
    policy = PolicyConfig(random_fraction=cfg.random_fraction)
    with make_scene(cfg.scene, **scene_params) as probe:
        spec = _spec(cfg, probe, policy)
        fresh = probe.fresh_process_per_episode
    fanout = None
    if cfg.ray is not None:  # connect first: a bad address is refused before any file is made
        from sim_runner.fanout import RayFanout

        fanout = RayFanout(cfg.ray)
    writer = DatasetWriter(cfg.out, spec, compression=cfg.compression)
    if writer.discarded_partial:
        print(f"warning: {writer.discarded_partial}", file=sys.stderr)
    if writer.finished:
        print(f"{cfg.out} is already complete ({cfg.episodes} episodes); nothing to do", file=sys.stderr)
        return writer.path
    pending = writer.pending
    if len(pending) < cfg.episodes:
        print(f"resuming {writer.partial}: {cfg.episodes - len(pending)} of {cfg.episodes} episodes already written", file=sys.stderr)
    task = {"frames": cfg.frames, "policy": asdict(policy), "seed": cfg.seed, "scene_params": scene_params}
    items = [(i, 0) for i in pending]  # (episode index, attempt)
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(pending), unit="episode", disable=not progress, file=sys.stderr)
    if fanout is not None:
        return _collect_on_ray(fanout, cfg, task, fresh, items, writer, bar, stop_after)
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(
        min(cfg.workers, len(items)) or 1,
        initializer=_init_worker,
        initargs=(cfg.scene, scene_params, task),
        maxtasksperchild=1 if fresh else None,
    )
    try:
        if not _write_episodes(lambda todo: pool.imap_unordered(_work, todo, chunksize=1), items, writer, bar, stop_after):
            return None
        pool.close()
        return writer.finalize()
    finally:
        bar.close()
        pool.terminate()
        pool.join()
        writer.close()


def _collect_on_ray(
    fanout: "RayFanout", cfg: CollectConfig, task: dict, fresh: bool, items: list[tuple[int, int]], writer: DatasetWriter,
    bar: Any, stop_after: int | None,
) -> Path | None:
    """:func:`collect`'s episodes as Ray tasks on ``fanout``; the parent writes them as they come."""
    print(f"collecting on Ray: {fanout.cpus} CPUs", file=sys.stderr)

    def record(todo: list[tuple[int, int]]) -> Any:
        return fanout.map_unordered(_work_on, [(cfg.scene, task, item) for item in todo], fresh=fresh)

    try:
        if not _write_episodes(record, items, writer, bar, stop_after):
            return None
        return writer.finalize()
    finally:
        bar.close()
        writer.close()
        for line in fanout.throughput_lines("episodes"):
            print(line, file=sys.stderr)


def _write_episodes(
    record: Callable[[list[tuple[int, int]]], Iterator[Episode | Diverged]], items: list[tuple[int, int]], writer: DatasetWriter,
    bar: Any, stop_after: int | None,
) -> bool:
    """Record ``items`` (episode index, attempt) with ``record`` (the local pool's or Ray's map,
    yielding episodes as they finish) and write each episode as it comes; False when
    ``stop_after`` new episodes were written with some still pending.

    Raises :class:`SimulationDiverged` when an episode diverges ``MAX_REDRAWS`` + 1 times in a row.
    """
    written = 0
    # Rounds: the episodes that diverged in one round are redrawn in the next, each in a
    # task of its own (so a cloth redraw too runs first in a fresh process).
    while items:
        redraw = []
        for ep in record(items):
            if isinstance(ep, Diverged):
                if ep.attempt >= MAX_REDRAWS:
                    raise SimulationDiverged(
                        f"episode {ep.index} diverged in {ep.attempt + 1} draws in a row; last: {ep.reason}. "
                        "The scene's physics settings (--param) are likely unstable"
                    )
                print(f"warning: episode {ep.index}: {ep.reason}; redrawing it", file=sys.stderr)
                redraw.append((ep.index, ep.attempt + 1))
                continue
            writer.write_episode(ep.index, ep.images, ep.actions, ep.particles, seed=ep.seed)
            written += 1
            bar.update(1)
            if stop_after is not None and written >= stop_after and writer.pending:
                return False
        items = redraw
    return True

# ---------------------------------------------------------------- command line
def _param(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``collect``."""
    parser.add_argument("--scene", required=True, choices=sorted(SCENES), help="which scene")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes E")
    parser.add_argument("--frames", type=int, required=True, help="frames per episode T (T-1 actions)")
    parser.add_argument("--out", required=True, help="output HDF5 file (written as OUT.partial until complete)")
    parser.add_argument("--seed", type=int, default=0, help="collection seed; episode i's seed derives from it and i")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (results do not depend on it)")
    parser.add_argument("--image-size", type=int, default=224, help="observation size in pixels (square)")
    parser.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field of the scene's config (JSON value), e.g. settle_steps=100; repeatable",
    )
    parser.add_argument("--random-fraction", type=float, default=PolicyConfig.random_fraction, help="share of uniformly random actions")
    parser.add_argument("--compression", choices=["gzip", "lzf"], default="gzip", help="image chunk compression")
    add_ray_argument(parser, "the data set", "; instead of --workers processes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    # Stops after N new episodes, leaving OUT.partial as an interruption would (for tests).
    parser.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    """Run ``collect``; returns the exit status."""
    try:
        cfg = CollectConfig(
            scene=args.scene,
            episodes=args.episodes,
            frames=args.frames,
            out=args.out,
            seed=args.seed,
            workers=args.workers,
            image_size=args.image_size,
            scene_params=dict(args.param),
            random_fraction=args.random_fraction,
            compression=args.compression,
            ray=args.ray,
        )
        path = collect(cfg, progress=not args.no_progress, stop_after=args.stop_after)
    except (ValueError, TypeError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimulationDiverged as exc:
        print(f"error: {exc}; the episodes written so far stay in {args.out}.partial", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"interrupted: re-run the same command to resume {args.out}.partial", file=sys.stderr)
        return 130
    if path is None:
        print(f"stopped early; {args.out}.partial can be resumed", file=sys.stderr)
        return 1
    print(f"{path}: complete")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_runner.collect", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
