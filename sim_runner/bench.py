"""``wmvae bench``: MPC episodes for every (scene, w) against a server, the paper's tables.

Every (scene, w) cell runs over the same seeded start/goal pairs (episode ``e`` of a scene
has the same start and goal for every w), with ``--clients`` episodes in flight at once;
their plans share the server's batches. Finished episodes are appended to
``OUT/results.jsonl`` as they end, and an episode whose key (scene, w, index, seed,
settings) is already there is not rerun, so an interrupted benchmark resumes.

Outputs in OUT/: ``results.jsonl``, ``table.md`` (Tables I and III: mean Chamfer
distance, std and 95% t-interval per scene and w, the best per scene in bold),
``cd_vs_w.png`` (Fig. 5), ``summary.json`` (the numbers, the served models' encoder
weights and the timing split), and per episode ``episodes/SCENE/wW/epNNN.{json,png}``
(Fig. 6 strips).
"""

from __future__ import annotations

import argparse
import concurrent.futures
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
from sim_runner.episode import CD_UNITS_PER_METRE, EpisodeResult, EpisodeSpec, PlannerSettings, run_episode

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
    timeout_s: float = 600.0
    retries: int = 5
    wait_s: float = 0.0
    """Wait this long for a starting server to become ready (0: it must answer now)."""

    def specs(self) -> list[EpisodeSpec]:
        """Every episode, ordered episode-major so that a partial run covers every cell."""
        return [
            EpisodeSpec(scene, float(w), e, self.seed, self.settings, scene_kwargs=self.scene_kwargs)
            for e in range(self.episodes)
            for scene in self.scenes
            for w in self.weights
        ]


@dataclass
class CellStats:
    """Chamfer distance statistics of one (scene, w) cell, metres."""

    scene: str
    w: float
    n: int
    mean: float
    std: float
    ci_low: float
    ci_high: float
    initial_mean: float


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


# ---------------------------------------------------------------------- statistics
def cell_stats(scene: str, w: float, final: list[float], initial: list[float]) -> CellStats:
    """Mean, sample std and the 95% confidence interval of the mean (Student t, n - 1 dof)."""
    from scipy import stats

    x = np.asarray(final, dtype=np.float64)
    n = len(x)
    mean = float(x.mean()) if n else math.nan
    std = float(x.std(ddof=1)) if n > 1 else math.nan
    if n > 1:
        half = float(stats.t.ppf(0.975, n - 1)) * std / math.sqrt(n)
        lo, hi = mean - half, mean + half
    else:
        lo = hi = math.nan
    return CellStats(scene, float(w), n, mean, std, lo, hi, float(np.mean(initial)) if initial else math.nan)


def _mm(v: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(v) else f"{v * CD_UNITS_PER_METRE:.{digits}f}"


def encoder_note(encoders: dict[str, str]) -> str:
    """The line every table and plot carries: which encoder weights the numbers come from."""
    groups: dict[str, list[str]] = {}
    for scene, label in encoders.items():
        groups.setdefault(label, []).append(scene)
    parts = "; ".join(f"{', '.join(scenes)}: {label}" for label, scenes in groups.items()) or "unknown"
    if any("RANDOM-INIT" in label for label in encoders.values()):
        return f"RANDOM-INIT encoder, not a pretrained DINOv2 ({parts})"
    return f"encoder {parts}"


def markdown_table(cells: list[CellStats], scenes: Iterable[str], weights: Iterable[float], encoders: dict[str, str], settings: PlannerSettings) -> str:
    """Tables III and I of the paper from the benchmark's cells (Chamfer distance in mm)."""
    scenes = list(scenes)
    weights = list(weights)
    by = {(c.scene, c.w): c for c in cells}
    best: dict[str, float] = {}
    for scene in scenes:
        finite = [(by[(scene, w)].mean, w) for w in weights if (scene, w) in by and math.isfinite(by[(scene, w)].mean)]
        if finite:
            best[scene] = min(finite)[1]
    head = "| " + " | ".join(["Weight w"] + [f"**{s.capitalize()}** CD (mm)" for s in scenes]) + " |"
    rule = "|" + "---|" * (len(scenes) + 1)
    lines = [
        "# Chamfer distance to the goal after MPC (lower is better)",
        "",
        f"**{encoder_note(encoders)}**",
        "",
        f"CEM: horizon {settings.horizon}, {settings.samples} samples, top-{settings.topk}, {settings.iterations} iterations; "
        f"MPC: {settings.actions_per_plan} action(s) per plan, {settings.budget} actions per episode. "
        "Cells: mean ± std (95% CI of the mean, Student t; n episodes); best mean per scene in bold.",
        "",
        "## CD across novelty weights (cf. the paper's Table III)",
        "",
        head,
        rule,
    ]
    initial = []
    for scene in scenes:
        c = next((by[(scene, w)] for w in weights if (scene, w) in by), None)
        initial.append(_mm(c.initial_mean) if c else "n/a")
    lines.append("| start (no action) | " + " | ".join(initial) + " |")
    for w in weights:
        row = [f"{w:g}"]
        for scene in scenes:
            c = by.get((scene, w))
            if c is None or c.n == 0:
                row.append("n/a")
                continue
            mean = _mm(c.mean)
            if best.get(scene) == w:
                mean = f"**{mean}**"
            ci = f"{_mm(c.ci_low)}–{_mm(c.ci_high)}" if c.n > 1 else "n/a"
            row.append(f"{mean} ± {_mm(c.std)} ({ci}; n={c.n})")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "## DINO-WM (w = 0) against WM-VAE (best w > 0) (cf. the paper's Table I)", ""]
    lines += ["| " + " | ".join(["Method"] + [f"**{s.capitalize()}** CD (mm)" for s in scenes]) + " |", rule]
    base = ["DINO-WM (w = 0)"]
    ours = ["WM-VAE (best w > 0)"]
    for scene in scenes:
        c0 = by.get((scene, 0.0))
        positive = [by[(scene, w)] for w in weights if w > 0 and (scene, w) in by and by[(scene, w)].n and math.isfinite(by[(scene, w)].mean)]
        cb = min(positive, key=lambda c: c.mean) if positive else None
        m0 = c0.mean if c0 and c0.n else math.nan
        mb = cb.mean if cb else math.nan
        s0, sb = _mm(m0), _mm(mb)
        if math.isfinite(m0) and math.isfinite(mb):
            if m0 <= mb:
                s0 = f"**{s0}**"
            else:
                sb = f"**{sb}**"
        base.append(s0)
        ours.append(f"{sb} (w = {cb.w:g})" if cb else sb)
    lines += ["| " + " | ".join(base) + " |", "| " + " | ".join(ours) + " |", ""]
    return "\n".join(lines)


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
def _isolated_episode(url: str, client_kwargs: dict, spec: EpisodeSpec, out: str, figures: bool, gif: bool, label: str) -> dict:
    """Run one episode in this (fresh) process: for scenes that replay exactly only there."""
    with client.connect(url, **client_kwargs) as planner:
        return run_episode(planner, spec, out_dir=Path(out), figures=figures, gif=gif, encoder_label=label).to_dict()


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


