"""The outputs of a ``wmvae bench`` run: ``table.md``, the Fig. 5 plots and ``summary.json``
aggregated from its results file, and the plain verdict printed after the table."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from client.results import ModelInfo
from sim_runner.baselines import RANDOM_POLICY
from sim_runner.bench_config import BenchConfig, env_actions_per_episode
from sim_runner.bench_results import RESULTS_FILE, load_results, strict_json
from sim_runner.episode_spec import CD_UNITS_PER_METRE, GoalSource
from sim_runner.tables import (
    BaselineStats,
    CellStats,
    baseline_stats,
    cell_stats,
    encoder_note,
    goals_note,
    markdown_table,
    novelty_note,
    record_ratio,
    timing_markdown,
    timing_summary,
)

TABLE_FILE = "table.md"
PLOT_FILE = "cd_vs_w.png"
SUMMARY_FILE = "summary.json"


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
    records = load_results(cfg.out / RESULTS_FILE)
    wanted = {s.key: s for s in cfg.specs()}
    mine = [records[k] for k in wanted if k in records]
    cells = _cells(cfg, mine)
    baselines = _baselines(cfg, models, records) if cfg.baselines else []
    sources = cfg.goal_sources()
    training = goals_from_training_data(sources, models)
    table = markdown_table(
        cells, cfg.scenes, cfg.weights, encoders, cfg.settings, baselines=baselines, goals=goals_note(sources, training),
        novelty=novelty_note({scene: info.novelty_source for scene, info in models.items()}),
    )
    timing = timing_summary(mine, run_wall_s=run_wall_s, clients=cfg.clients, ran=ran)
    table += "\n" + timing_markdown(timing) + "\n"
    (cfg.out / TABLE_FILE).write_text(table)

    plot = cfg.out / PLOT_FILE
    scene_plots = _write_plots(cfg, cells, encoders, plot)
    summary = {
        **_summary_config(cfg, encoders, models, sources),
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


def _cells(cfg: BenchConfig, mine: list[dict]) -> list[CellStats]:
    """The statistics of every (scene, w) cell from its MPC episodes' records."""
    cells = []
    for scene in cfg.scenes:
        for w in cfg.weights:
            rows = [r for r in mine if r["scene"] == scene and abs(r["novelty_weight"] - w) < 1e-9]
            cells.append(cell_stats(scene, w, [r["final_cd"] for r in rows], [r["initial_cd"] for r in rows], [record_ratio(r) for r in rows]))
    return cells


def _baselines(cfg: BenchConfig, models: dict[str, ModelInfo], records: dict[str, dict]) -> list[BaselineStats]:
    """The statistics of every (scene, baseline) from the records of ``cfg``'s baseline episodes."""
    env_actions = env_actions_per_episode(cfg.settings, models)
    wanted_baselines = cfg.baseline_specs(env_actions)
    baselines = []
    for scene in cfg.scenes:
        for method in cfg.baseline_methods:
            rows = [records[b.key] for b in wanted_baselines if b.scene == scene and b.method == method and b.key in records]
            baselines.append(
                baseline_stats(method, scene, [r["final_cd"] for r in rows], [r["initial_cd"] for r in rows], [record_ratio(r) for r in rows])
            )
    return baselines


def _write_plots(cfg: BenchConfig, cells: list[CellStats], encoders: dict[str, str], plot: Path) -> dict[str, str]:
    """Fig. 5 at ``plot`` for every scene with episodes and, with several scenes, one plot per
    scene; returns the per-scene plots' paths by file label (none when no cell has episodes)."""
    from sim_runner.figures import plot_cd_against_weight

    per_scene = {
        scene: [(c.w, c.mean * CD_UNITS_PER_METRE, c.ci_low * CD_UNITS_PER_METRE, c.ci_high * CD_UNITS_PER_METRE, c.n) for c in cells if c.scene == scene and c.n]
        for scene in cfg.scenes
    }
    title = f"Chamfer distance against novelty weight w. {encoder_note(encoders)}"
    scene_plots = {}
    if any(per_scene.values()):
        plot_cd_against_weight({k: v for k, v in per_scene.items() if v}, plot, title=title)
        if len(cfg.scenes) > 1:
            for scene, rows in per_scene.items():
                if rows:
                    path = cfg.out / f"cd_vs_w_{scene}.png"
                    scene_plots[f"plot_{scene}"] = str(plot_cd_against_weight({scene: rows}, path, title=f"{scene}: {encoder_note({scene: encoders.get(scene, '')})}"))
    return scene_plots


def _summary_config(
    cfg: BenchConfig, encoders: dict[str, str], models: dict[str, ModelInfo], sources: dict[str, GoalSource]
) -> dict[str, Any]:
    """What summary.json records of the run's configuration, its models and its goals."""
    training = goals_from_training_data(sources, models)
    return {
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
            "sources": {scene: {**g.to_dict(), "training_data": scene in training} for scene, g in sources.items()},
        },
    }


def goals_from_training_data(sources: dict[str, GoalSource], models: dict[str, ModelInfo]) -> set[str]:
    """The scenes whose episode goals come from the data set their served model was trained on."""
    return {
        scene for scene, g in sources.items() if scene in models and g.is_training_data(models[scene].training_data_sha256)
    }


def _model_dict(info: ModelInfo) -> dict:
    d = asdict(info)
    for k in ("action_low", "action_high"):
        if d.get(k) is not None:
            d[k] = [float(v) for v in d[k]]
    return d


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
