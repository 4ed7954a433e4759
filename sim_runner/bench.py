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
"""

from __future__ import annotations

import argparse
import concurrent.futures
import importlib.util
import json
import logging
import math
import multiprocessing
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

import client
from client import ClientError, PlannerClient, RetryPolicy
from client.results import ModelInfo
from sim_runner.baselines import NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS, BaselineSpec, run_baseline
from sim_runner.episode import CD_UNITS_PER_METRE, GOAL_MODES, EpisodeSpec, GoalSource, PlannerSettings, run_episode
from sim_runner.tables import (
    BaselineStats,
    CellStats,
    baseline_stats,
    cell_stats,
    encoder_note,
    goals_note,
    markdown_table,
    record_ratio,
    timing_markdown,
    timing_summary,
)
from wmvae.planning.registry import PLANNERS, parse_options

log = logging.getLogger(__name__)

RESULTS_FILE = "results.jsonl"
TABLE_FILE = "table.md"
PLOT_FILE = "cd_vs_w.png"
SUMMARY_FILE = "summary.json"
PAPER_WEIGHTS = (0.0, 0.125, 0.25, 0.375, 0.5)


@dataclass
class BenchConfig:
    """Everything a benchmark run needs (the CLI options, typed)."""

    server: str
    out: Path
    scenes: tuple[str, ...] = ("granular", "rope", "cloth")
    weights: tuple[float, ...] = PAPER_WEIGHTS
    episodes: int = 5
    seed: int = 0
    clients: int = 1
    settings: PlannerSettings = field(default_factory=PlannerSettings)
    scene_kwargs: tuple[tuple[str, Any], ...] = ()
    figures: bool = True
    gif: bool = False
    video: bool = False
    timeout_s: float = 600.0
    retries: int = 5
    wait_s: float = 0.0
    """Wait this long for a starting server to become ready (0: it must answer now)."""
    goals: str = "teleport"
    """Where starts and goals come from: ``teleport`` or ``episode`` (see the module docstring)."""
    goal_data: tuple[Path, ...] = ()
    """Episode goals: the held-out data sets, one per scene."""
    goal_steps: int = 3
    """Episode goals: K, the goal is frame K of the held-out episode."""
    baselines: bool = True
    """Also run the planner-free baselines on the same start/goal pairs."""
    _goal_sources: dict[str, GoalSource] = field(default_factory=dict, init=False, repr=False, compare=False)

    def goal_sources(self) -> dict[str, GoalSource]:
        """Every scene's goal source; episode goals validate (and hash) their data sets once."""
        if not self._goal_sources:
            self._goal_sources = resolve_goal_sources(self)
        return self._goal_sources

    def specs(self) -> list[EpisodeSpec]:
        """Every episode, ordered episode-major so that a partial run covers every cell."""
        sources = self.goal_sources()
        return [
            EpisodeSpec(scene, float(w), e, self.seed, self.settings, scene_kwargs=self.scene_kwargs, goal=sources[scene])
            for e in range(self.episodes)
            for scene in self.scenes
            for w in self.weights
        ]

    @property
    def baseline_methods(self) -> tuple[str, ...]:
        if not self.baselines:
            return ()
        return (NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS) if self.goals == "episode" else (NO_ACTION, RANDOM_POLICY)

    def baseline_specs(self, env_actions: dict[str, int]) -> list[BaselineSpec]:
        """The baselines of every scene and episode; ``env_actions``: each scene's MPC budget in
        environment actions (budget x the served model's frameskip)."""
        sources = self.goal_sources()
        out = []
        for e in range(self.episodes):
            for scene in self.scenes:
                spec = EpisodeSpec(scene, 0.0, e, self.seed, self.settings, scene_kwargs=self.scene_kwargs, goal=sources[scene])
                out += [BaselineSpec.for_episode(spec, m, env_actions.get(scene, self.settings.budget)) for m in self.baseline_methods]
        return out