def run_bench(cfg: BenchConfig, *, planner: PlannerClient | None = None) -> BenchReport:
    """Run (or resume) the benchmark of ``cfg`` and write its table, plot and summary."""
    t_start = time.perf_counter()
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
        specs = cfg.specs()
        todo = [s for s in specs if s.key not in done]
        skipped = len(specs) - len(todo)
        if skipped:
            log.info("resuming: %d of %d episodes already in %s", skipped, len(specs), results_path)
        writer = ResultsWriter(results_path)
        failed = 0
        lock = threading.Lock()
        progress = {"n": 0}

        def one(spec: EpisodeSpec) -> dict:
            label = encoders.get(spec.scene, "")
            if _needs_fresh_process(spec.scene):
                ctx = multiprocessing.get_context("spawn")
                with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    record = pool.submit(_isolated_episode, cfg.server, client_kwargs, spec, str(cfg.out), cfg.figures, cfg.gif, label).result()
            else:
                record = run_episode(planner, spec, out_dir=cfg.out, figures=cfg.figures, gif=cfg.gif, encoder_label=label).to_dict()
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

        report = write_report(cfg, encoders, {k: v for k, v in models.items()}, run_wall_s=run_wall, ran=len(todo) - failed, failed=failed, skipped=skipped)
        report.wall_s = time.perf_counter() - t_start
        return report
    finally:
        if own:
            planner.close()


def write_report(
    cfg: BenchConfig, encoders: dict[str, str], models: dict[str, ModelInfo], *, run_wall_s: float, ran: int, failed: int, skipped: int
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
            cells.append(cell_stats(scene, w, [r["final_cd"] for r in rows], [r["initial_cd"] for r in rows]))
    table = markdown_table(cells, cfg.scenes, cfg.weights, encoders, cfg.settings)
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
        "cells": [asdict(c) for c in cells],
        "timing": timing,
        "ran": ran,
        "failed": failed,
        "skipped": skipped,
    }
    (cfg.out / SUMMARY_FILE).write_text(json.dumps(strict_json(summary), indent=1, allow_nan=False))
    files = {"results": str(cfg.out / RESULTS_FILE), "table": str(cfg.out / TABLE_FILE), "summary": str(cfg.out / SUMMARY_FILE)}
    if plot.exists():
        files["plot"] = str(plot)
    files.update(scene_plots)
    return BenchReport(cfg.out, cells, ran, skipped, failed, run_wall_s, files, encoders)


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


