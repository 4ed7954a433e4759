"""The configuration of a ``wmvae bench`` run: its cells, its episodes and baselines, and where
their starts and goals come from (see :mod:`sim_runner.bench`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from client.results import ModelInfo
from sim_runner.baselines import NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS, BaselineSpec
from sim_runner.episode_spec import GOAL_MODES, EpisodeSpec, GoalSource, PlannerSettings

# The command's logger: its lines read the same whichever module of it writes them.
log = logging.getLogger("sim_runner.bench")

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
    record_data: Path | None = None
    """Also write the MPC episodes as a training data set here (:mod:`sim_runner.bench_record`)."""
    ray: str | None = None
    """Run the episodes as Ray tasks on this cluster (an address, or ``wmvae.cluster.LOCAL``);
    ``clients`` 0 then means one episode in flight per CPU of the cluster."""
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


def env_actions_per_episode(settings: PlannerSettings, models: dict[str, ModelInfo]) -> dict[str, int]:
    """Each scene's MPC budget in environment actions: budget model steps x the model's frameskip."""
    out = {}
    for scene, info in models.items():
        frameskip = info.extra.get("frameskip")
        if not frameskip and info.extra.get("step_action_dim") and info.action_dim:
            frameskip = int(info.extra["step_action_dim"]) // int(info.action_dim)
        out[scene] = settings.budget * max(1, int(frameskip or 1))
    return out