def resolve_goal_sources(cfg: BenchConfig) -> dict[str, GoalSource]:
    """Each scene's goal source; ValueError naming the bad value when the goal options do not fit."""
    if cfg.goals not in GOAL_MODES:
        raise ValueError(f"--goals must be one of {', '.join(GOAL_MODES)}, got {cfg.goals!r}")
    if cfg.goals == "teleport":
        if cfg.goal_data:
            raise ValueError(f"--goal-data {cfg.goal_data[0]} is only read with --goals episode (teleported goals come from the scene)")
        return {scene: GoalSource() for scene in cfg.scenes}
    if not cfg.goal_data:
        raise ValueError(
            "--goals episode needs --goal-data HELDOUT.h5: a data set collected by `wmvae collect` "
            "(ideally with another --seed than the training data), one per scene"
        )
    if cfg.goal_steps < 1:
        raise ValueError(f"--goal-steps must be >= 1, got {cfg.goal_steps}")
    from sim_runner.goals import check_goal_data, unmoved_episodes
    from wmvae.data import open_dataset

    sources: dict[str, GoalSource] = {}
    for path in cfg.goal_data:
        with open_dataset(path) as ds:
            check_goal_data(ds, tuple(cfg.scenes), cfg.episodes, cfg.goal_steps, dict(cfg.scene_kwargs))
            if ds.scene in sources:
                raise ValueError(f"--goal-data {sources[ds.scene].data} and {path} both hold {ds.scene!r} episodes: give one file per scene")
            unmoved = unmoved_episodes(ds, cfg.episodes, cfg.goal_steps)
            if unmoved:
                log.warning(
                    "%s: in episode(s) %s the first %d recorded actions barely moved the object: goal = start, "
                    "so their final/start ratio is undefined", path, ", ".join(map(str, unmoved)), cfg.goal_steps,
                )
            log.info("hashing the goal data %s", path)
            sources[ds.scene] = GoalSource("episode", str(path), ds.content_sha256(), int(cfg.goal_steps))
    missing = [scene for scene in cfg.scenes if scene not in sources]
    if missing:
        raise ValueError(
            f"--scenes includes {', '.join(missing)}, but no --goal-data file holds {'its' if len(missing) == 1 else 'their'} "
            "episodes: give one held-out data set per scene"
        )
    return sources


@dataclass
class BenchReport:
    """What a benchmark run produced."""

    out: Path
    cells: list[CellStats]
    ran: int
    skipped: int
    failed: int
    wall_s: float
    files: dict[str, str]
    encoders: dict[str, str]
    baselines: list[BaselineStats] = field(default_factory=list)
    baselines_ran: int = 0
    baselines_skipped: int = 0
    baselines_failed: int = 0


# ---------------------------------------------------------------------- results file
def load_results(path: Path) -> dict[str, dict]:
    """The finished episodes in a results JSONL, by key (a torn last line is ignored)."""
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s: ignoring an unreadable line (an interrupted write?)", path)
            continue
        if isinstance(record, dict) and "key" in record and "final_cd" in record:
            out[record["key"]] = record
    return out