def timing_summary(records: list[dict], *, run_wall_s: float, clients: int, ran: int) -> dict[str, Any]:
    """Mean per-episode and per-plan times of the given records, and the run's throughput."""
    if not records:
        return {"episodes": 0, "run_wall_s": run_wall_s, "clients": clients}
    t = [r["timings"] for r in records]
    plans = [p for r in records for p in r["plans"]]

    def mean(key: str, rows: list[dict]) -> float:
        return float(np.mean([row[key] for row in rows])) if rows else math.nan

    return {
        "episodes": len(records),
        "clients": clients,
        "run_wall_s": run_wall_s,
        "episodes_run": ran,
        "episodes_per_min": 60.0 * ran / run_wall_s if run_wall_s > 0 and ran else math.nan,
        "episode_wall_s": mean("wall_s", t),
        "episode_simulation_s": mean("simulation_s", t),
        "episode_planning_s": mean("planning_s", t),
        "episode_transport_s": mean("transport_s", t),
        "episode_retry_wait_s": mean("retry_wait_s", t),
        "episode_figure_s": mean("figure_s", t),
        "plans": len(plans),
        "plan_round_trip_s": mean("round_trip_s", plans),
        "plan_server_s": mean("server_s", plans),
        "plan_transport_s": mean("transport_s", plans),
        "plan_queue_s": float(np.mean([p["server_timings"].get("queue_s", 0.0) for p in plans])) if plans else math.nan,
    }


def timing_markdown(t: dict[str, Any]) -> str:
    if not t.get("episodes"):
        return "## Timing\n\nno episodes."
    def f(v: float) -> str:
        return "n/a" if not isinstance(v, (int, float)) or not math.isfinite(v) else f"{v:.2f}"

    return "\n".join(
        [
            "## Timing (seconds, mean per episode)",
            "",
            "| episode wall | simulation | planning (server) | transport | retry waits | figures (apart) | plan round trip | of it queued |",
            "|---|---|---|---|---|---|---|---|",
            f"| {f(t['episode_wall_s'])} | {f(t['episode_simulation_s'])} | {f(t['episode_planning_s'])} | {f(t['episode_transport_s'])} | "
            f"{f(t['episode_retry_wait_s'])} | {f(t['episode_figure_s'])} | {f(t['plan_round_trip_s'])} | {f(t['plan_queue_s'])} |",
            "",
            f"Means over the {t['episodes']} episodes in the table. The last invocation ran {t.get('episodes_run', 0)} new "
            f"episode(s) with {t['clients']} client(s) in {f(t['run_wall_s'])} s"
            + (f" ({f(t['episodes_per_min'])} episodes/min)." if t.get("episodes_run") else "."),
        ]
    )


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
    parser.add_argument("--horizon", type=int, default=d.horizon, help=f"CEM horizon in model steps (default {d.horizon})")
    parser.add_argument("--samples", type=int, default=d.samples, help=f"CEM samples per iteration (default {d.samples})")
    parser.add_argument("--topk", type=int, default=d.topk, help=f"CEM elites (default {d.topk})")
    parser.add_argument("--iterations", type=int, default=d.iterations, help=f"CEM iterations per plan (default {d.iterations})")
    parser.add_argument("--actions-per-plan", type=int, default=d.actions_per_plan, help=f"actions executed per plan before re-planning (default {d.actions_per_plan})")
    parser.add_argument("--budget", type=int, default=d.budget, help=f"actions per episode (default {d.budget})")
    parser.add_argument("--image-size", type=int, default=None, help="render the scenes at this size (default: the scene's; match the training data)")
    parser.add_argument(
        "--scene-param", type=_param, action="append", default=[], metavar="KEY=VALUE",
        help="override a field of the scenes' config (JSON value), e.g. settle_steps=100; repeatable",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the per-episode strips (saves one rollout call per plan)")
    parser.add_argument("--gif", action="store_true", help="also write an animated GIF per episode")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds one request may take (default 600)")
    parser.add_argument("--retries", type=int, default=5, help="attempts per request on 429 / 503 / connection failures (default 5)")
    parser.add_argument("--wait", type=float, default=0.0, help="seconds to wait for a starting server to become ready (default 0: fail at once)")


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.clients < 1:
        raise ValueError(f"--clients must be >= 1, got {args.clients}")
    settings = PlannerSettings(
        horizon=args.horizon, samples=args.samples, topk=args.topk, iterations=args.iterations,
        actions_per_plan=args.actions_per_plan, budget=args.budget,
    )
    params = dict(args.scene_param)
    if args.image_size:
        params["image_size"] = int(args.image_size)
    scene_kwargs = tuple(sorted(params.items()))
    return BenchConfig(
        server=args.server, out=args.out, scenes=tuple(args.scenes), weights=tuple(args.weights), episodes=args.episodes,
        seed=args.seed, clients=args.clients, settings=settings, scene_kwargs=scene_kwargs, figures=not args.no_figures,
        gif=args.gif, timeout_s=args.timeout, retries=args.retries, wait_s=args.wait,
    )


def print_report(report: BenchReport, stream: Any = None) -> None:
    stream = stream or sys.stdout
    print((report.out / TABLE_FILE).read_text(), file=stream)
    print(f"{report.ran} episodes run, {report.skipped} reused, {report.failed} failed.", file=stream)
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
    return 1 if report.failed else 0
