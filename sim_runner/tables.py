"""The benchmark's statistics and tables: Tables I and III of the paper (mean Chamfer distance,
std and 95 % t-interval per scene and w, final / start ratios, the baselines) and the timing
split, as ``wmvae bench`` writes them into ``table.md`` and ``summary.json``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from sim_runner.baselines import NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS
from sim_runner.episode import cd_ratio
from sim_runner.episode_spec import CD_UNITS_PER_METRE, GoalSource, PlannerSettings


@dataclass(kw_only=True)
class CDStats:
    """Chamfer distance statistics of a set of episodes, metres; ``ratio_*``: final / start CD."""

    n: int
    mean: float
    std: float
    ci_low: float
    ci_high: float
    initial_mean: float
    ratio_n: int = 0
    ratio_mean: float = math.nan
    ratio_std: float = math.nan
    ratio_ci_low: float = math.nan
    ratio_ci_high: float = math.nan


@dataclass
class CellStats(CDStats):
    """The statistics of one (scene, w) cell."""

    scene: str
    w: float


@dataclass
class BaselineStats(CDStats):
    """The statistics of one baseline on one scene (a method instead of w)."""

    method: str
    scene: str


# ---------------------------------------------------------------------- statistics
def mean_ci(values: Iterable[float]) -> tuple[int, float, float, float, float]:
    """(n, mean, sample std, 95% CI low, high) of the finite ``values`` (Student t, n - 1 dof)."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    n = len(x)
    mean = float(x.mean()) if n else math.nan
    std = float(x.std(ddof=1)) if n > 1 else math.nan
    if n > 1:
        half = float(stats.t.ppf(0.975, n - 1)) * std / math.sqrt(n)
        lo, hi = mean - half, mean + half
    else:
        lo = hi = math.nan
    return n, mean, std, lo, hi


def _stats_fields(final: list[float], initial: list[float], ratios: list[float] | None) -> dict[str, Any]:
    if ratios is None:
        ratios = [cd_ratio(f, i) for f, i in zip(final, initial)]
    n, mean, std, lo, hi = mean_ci(final)
    rn, rmean, rstd, rlo, rhi = mean_ci(ratios)
    return dict(
        n=n, mean=mean, std=std, ci_low=lo, ci_high=hi, initial_mean=float(np.mean(initial)) if initial else math.nan,
        ratio_n=rn, ratio_mean=rmean, ratio_std=rstd, ratio_ci_low=rlo, ratio_ci_high=rhi,
    )


def cell_stats(scene: str, w: float, final: list[float], initial: list[float], ratios: list[float] | None = None) -> CellStats:
    """Mean, sample std and the 95% confidence interval of the mean (Student t, n - 1 dof), of the
    final CDs and of the final / start ratios (computed from ``final`` and ``initial`` when not given)."""
    return CellStats(scene, float(w), **_stats_fields(final, initial, ratios))


def baseline_stats(method: str, scene: str, final: list[float], initial: list[float], ratios: list[float] | None = None) -> BaselineStats:
    return BaselineStats(method, scene, **_stats_fields(final, initial, ratios))


def record_ratio(record: dict) -> float:
    """A record's final / start CD (recomputed for records written before the field existed)."""
    value = record.get("cd_ratio")
    if value is None:
        return cd_ratio(record["final_cd"], record["initial_cd"])
    return float(value)