class ResultsWriter:
    """Appends one JSON line per finished episode; thread-safe; each line flushed and fsynced."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        path.parent.mkdir(parents=True, exist_ok=True)
        # A torn last line (killed mid-write) must not swallow the next record.
        if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            with path.open("ab") as f:
                f.write(b"\n")

    def append(self, record: dict) -> None:
        import os

        line = json.dumps(strict_json(record), separators=(",", ":"), allow_nan=False) + "\n"
        with self._lock, self.path.open("a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


# ---------------------------------------------------------------------- running
def _isolated_episode(
    url: str, client_kwargs: dict, spec: EpisodeSpec, out: str, figures: bool, gif: bool, video: bool, label: str
) -> dict:
    """Run one episode in this (fresh) process: for scenes that replay exactly only there."""
    with client.connect(url, **client_kwargs) as planner:
        return run_episode(planner, spec, out_dir=Path(out), figures=figures, gif=gif, video=video, encoder_label=label).to_dict()


def _isolated_baseline(spec: BaselineSpec) -> dict:
    """Run one baseline in this (fresh) process (see :func:`_isolated_episode`)."""
    return run_baseline(spec).to_dict()


def _needs_fresh_process(scene: str) -> bool:
    from sim_runner.scenes import SCENES

    cls = SCENES.get(scene)
    return bool(getattr(cls, "fresh_process_per_episode", False))


def check_models(planner: PlannerClient, scenes: Iterable[str]) -> dict[str, ModelInfo]:
    """The served model of every scene; ValueError naming the missing ones and what is loaded."""
    infos = planner.models()
    found: dict[str, ModelInfo] = {}
    missing = []
    for scene in scenes:
        match = next((i for i in infos if i.name == scene), None) or next((i for i in infos if i.scene == scene), None)
        if match is None:
            missing.append(scene)
        else:
            found[scene] = match
    if missing:
        loaded = ", ".join(sorted(i.name for i in infos)) or "none"
        raise ValueError(
            f"the server at {planner.url} has no model loaded for scene(s) {', '.join(missing)} (loaded: {loaded}); "
            "serve a checkpoint trained on each scene, or pass --scenes with the loaded ones"
        )
    return found


def env_actions_per_episode(settings: PlannerSettings, models: dict[str, ModelInfo]) -> dict[str, int]:
    """Each scene's MPC budget in environment actions: budget model steps x the model's frameskip."""
    out = {}
    for scene, info in models.items():
        frameskip = info.extra.get("frameskip")
        if not frameskip and info.extra.get("step_action_dim") and info.action_dim:
            frameskip = int(info.extra["step_action_dim"]) // int(info.action_dim)
        out[scene] = settings.budget * max(1, int(frameskip or 1))
    return out


def run_baselines(cfg: BenchConfig, specs: list[BaselineSpec], writer: ResultsWriter) -> tuple[int, int]:
    """Run the baseline episodes ``specs`` and append their records; returns (ran, failed).

    A ValueError (a start that does not match its recording, a bad data set) is raised at
    once: every other episode would fail the same way.
    """
    ran = failed = 0
    for i, spec in enumerate(specs):
        try:
            if _needs_fresh_process(spec.scene):
                ctx = multiprocessing.get_context("spawn")
                with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    record = pool.submit(_isolated_baseline, spec).result()
            else:
                record = run_baseline(spec).to_dict()
        except ValueError:
            raise
        except Exception as exc:  # a simulator failure of one episode: record it, go on
            failed += 1
            log.error("%s %s baseline, episode %d failed: %s", spec.scene, spec.method, spec.episode, exc)
            continue
        writer.append(record)
        ran += 1
        log.info(
            "[baseline %d/%d] %s %s ep %d: CD %.2f -> %.2f mm", i + 1, len(specs), spec.scene, spec.method, spec.episode,
            record["initial_cd"] * CD_UNITS_PER_METRE, record["final_cd"] * CD_UNITS_PER_METRE,
        )
    return ran, failed


def run_bench(cfg: BenchConfig, *, planner: PlannerClient | None = None) -> BenchReport:
    """Run (or resume) the benchmark of ``cfg`` and write its table, plot and summary."""
    t_start = time.perf_counter()
    # Goal data are checked before the server is contacted: a bad file needs no server to be told.
    cfg.goal_sources()
    cfg.out.mkdir(parents=True, exist_ok=True)
    retry = RetryPolicy(max_attempts=max(1, cfg.retries))
    client_kwargs = {"timeout_s": cfg.timeout_s, "retry": retry}
    own = planner is None
    planner = planner or client.connect(cfg.server, **client_kwargs)
    try:
        if cfg.wait_s > 0:
            planner.wait_ready(timeout_s=cfg.wait_s)
        else:
            health = planner.health(timeout_s=10)
            if not health.live:
                raise client.ServerUnavailable(planner.url, "no answer to the health check (start it first, or pass --wait SECONDS)")
            if not health.ready:
                # Alive but loading or warming up its models: that is worth waiting for.
                planner.wait_ready(timeout_s=300)
        models = check_models(planner, cfg.scenes)
        encoders = {scene: info.encoder_label for scene, info in models.items()}
        for scene, info in models.items():
            if info.random_init_encoder:
                log.warning("%s: the served model uses a RANDOM-INIT encoder (%s); results say so", scene, info.encoder_weights)

        results_path = cfg.out / RESULTS_FILE
        done = load_results(results_path)
        writer = ResultsWriter(results_path)
        env_actions = env_actions_per_episode(cfg.settings, models)
        # Baselines first: seconds of simulation, and a start that does not match its
        # recording shows up before any planning time is spent.
        baseline_specs = cfg.baseline_specs(env_actions)
        baseline_todo = [b for b in baseline_specs if b.key not in done]
        t_base = time.perf_counter()
        baselines_ran, baselines_failed = run_baselines(cfg, baseline_todo, writer)
        baseline_wall = time.perf_counter() - t_base

        specs = cfg.specs()
        todo = [s for s in specs if s.key not in done]
        skipped = len(specs) - len(todo)
        if skipped:
            log.info("resuming: %d of %d episodes already in %s", skipped, len(specs), results_path)
        failed = 0
        lock = threading.Lock()
        progress = {"n": 0}

        def one(spec: EpisodeSpec) -> dict:
            label = encoders.get(spec.scene, "")
            if _needs_fresh_process(spec.scene):
                ctx = multiprocessing.get_context("spawn")
                with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    record = pool.submit(_isolated_episode, cfg.server, client_kwargs, spec, str(cfg.out), cfg.figures, cfg.gif, cfg.video, label).result()
            else:
                record = run_episode(planner, spec, out_dir=cfg.out, figures=cfg.figures, gif=cfg.gif, video=cfg.video, encoder_label=label).to_dict()
            writer.append(record)
            with lock:
                progress["n"] += 1
                t = record["timings"]
                log.info(
                    "[%d/%d] %s w=%g ep %d: CD %.2f -> %.2f mm (%.1f s: sim %.1f, plan %.1f, transport %.2f)",
                    progress["n"], len(todo), spec.scene, spec.novelty_weight, spec.episode,
                    record["initial_cd"] * CD_UNITS_PER_METRE, record["final_cd"] * CD_UNITS_PER_METRE,
                    t["wall_s"], t["simulation_s"], t["planning_s"], t["transport_s"],
                )
            return record

        t_run = time.perf_counter()
        errors: list[BaseException] = []
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, cfg.clients), thread_name_prefix="episode") as pool:
            futures = {pool.submit(one, spec): spec for spec in todo}
            try:
                for fut in concurrent.futures.as_completed(futures):
                    exc = fut.exception()
                    if exc is not None:
                        failed += 1
                        errors.append(exc)
                        spec = futures[fut]
                        log.error("%s w=%g episode %d failed: %s", spec.scene, spec.novelty_weight, spec.episode, exc)
                        if isinstance(exc, (client.ServerUnavailable, ValueError)):
                            # The server went away, or the request is wrong: every other
                            # episode would fail the same way.
                            for f in futures:
                                f.cancel()
                            break
            except KeyboardInterrupt:
                for f in futures:
                    f.cancel()
                raise
        run_wall = time.perf_counter() - t_run
        if errors and isinstance(errors[0], (client.ServerUnavailable, ValueError)):
            raise errors[0]

        report = write_report(
            cfg, encoders, {k: v for k, v in models.items()}, run_wall_s=run_wall, ran=len(todo) - failed, failed=failed, skipped=skipped,
            baseline_runs={
                "ran": baselines_ran, "skipped": len(baseline_specs) - len(baseline_todo), "failed": baselines_failed, "wall_s": baseline_wall,
            },
        )
        report.wall_s = time.perf_counter() - t_start
        return report
    finally:
        if own:
            planner.close()


def write_report(
    cfg: BenchConfig,
    encoders: dict[str, str],
    models: dict[str, ModelInfo],
    *,
    run_wall_s: float,
    ran: int,
    failed: int,
    skipped: int,
    baseline_runs: dict[str, Any] | None = None,
) -> BenchReport:
    """Aggregate the results of ``cfg``'s episodes into table.md, cd_vs_w.png and summary.json."""
    from sim_runner.figures import plot_cd_against_weight

    records = load_results(cfg.out / RESULTS_FILE)
    wanted = {s.key: s for s in cfg.specs()}
    mine = [records[k] for k in wanted if k in records]
    cells = []
    for scene in cfg.scenes:
        for w in cfg.weights:
            rows = [r for r in mine if r["scene"] == scene and abs(r["novelty_weight"] - w) < 1e-9]
            cells.append(cell_stats(scene, w, [r["final_cd"] for r in rows], [r["initial_cd"] for r in rows], [record_ratio(r) for r in rows]))
    baselines = []
    if cfg.baselines:
        env_actions = env_actions_per_episode(cfg.settings, models)
        wanted_baselines = cfg.baseline_specs(env_actions)
        for scene in cfg.scenes:
            for method in cfg.baseline_methods:
                rows = [records[b.key] for b in wanted_baselines if b.scene == scene and b.method == method and b.key in records]
                baselines.append(
                    baseline_stats(method, scene, [r["final_cd"] for r in rows], [r["initial_cd"] for r in rows], [record_ratio(r) for r in rows])
                )
    sources = cfg.goal_sources()
    table = markdown_table(cells, cfg.scenes, cfg.weights, encoders, cfg.settings, baselines=baselines, goals=goals_note(sources))
    timing = timing_summary(mine, run_wall_s=run_wall_s, clients=cfg.clients, ran=ran)
    table += "\n" + timing_markdown(timing) + "\n"
    (cfg.out / TABLE_FILE).write_text(table)

    per_scene = {
        scene: [(c.w, c.mean * CD_UNITS_PER_METRE, c.ci_low * CD_UNITS_PER_METRE, c.ci_high * CD_UNITS_PER_METRE, c.n) for c in cells if c.scene == scene and c.n]
        for scene in cfg.scenes
    }
    plot = cfg.out / PLOT_FILE
    title = f"Chamfer distance against novelty weight w. {encoder_note(encoders)}"
    scene_plots = {}
    if any(per_scene.values()):
        plot_cd_against_weight({k: v for k, v in per_scene.items() if v}, plot, title=title)
        if len(cfg.scenes) > 1:
            for scene, rows in per_scene.items():
                if rows:
                    path = cfg.out / f"cd_vs_w_{scene}.png"
                    scene_plots[f"plot_{scene}"] = str(plot_cd_against_weight({scene: rows}, path, title=f"{scene}: {encoder_note({scene: encoders.get(scene, '')})}"))
    summary = {
        "server": cfg.server,
        "scenes": list(cfg.scenes),
        "weights": list(cfg.weights),
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "clients": cfg.clients,
        "settings": asdict(cfg.settings),
        "scene_kwargs": dict(cfg.scene_kwargs),
        "encoders": encoders,
        "models": {scene: _model_dict(info) for scene, info in models.items()},
        "goals": {
            "mode": cfg.goals,
            "steps": cfg.goal_steps if cfg.goals == "episode" else None,
            "sources": {scene: g.to_dict() for scene, g in sources.items()},
        },
        "cells": [asdict(c) for c in cells],
        "baselines": [asdict(b) for b in baselines],
        "timing": timing,
        "ran": ran,
        "failed": failed,
        "skipped": skipped,
        "baseline_runs": baseline_runs or {},
    }
    (cfg.out / SUMMARY_FILE).write_text(json.dumps(strict_json(summary), indent=1, allow_nan=False))
    files = {"results": str(cfg.out / RESULTS_FILE), "table": str(cfg.out / TABLE_FILE), "summary": str(cfg.out / SUMMARY_FILE)}
    if plot.exists():
        files["plot"] = str(plot)
    files.update(scene_plots)
    b = baseline_runs or {}
    return BenchReport(
        cfg.out, cells, ran, skipped, failed, run_wall_s, files, encoders, baselines,
        int(b.get("ran", 0)), int(b.get("skipped", 0)), int(b.get("failed", 0)),
    )


