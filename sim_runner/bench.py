"""``wmvae bench``: MPC episodes for every (scene, w) against a server, the paper's tables.

Every (scene, w) cell runs over the same seeded start/goal pairs (episode ``e`` of a scene
has the same start and goal for every w), with ``--clients`` episodes in flight at once;
their plans share the server's batches. Finished episodes are appended to
``OUT/results.jsonl`` as they end, and an episode whose key (scene, w, index, seed,
settings, goal source) is already there is not rerun, so an interrupted benchmark resumes.

Goals (``--goals``):

- ``teleport`` (default, DINO-WM's protocol): a seeded reset and the scene's
  ``sample_goal``, a teleported state that may be unreachable by pushing.
- ``episode``: reachable goals from a held-out data set (``--goal-data HELDOUT.h5``, a
  ``wmvae collect`` file, ideally collected with another ``--seed`` than the training
  data; repeat the option for one file per scene). Benchmark episode ``e`` starts at
  frame 0 of held-out episode ``e`` (the scene rebuilt from the file's recorded scene
  config and reset with the episode's recorded seed; the reset must reproduce the
  recorded particles) and aims at its frame ``--goal-steps K`` (default 3). Results are
  keyed by the goal mode, the file's content sha256 and K, so modes never mix.

Baselines (``--baselines``, the default; ``--no-baselines`` skips them) run in this
process on the simulator alone, on the same start/goal pairs: ``no action`` (final CD =
start CD), ``random policy`` (the data-collection policy of :mod:`sim_runner.policy` for as
many environment actions as the MPC budget, seeded from the episode, not from w) and,
with episode goals, ``recorded actions`` (the held-out episode's actions 0..K-1, an
oracle). ``wmvae collect`` executes the float32 actions it stores, so rigid scenes replay
them exactly (final CD 0); a granular heap amplifies even float rounding, so data sets
collected before that change replay with a few mm of drift. Baselines are
resumable like the MPC episodes and appear as extra rows of the tables.

Every record carries ``cd_ratio`` = final CD / start CD; the tables show its mean and 95%
t-interval next to the Chamfer distance's.

Outputs in OUT/: ``results.jsonl``, ``table.md`` (Tables I and III: mean Chamfer
distance, std and 95% t-interval per scene and w, the best per scene in bold, the mean
final/start ratio, the baselines), ``cd_vs_w.png`` (Fig. 5), ``summary.json`` (the
numbers, the goal source, the served models' encoder weights and the timing split), and
per MPC episode ``episodes/SCENE/wW/epNNN.{json,png}`` (Fig. 6 strips).

This module is the command line; the command's pieces are :mod:`sim_runner.bench_config`
(the run's cells and goal sources), :mod:`sim_runner.bench_run` (the run loop),
:mod:`sim_runner.bench_results` (the results file) and :mod:`sim_runner.bench_report` (the
table, plots and summary), and their names are importable from here too.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

from client import ClientError
from sim_runner.bench_config import PAPER_WEIGHTS, BenchConfig, env_actions_per_episode, resolve_goal_sources
from sim_runner.bench_report import (
    PLOT_FILE,
    SUMMARY_FILE,
    TABLE_FILE,
    BenchReport,
    print_report,
    verdict_lines,
    write_report,
)
from sim_runner.bench_results import RESULTS_FILE, ResultsWriter, load_results, strict_json
from sim_runner.bench_run import check_models, run_baselines, run_bench
from sim_runner.episode_spec import GOAL_MODES, PlannerSettings
from sim_runner.fanout import add_ray_argument
from wmvae.planning.problem import NOVELTY_SCALES
from wmvae.planning.registry import PLANNERS, parse_options

def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"weights must be finite numbers >= 0, got {text!r}")
    return values


def _param(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        return key.strip(), value


def _names(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise argparse.ArgumentTypeError("expected at least one name")
    return values


def add_settings_arguments(parser: argparse.ArgumentParser, d: PlannerSettings) -> None:
    """The CEM and MPC sizes of :class:`PlannerSettings` as options, defaulting to ``d``'s
    (``wmvae demo`` offers the same ones)."""
    parser.add_argument("--horizon", type=int, default=d.horizon, help=f"CEM horizon in model steps (default {d.horizon})")
    parser.add_argument("--samples", type=int, default=d.samples, help=f"CEM samples per iteration (default {d.samples})")
    parser.add_argument("--topk", type=int, default=d.topk, help=f"CEM elites (default {d.topk})")
    parser.add_argument("--iterations", type=int, default=d.iterations, help=f"CEM iterations per plan (default {d.iterations})")
    parser.add_argument("--actions-per-plan", type=int, default=d.actions_per_plan, help=f"actions executed per plan before re-planning (default {d.actions_per_plan})")
    parser.add_argument("--budget", type=int, default=d.budget, help=f"actions per episode (default {d.budget})")


def settings_from_args(args: argparse.Namespace, **more: Any) -> PlannerSettings:
    """The :class:`PlannerSettings` of :func:`add_settings_arguments`' options, and ``more``."""
    return PlannerSettings(
        horizon=args.horizon, samples=args.samples, topk=args.topk, iterations=args.iterations,
        actions_per_plan=args.actions_per_plan, budget=args.budget, **more,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = PlannerSettings()
    parser.add_argument("--server", required=True, help="planner server URL: http://HOST:PORT or grpc://HOST:PORT")
    parser.add_argument("--scenes", type=_names, default=("granular", "rope", "cloth"), help="comma-separated scenes (default: granular,rope,cloth)")
    parser.add_argument("--weights", type=_floats, default=PAPER_WEIGHTS, help="comma-separated novelty weights w (default: the paper's 0,0.125,0.25,0.375,0.5)")
    parser.add_argument("--episodes", type=int, default=5, help="start/goal pairs per (scene, w) (default 5, as the paper)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the start/goal pairs and of the CEM (default 0)")
    parser.add_argument("--out", type=Path, default=Path("bench_out"), help="output folder; its results.jsonl makes the run resumable (default bench_out)")
    parser.add_argument("--clients", type=int, default=None,
                        help="episodes in flight at once, sharing the server's batches (default 1; with --ray, the cluster's CPUs)")
    parser.add_argument("--planner", default=d.planner, help=f"the server's planner: {', '.join(PLANNERS)} (default {d.planner})")
    parser.add_argument(
        "--planner-option", type=_param, action="append", default=[], metavar="KEY=VALUE",
        help="an option of the planner, e.g. noise_beta=2 for icem; repeatable",
    )
    add_settings_arguments(parser, d)
    parser.add_argument(
        "--no-elite-memory", dest="elite_memory", action="store_false",
        help="do not send a plan's kept elites (icem's; gd's with keep_elites) back with the next plan: "
        "iCEM without its elite memory across MPC steps",
    )
    parser.add_argument(
        "--novelty-scale", choices=NOVELTY_SCALES, default=d.novelty_scale,
        help="how the server reads each w: raw (eq. 4, the paper's; default), train_mean (in units of the model's mean "
        "training novelty) or calibrated (w x the start's goal cost per step of typical novelty: one w for every scene)",
    )
    parser.add_argument("--shrink-horizon", action="store_true",
                        help="plan only as far as the budget left (horizon min(--horizon, actions left)); default: fixed, as DINO-WM")
    parser.add_argument("--image-size", type=int, default=None, help="render the scenes at this size (default: the scene's; match the training data)")
    parser.add_argument(
        "--scene-param", type=_param, action="append", default=[], metavar="KEY=VALUE",
        help="override a field of the scenes' config (JSON value), e.g. settle_steps=100; repeatable",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the per-episode strips (saves one rollout call per plan)")
    parser.add_argument("--gif", action="store_true", help="also write an animated GIF per episode")
    parser.add_argument("--video", action="store_true", help="also write a WebM video per episode (needs the video extra: opencv-python-headless)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds one request may take (default 600)")
    parser.add_argument("--retries", type=int, default=5, help="attempts per request on 429 / 503 / connection failures (default 5)")
    parser.add_argument("--wait", type=float, default=0.0, help="seconds to wait for a starting server to become ready (default 0: fail at once)")
    parser.add_argument(
        "--goals", choices=GOAL_MODES, default="teleport",
        help="where starts and goals come from: teleport (the scene's sample_goal, DINO-WM's protocol; default) or "
        "episode (frame 0 and frame K of held-out episodes: reachable goals; needs --goal-data)",
    )
    parser.add_argument(
        "--goal-data", type=Path, action="append", default=[], metavar="HELDOUT.h5",
        help="with --goals episode: a data set collected by `wmvae collect` (ideally with another --seed than the "
        "training data); repeat for one file per scene",
    )
    parser.add_argument("--goal-steps", type=int, default=3, metavar="K", help="with --goals episode: the goal is frame K of the episode (default 3)")
    parser.add_argument(
        "--baselines", action=argparse.BooleanOptionalAction, default=True,
        help="also run the planner-free baselines (no action, random policy, recorded actions with episode goals) "
        "on the same start/goal pairs (default on)",
    )
    parser.add_argument(
        "--record-data", type=Path, default=None, metavar="FILE.h5",
        help="also write the MPC episodes as a training data set (on-policy data; one scene; frames = budget x frameskip + 1; "
        "see sim_runner.bench_record)",
    )
    add_ray_argument(
        parser, "every results row",
        ". Every node must reach --server, and share --out if the episodes write files (figures, --gif, --video, --record-data)",
    )


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.clients is not None and args.clients < 1:
        raise ValueError(f"--clients must be >= 1, got {args.clients}")
    if args.video and importlib.util.find_spec("cv2") is None:
        raise ValueError('--video needs opencv-python-headless: pip install -e ".[video]"')
    try:
        parse_options(args.planner, dict(args.planner_option), args.samples)
    except ValueError as exc:
        raise ValueError(f"--planner {args.planner} --planner-option: {exc}") from None
    settings = settings_from_args(
        args, planner=args.planner, shrink_horizon=args.shrink_horizon, novelty_scale=args.novelty_scale,
        elite_memory=args.elite_memory, planner_options=tuple(sorted((k, float(v)) for k, v in args.planner_option)),
    )
    params = dict(args.scene_param)
    if args.image_size:
        params["image_size"] = int(args.image_size)
    scene_kwargs = tuple(sorted(params.items()))
    return BenchConfig(
        server=args.server, out=args.out, scenes=tuple(args.scenes), weights=tuple(args.weights), episodes=args.episodes,
        seed=args.seed, clients=args.clients if args.clients is not None else (0 if args.ray else 1),
        settings=settings, scene_kwargs=scene_kwargs, figures=not args.no_figures,
        gif=args.gif, video=args.video, timeout_s=args.timeout, retries=args.retries, wait_s=args.wait,
        goals=args.goals, goal_data=tuple(args.goal_data), goal_steps=args.goal_steps, baselines=args.baselines,
        record_data=args.record_data, ray=args.ray,
    )


def quiet_http_logs() -> None:
    """httpx logs every request at INFO: thousands of lines in a benchmark."""
    logging.getLogger("httpx").setLevel(logging.WARNING)
    logging.getLogger("httpcore").setLevel(logging.WARNING)


def run(args: argparse.Namespace) -> int:
    quiet_http_logs()
    cfg = config_from_args(args)
    try:
        report = run_bench(cfg)
    except ClientError as exc:
        # A client error is the user's to act on (server down, overloaded, refused the
        # request): a message, not a traceback.
        print(f"wmvae bench: error: {exc}", file=sys.stderr)
        return 2
    print_report(report)
    return 1 if report.failed or report.baselines_failed else 0


# The command line and the names of the command's pieces, for ``from sim_runner.bench import ...``.
__all__ = [
    "PAPER_WEIGHTS", "PLOT_FILE", "RESULTS_FILE", "SUMMARY_FILE", "TABLE_FILE",
    "BenchConfig", "BenchReport", "ResultsWriter",
    "add_arguments", "add_settings_arguments", "check_models", "config_from_args", "env_actions_per_episode", "load_results", "print_report",
    "quiet_http_logs", "resolve_goal_sources", "run", "run_baselines", "run_bench", "settings_from_args", "strict_json", "verdict_lines",
    "write_report",
]