def _mm(v: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(v) else f"{v * CD_UNITS_PER_METRE:.{digits}f}"


def encoder_note(encoders: dict[str, str]) -> str:
    """The line every table and plot carries: which encoder weights the numbers come from."""
    groups: dict[str, list[str]] = {}
    for scene, label in encoders.items():
        groups.setdefault(label, []).append(scene)
    parts = "; ".join(f"{', '.join(scenes)}: {label}" for label, scenes in groups.items()) or "unknown"
    if any("RANDOM-INIT" in label for label in encoders.values()):
        return f"RANDOM-INIT encoder, not pretrained weights ({parts})"
    return f"encoder {parts}"


BASELINE_LABELS = {
    NO_ACTION: "start (no action)",
    RANDOM_POLICY: "random policy (baseline)",
    RECORDED_ACTIONS: "recorded actions (oracle)",
}


def _cd_cell(c: CellStats | BaselineStats, bold: bool = False) -> str:
    """'mean ± std (CI; n=N)' in mm."""
    if c.n == 0:
        return "n/a"
    mean = _mm(c.mean)
    if bold:
        mean = f"**{mean}**"
    ci = f"{_mm(c.ci_low)}–{_mm(c.ci_high)}" if c.n > 1 else "n/a"
    return f"{mean} ± {_mm(c.std)} ({ci}; n={c.n})"


def _ratio_cell(c: CellStats | BaselineStats | None) -> str:
    """'mean (CI)' of final / start CD."""
    if c is None or c.ratio_n == 0 or not math.isfinite(c.ratio_mean):
        return "n/a"
    ci = f"{c.ratio_ci_low:.2f}–{c.ratio_ci_high:.2f}" if c.ratio_n > 1 and math.isfinite(c.ratio_ci_low) else "n/a"
    return f"{c.ratio_mean:.2f} ({ci})"


def _short_cell(c: CellStats | BaselineStats | None, bold: bool = False, note: str = "") -> str:
    """'mean (CI)' in mm, for the method table."""
    if c is None or c.n == 0 or not math.isfinite(c.mean):
        return "n/a"
    mean = f"**{_mm(c.mean)}**" if bold else _mm(c.mean)
    ci = f"{_mm(c.ci_low)}–{_mm(c.ci_high)}" if c.n > 1 else "n/a"
    return f"{mean} ({ci}{'; ' + note if note else ''})"


def goals_note(goals: dict[str, GoalSource], training: Iterable[str] = ()) -> str:
    """One line on where the table's starts and goals come from; ``training`` names the scenes
    whose goal data set is the one their model was trained on."""
    episode = {scene: g for scene, g in goals.items() if g.is_episode}
    if not episode:
        return "Goals: teleported (the scene's sample_goal, DINO-WM's protocol; not necessarily reachable)."
    steps = sorted({g.steps for g in episode.values()})
    files = "; ".join(f"{scene}: {Path(g.data).name} (sha256 {g.data_sha256[:12]})" for scene, g in episode.items())
    trained_on = sorted(set(training) & set(episode))
    origin = (
        f"episodes of the models' TRAINING data for {', '.join(trained_on)} (not held out)" if trained_on else "held-out episodes"
    )
    return f"Goals: reachable, frame K = {', '.join(map(str, steps))} of {origin}, each started from its recorded frame 0 ({files})."



def novelty_note(sources: dict[str, str]) -> str:
    """Which score eq. 4's L_r was, per scene ('vae' or 'dropout'): the served model says."""
    names = {"vae": "the VAE's reconstruction error (eq. 3)", "dropout": "the predictor's dropout disagreement"}
    groups: dict[str, list[str]] = {}
    for scene, source in sources.items():
        groups.setdefault(names.get(source, source), []).append(scene)
    return "Novelty L_r: " + "; ".join(f"{', '.join(scenes)}: {what}" for what, scenes in groups.items()) + "."


def markdown_table(
    cells: list[CellStats],
    scenes: Iterable[str],
    weights: Iterable[float],
    encoders: dict[str, str],
    settings: PlannerSettings,
    *,
    baselines: Iterable[BaselineStats] = (),
    goals: str = "",
    novelty: str = "",
) -> str:
    """Tables III and I of the paper from the benchmark's cells (Chamfer distance in mm), with
    the baselines' rows and every row's final / start ratio."""
    scenes = list(scenes)
    weights = list(weights)
    by = {(c.scene, c.w): c for c in cells}
    base = {(b.scene, b.method): b for b in baselines if b.n}
    cols = [col for s in scenes for col in (f"**{s.capitalize()}** CD (mm)", f"{s.capitalize()} final/start")]
    lines = _table_preamble(encoders, settings, goals, {method for _, method in base})
    if novelty:
        lines[4:4] = [novelty, ""]  # beside the encoder: what the numbers were planned with
    lines += ["", "## CD across novelty weights (cf. the paper's Table III)", ""]
    lines += _weights_table(by, base, scenes, weights, cols)
    lines += ["", "## DINO-WM (w = 0) against WM-VAE (best w > 0) (cf. the paper's Table I)", ""]
    lines += _methods_table(by, base, scenes, weights, cols)
    lines.append("")
    return "\n".join(lines)


def _table_preamble(encoders: dict[str, str], settings: PlannerSettings, goals: str, present: set[str]) -> list[str]:
    """The title, the encoder, the planner settings, the goals and what the ``present`` baselines are."""
    lines = [
        "# Chamfer distance to the goal after MPC (lower is better)",
        "",
        f"**{encoder_note(encoders)}**",
        "",
        f"{settings.describe()}; "
        f"MPC: {settings.actions_per_plan} action(s) per plan, {settings.budget} actions per episode. "
        "CD cells: mean ± std (95% CI of the mean, Student t; n episodes); best mean per scene in bold. "
        "final/start: mean of each episode's final CD / start CD (95% CI).",
    ]
    if goals:
        lines += ["", goals]
    if present:
        what = {
            NO_ACTION: "no action (the start CD)",
            RANDOM_POLICY: "the random data-collection policy for as many environment actions as the MPC budget",
            RECORDED_ACTIONS: (
                "the held-out episode's recorded actions up to the goal frame (oracle: replayed exactly, the CD "
                "it leaves is the simulator's own replay error)"
            ),
        }
        parts = "; ".join(what[m] for m in (NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS) if m in present)
        lines += ["", f"Baselines, on the same start/goal pairs without the planner: {parts}."]
    return lines


def _table_head(first: str, cols: list[str]) -> list[str]:
    return ["| " + " | ".join([first] + cols) + " |", "|" + "---|" * (len(cols) + 1)]


def _baseline_rows(
    methods: Iterable[str], scenes: list[str], base: dict[tuple[str, str], BaselineStats], cd: Callable[[BaselineStats | None], str]
) -> list[str]:
    """One row per baseline of ``methods`` that some scene has: its CD cell (``cd``) and ratio per scene."""
    lines = []
    for method in methods:
        if any((scene, method) in base for scene in scenes):
            row = [BASELINE_LABELS[method]]
            for scene in scenes:
                b = base.get((scene, method))
                row += [cd(b), _ratio_cell(b)]
            lines.append("| " + " | ".join(row) + " |")
    return lines


def _weights_table(
    by: dict[tuple[str, float], CellStats], base: dict[tuple[str, str], BaselineStats], scenes: list[str], weights: list[float], cols: list[str]
) -> list[str]:
    """Table III: the start, one row per w (the best mean per scene in bold), the baselines."""
    best: dict[str, float] = {}
    for scene in scenes:
        finite = [(by[(scene, w)].mean, w) for w in weights if (scene, w) in by and math.isfinite(by[(scene, w)].mean)]
        if finite:
            best[scene] = min(finite)[1]
    lines = _table_head("Weight w", cols)
    start = []
    for scene in scenes:
        b = base.get((scene, NO_ACTION))
        if b is not None:
            start += [_cd_cell(b), _ratio_cell(b)]
            continue
        # Without the no-action baseline: the MPC episodes' start CD (the ratio is 1 by definition).
        c = next((by[(scene, w)] for w in weights if (scene, w) in by and by[(scene, w)].n), None)
        start += [_mm(c.initial_mean) if c else "n/a", "1.00" if c else "n/a"]
    lines.append("| start (no action) | " + " | ".join(start) + " |")
    for w in weights:
        row = [f"{w:g}"]
        for scene in scenes:
            c = by.get((scene, w))
            if c is None or c.n == 0:
                row += ["n/a", "n/a"]
                continue
            row += [_cd_cell(c, bold=best.get(scene) == w), _ratio_cell(c)]
        lines.append("| " + " | ".join(row) + " |")
    return lines + _baseline_rows((RANDOM_POLICY, RECORDED_ACTIONS), scenes, base, lambda b: _cd_cell(b) if b else "n/a")


def _methods_table(
    by: dict[tuple[str, float], CellStats], base: dict[tuple[str, str], BaselineStats], scenes: list[str], weights: list[float], cols: list[str]
) -> list[str]:
    """Table I: DINO-WM (w = 0) against WM-VAE's best w > 0 (the better in bold), then the baselines."""
    lines = _table_head("Method", cols)
    dino = ["DINO-WM (w = 0)"]
    ours = ["WM-VAE (best w > 0)"]
    for scene in scenes:
        c0 = by.get((scene, 0.0))
        c0 = c0 if c0 and c0.n and math.isfinite(c0.mean) else None
        positive = [by[(scene, w)] for w in weights if w > 0 and (scene, w) in by and by[(scene, w)].n and math.isfinite(by[(scene, w)].mean)]
        cb = min(positive, key=lambda c: c.mean) if positive else None
        bold0 = boldb = False
        if c0 and cb:
            bold0, boldb = c0.mean <= cb.mean, c0.mean > cb.mean
        dino += [_short_cell(c0, bold0), _ratio_cell(c0)]
        ours += [_short_cell(cb, boldb, note=f"w = {cb.w:g}" if cb else ""), _ratio_cell(cb)]
    lines += ["| " + " | ".join(dino) + " |", "| " + " | ".join(ours) + " |"]
    return lines + _baseline_rows((NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS), scenes, base, _short_cell)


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