def _model_dict(info: ModelInfo) -> dict:
    d = asdict(info)
    for k in ("action_low", "action_high"):
        if d.get(k) is not None:
            d[k] = [float(v) for v in d[k]]
    return d


def strict_json(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as plain lists and numbers, and NaN / inf as
    null: the files stay valid JSON for any reader, not only Python's."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


# ---------------------------------------------------------------------- CLI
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = PlannerSettings()
    parser.add_argument("--server", required=True, help="planner server URL: http://HOST:PORT or grpc://HOST:PORT")
    parser.add_argument("--scenes", type=_names, default=("granular", "rope", "cloth"), help="comma-separated scenes (default: granular,rope,cloth)")
    parser.add_argument("--weights", type=_floats, default=PAPER_WEIGHTS, help="comma-separated novelty weights w (default: the paper's 0,0.125,0.25,0.375,0.5)")
    parser.add_argument("--episodes", type=int, default=5, help="start/goal pairs per (scene, w) (default 5, as the paper)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the start/goal pairs and of the CEM (default 0)")
    parser.add_argument("--out", type=Path, default=Path("bench_out"), help="output folder; its results.jsonl makes the run resumable (default bench_out)")
    parser.add_argument("--clients", type=int, default=1, help="episodes in flight at once, sharing the server's batches (default 1)")
    parser.add_argument("--planner", default=d.planner, help=f"the server's planner: {', '.join(PLANNERS)} (default {d.planner})")
    parser.add_argument(
        "--planner-option", type=_param, action="append", default=[], metavar="KEY=VALUE",
        help="an option of the planner, e.g. noise_beta=2 for icem; repeatable",
    )
    parser.add_argument("--horizon", type=int, default=d.horizon, help=f"CEM horizon in model steps (default {d.horizon})")
    parser.add_argument("--samples", type=int, default=d.samples, help=f"CEM samples per iteration (default {d.samples})")
    parser.add_argument("--topk", type=int, default=d.topk, help=f"CEM elites (default {d.topk})")
    parser.add_argument("--iterations", type=int, default=d.iterations, help=f"CEM iterations per plan (default {d.iterations})")
    parser.add_argument("--actions-per-plan", type=int, default=d.actions_per_plan, help=f"actions executed per plan before re-planning (default {d.actions_per_plan})")
    parser.add_argument("--budget", type=int, default=d.budget, help=f"actions per episode (default {d.budget})")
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


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.clients < 1:
        raise ValueError(f"--clients must be >= 1, got {args.clients}")
    if args.video and importlib.util.find_spec("cv2") is None:
        raise ValueError('--video needs opencv-python-headless: pip install -e ".[video]"')
    try:
        parse_options(args.planner, dict(args.planner_option))
    except ValueError as exc:
        raise ValueError(f"--planner {args.planner} --planner-option: {exc}") from None
    settings = PlannerSettings(
        horizon=args.horizon, samples=args.samples, topk=args.topk, iterations=args.iterations,
        actions_per_plan=args.actions_per_plan, budget=args.budget, planner=args.planner, shrink_horizon=args.shrink_horizon,
        planner_options=tuple(sorted((k, float(v)) for k, v in args.planner_option)),
    )
    params = dict(args.scene_param)
    if args.image_size:
        params["image_size"] = int(args.image_size)
    scene_kwargs = tuple(sorted(params.items()))
    return BenchConfig(
        server=args.server, out=args.out, scenes=tuple(args.scenes), weights=tuple(args.weights), episodes=args.episodes,
        seed=args.seed, clients=args.clients, settings=settings, scene_kwargs=scene_kwargs, figures=not args.no_figures,
        gif=args.gif, video=args.video, timeout_s=args.timeout, retries=args.retries, wait_s=args.wait,
        goals=args.goals, goal_data=tuple(args.goal_data), goal_steps=args.goal_steps, baselines=args.baselines,
    )


def verdict_lines(report: BenchReport) -> list[str]:
    """One plain sentence per (scene, w): does MPC end nearer the goal than doing nothing?

    "Beats" means the 95 % interval of the mean final / start ratio lies below 1 (no action's
    ratio) and the mean final CD lies below the random policy's interval.
    """
    base = {(b.scene, b.method): b for b in report.baselines if b.n}
    lines = []
    for c in report.cells:
        if not c.n:
            continue
        random_row = base.get((c.scene, RANDOM_POLICY))
        below_nothing = c.ratio_n > 1 and c.ratio_ci_high < 1.0
        below_random = random_row is None or c.mean < random_row.ci_low
        if below_nothing and below_random:
            word = "beats doing nothing" + ("" if random_row is None else " and the random policy")
        elif c.ratio_mean < 1.0:
            word = "ends nearer the goal than doing nothing on average, but not significantly"
        else:
            word = "does NOT beat doing nothing"
        lines.append(
            f"{c.scene}, w={c.w:g}: MPC {word} (final/start {c.ratio_mean:.2f} [{c.ratio_ci_low:.2f}, {c.ratio_ci_high:.2f}], "
            f"n={c.n}" + ("" if random_row is None else f"; random policy {random_row.ratio_mean:.2f}") + ")"
        )
    return lines


def print_report(report: BenchReport, stream: Any = None) -> None:
    stream = stream or sys.stdout
    print((report.out / TABLE_FILE).read_text(), file=stream)
    for line in verdict_lines(report):
        print(line, file=stream)
    print(f"{report.ran} episodes run, {report.skipped} reused, {report.failed} failed.", file=stream)
    if report.baselines:
        print(f"{report.baselines_ran} baseline episodes run, {report.baselines_skipped} reused, {report.baselines_failed} failed.", file=stream)
    for name, path in report.files.items():
        print(f"  {name:<8} {path}", file=stream)
    strips = report.out / "episodes"
    if strips.is_dir():
        print(f"  {'strips':<8} {strips}/SCENE/wW/epNNN.png (true vs decoded predicted frames, goal last)", file=stream)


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
