"""The run loop of ``wmvae bench``: the served models checked, the missing baselines and MPC
episodes run (``--clients`` at once, in a fresh process for scenes that need one, or as Ray
tasks with ``--ray``) and appended to the results file, then the report written."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import multiprocessing
import threading
import time
from pathlib import Path
from typing import Iterable

import client
from client import PlannerClient, RetryPolicy
from client.results import ModelInfo
from sim_runner.baselines import BaselineSpec, run_baseline
from sim_runner.bench_config import BenchConfig, env_actions_per_episode
from sim_runner.bench_record import check_record_data, write_recorded_data
from sim_runner.bench_report import BenchReport, goals_from_training_data, write_report
from sim_runner.bench_results import RESULTS_FILE, ResultsWriter, load_results
from sim_runner.episode import run_episode
from sim_runner.episode_spec import CD_UNITS_PER_METRE, EpisodeSpec
from sim_runner.fanout import RayFanout

# The command's logger: its lines read the same whichever module of it writes them.
log = logging.getLogger("sim_runner.bench")


def _isolated_episode(
    url: str, client_kwargs: dict, spec: EpisodeSpec, out: str, figures: bool, gif: bool, video: bool, label: str, record_data: bool
) -> dict:
    """Run one episode in this (fresh) process: for scenes that replay exactly only there."""
    with client.connect(url, **client_kwargs) as planner:
        return run_episode(
            planner, spec, out_dir=Path(out), figures=figures, gif=gif, video=video, encoder_label=label, record_data=record_data,
        ).to_dict()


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


def _baseline_outcome(spec: BaselineSpec, isolate: bool = True) -> tuple[BaselineSpec, dict | None, Exception | None]:
    """Run one baseline (with ``isolate``, in a fresh process for the scenes that need one):
    (spec, record, None) or (spec, None, its error)."""
    try:
        if isolate and _needs_fresh_process(spec.scene):
            ctx = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                return spec, pool.submit(_isolated_baseline, spec).result(), None
        return spec, run_baseline(spec).to_dict(), None
    except Exception as exc:
        return spec, None, exc


def run_baselines(cfg: BenchConfig, specs: list[BaselineSpec], writer: ResultsWriter, fanout: RayFanout | None = None) -> tuple[int, int]:
    """Run the baseline episodes ``specs`` (here, or as Ray tasks on ``fanout``) and append their
    records; returns (ran, failed).

    A ValueError (a start that does not match its recording, a bad data set) is raised at
    once: every other episode would fail the same way.
    """
    if fanout is None:
        outcomes = map(_baseline_outcome, specs)
    else:
        # A Ray task of a scene that needs a fresh process gets one (max_calls=1): no nested pool.
        fresh = any(_needs_fresh_process(s.scene) for s in specs)
        outcomes = fanout.map_unordered(_baseline_outcome, [(s, False) for s in specs], fresh=fresh)
    ran = failed = 0
    for i, (spec, record, exc) in enumerate(outcomes):
        if isinstance(exc, ValueError):
            raise exc
        if exc is not None:  # a simulator failure of one episode: record it, go on
            failed += 1
            log.error("%s %s baseline, episode %d failed: %s", spec.scene, spec.method, spec.episode, exc)
            continue
        assert record is not None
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
    check_record_data(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    retry = RetryPolicy(max_attempts=max(1, cfg.retries))
    client_kwargs = {"timeout_s": cfg.timeout_s, "retry": retry}
    own = planner is None
    planner = planner or client.connect(cfg.server, **client_kwargs)
    fanout = None
    try:
        if cfg.ray is not None:
            fanout = RayFanout(cfg.ray)
            if cfg.clients == 0:
                cfg = dataclasses.replace(cfg, clients=fanout.cpus)
            log.info("episodes as Ray tasks: %d CPUs in the cluster, %d episodes in flight", fanout.cpus, cfg.clients)
        models = _served_models(planner, cfg)
        encoders = {scene: info.encoder_label for scene, info in models.items()}

        results_path = cfg.out / RESULTS_FILE
        done = load_results(results_path)
        writer = ResultsWriter(results_path)
        # Baselines first: seconds of simulation, and a start that does not match its
        # recording shows up before any planning time is spent.
        baseline_runs = _run_missing_baselines(cfg, models, done, writer, fanout)

        specs = cfg.specs()
        todo = [s for s in specs if s.key not in done]
        skipped = len(specs) - len(todo)
        if skipped:
            log.info("resuming: %d of %d episodes already in %s", skipped, len(specs), results_path)
        t_run = time.perf_counter()
        failed = _run_episodes(cfg, planner, todo, writer, encoders, client_kwargs, fanout)
        run_wall = time.perf_counter() - t_run
        if cfg.record_data is not None and failed:
            log.warning("--record-data %s not written: %d episode(s) failed; rerun the same command to finish them", cfg.record_data, failed)
        elif cfg.record_data is not None:
            info = models.get(cfg.scenes[0])
            write_recorded_data(cfg, model={"name": info.name, "checkpoint": Path(info.checkpoint).name, "encoder_weights": info.encoder_weights} if info else {})

        report = write_report(
            cfg, encoders, {k: v for k, v in models.items()}, run_wall_s=run_wall, ran=len(todo) - failed, failed=failed, skipped=skipped,
            baseline_runs=baseline_runs,
        )
        report.wall_s = time.perf_counter() - t_start
        for line in fanout.throughput_lines("tasks") if fanout else []:
            log.info("%s", line)
        return report
    finally:
        if own:
            planner.close()


def _served_models(planner: PlannerClient, cfg: BenchConfig) -> dict[str, ModelInfo]:
    """Wait for the server as ``cfg`` asks, then its model of every scene (warning of random-init encoders)."""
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
    for scene, info in models.items():
        if info.random_init_encoder:
            log.warning("%s: the served model uses a RANDOM-INIT encoder (%s); results say so", scene, info.encoder_weights)
    for scene in sorted(goals_from_training_data(cfg.goal_sources(), models)):
        log.warning(
            "%s: --goal-data %s is the data set the served model was trained on: its starts and goals are not "
            "held out; results say so", scene, cfg.goal_sources()[scene].data,
        )
    return models


def _run_missing_baselines(
    cfg: BenchConfig, models: dict[str, ModelInfo], done: dict[str, dict], writer: ResultsWriter, fanout: RayFanout | None
) -> dict[str, float]:
    """Run the baselines not yet in the results file; returns the counts and wall time that
    summary.json records under ``baseline_runs``."""
    env_actions = env_actions_per_episode(cfg.settings, models)
    baseline_specs = cfg.baseline_specs(env_actions)
    baseline_todo = [b for b in baseline_specs if b.key not in done]
    t_base = time.perf_counter()
    baselines_ran, baselines_failed = run_baselines(cfg, baseline_todo, writer, fanout)
    baseline_wall = time.perf_counter() - t_base
    return {"ran": baselines_ran, "skipped": len(baseline_specs) - len(baseline_todo), "failed": baselines_failed, "wall_s": baseline_wall}


def _episode_record(
    cfg: BenchConfig, planner: PlannerClient, spec: EpisodeSpec, client_kwargs: dict, label: str, fanout: RayFanout | None
) -> dict:
    """Run one MPC episode: as a Ray task on ``fanout`` (with its own client), in a fresh process
    for the scenes that need one, else on ``planner``."""
    if fanout is not None:
        # An absolute --out: a Ray worker does not run in this process's working directory.
        return fanout.run(
            _isolated_episode, cfg.server, client_kwargs, spec, str(cfg.out.resolve()), cfg.figures, cfg.gif, cfg.video, label,
            cfg.record_data is not None, fresh=_needs_fresh_process(spec.scene),
        )
    if _needs_fresh_process(spec.scene):
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            return pool.submit(
                _isolated_episode, cfg.server, client_kwargs, spec, str(cfg.out), cfg.figures, cfg.gif, cfg.video, label, cfg.record_data is not None,
            ).result()
    return run_episode(
        planner, spec, out_dir=cfg.out, figures=cfg.figures, gif=cfg.gif, video=cfg.video, encoder_label=label,
        record_data=cfg.record_data is not None,
    ).to_dict()


def _run_episodes(
    cfg: BenchConfig, planner: PlannerClient, todo: list[EpisodeSpec], writer: ResultsWriter, encoders: dict[str, str], client_kwargs: dict,
    fanout: RayFanout | None = None,
) -> int:
    """Run the MPC episodes ``todo``, ``cfg.clients`` in flight at once, appending each record as
    it ends; returns how many failed. An error that every other episode would share (the server
    gone, a wrong request) cancels the rest and is raised."""
    lock = threading.Lock()
    progress = {"n": 0}

    def one(spec: EpisodeSpec) -> dict:
        record = _episode_record(cfg, planner, spec, client_kwargs, encoders.get(spec.scene, ""), fanout)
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

    failed = 0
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
    if errors and isinstance(errors[0], (client.ServerUnavailable, ValueError)):
        raise errors[0]
    return failed
