"""What decides an MPC episode: the planner and MPC settings, where the start and goal come
from, and the episode's identity (the key of its row in a benchmark's results file).

Everything that decides the start and the goal derives from (bench seed, scene, episode
index), never from w, so that every novelty weight is measured on the same start/goal pairs.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from wmvae.planning.mpc import RecedingHorizon

CD_UNITS_PER_METRE = 1000.0
"""Tables and plots report the Chamfer distance in millimetres (scenes speak metres)."""


@dataclass(frozen=True)
class PlannerSettings:
    """The planner and MPC settings of an episode (the same for every episode of a benchmark)."""

    horizon: int = 5
    """T: model steps each plan looks ahead."""
    samples: int = 64
    """CEM trajectories per iteration (DINO-WM: 300; a CPU server needs fewer)."""
    topk: int = 8
    """Elites per iteration (DINO-WM: 30)."""
    iterations: int = 5
    """CEM iterations per plan (DINO-WM: 30)."""
    actions_per_plan: int = 1
    """k: actions (model steps) of each plan executed before re-planning (DINO-WM: 5)."""
    budget: int = 5
    """Actions (model steps) executed per episode in all; with frameskip F each is F
    environment actions."""
    planner: str = "cem"
    """The server's planner: 'cem', 'icem', 'mppi', 'gd' or 'lm' (wmvae.planning.PLANNERS)."""
    planner_options: tuple[tuple[str, float], ...] = ()
    """That planner's own settings, as sorted (name, value) pairs so that the settings hash."""
    shrink_horizon: bool = False
    """Plan only as far as the budget left: horizon min(horizon, budget - executed). With a
    fixed horizon (DINO-WM) the last plans aim at a goal they have no actions left to reach."""
    novelty_scale: str = "raw"
    """How the server reads w: 'raw' (eq. 4), 'train_mean' or 'calibrated' (wmvae.planning.NOVELTY_SCALES)."""
    elite_memory: bool = True
    """Send each plan's kept elites (iCEM's, or gd's with ``keep_elites``), shifted past the executed
    actions, back as the next plan's ``warm_elites``: iCEM's elite memory across MPC steps.
    Planners that keep no elites are unaffected."""

    @property
    def keeps_elites(self) -> bool:
        """Whether a plan of these settings answers elites for the next one (the options' ``kept_elites``:
        iCEM's by default, gd's with ``keep_elites``)."""
        from wmvae.planning import parse_options  # torch: only the keys of planner settings need it

        return parse_options(self.planner, dict(self.planner_options), self.samples).kept_elites(self.topk) > 0

    @property
    def key_payload(self) -> dict[str, Any]:
        """The settings that decide the results; CEM without options, and a fixed horizon, key as
        before planners and horizon modes were selectable."""
        out = asdict(self)
        if self.planner == "cem" and not self.planner_options:
            del out["planner"], out["planner_options"]
        else:
            out["planner_options"] = [list(kv) for kv in self.planner_options]
        if not self.shrink_horizon:
            del out["shrink_horizon"]
        if self.novelty_scale == "raw":
            del out["novelty_scale"]
        if not (self.elite_memory and self.keeps_elites):  # as before the memory existed
            del out["elite_memory"]
        return out

    def schedule(self) -> RecedingHorizon:
        """A fresh MPC schedule of one episode with these settings."""
        return RecedingHorizon(self.horizon, execute=self.actions_per_plan, budget=self.budget, shrink=self.shrink_horizon)

    def describe(self) -> str:
        """One line for tables: the planner, its budget and options."""
        options = "".join(f", {k} {v:g}" for k, v in self.planner_options)
        horizon = f"horizon {self.horizon}" + (" (shrinking to the budget left)" if self.shrink_horizon else "")
        scale = "" if self.novelty_scale == "raw" else f", w {self.novelty_scale}"
        memory = ", elites kept across MPC steps" if self.elite_memory and self.keeps_elites else ""
        return (f"{self.planner.upper()}: {horizon}, {self.samples} samples, top-{self.topk}, {self.iterations} iterations"
                f"{options}{scale}{memory}")

    def __post_init__(self) -> None:
        for name in ("horizon", "samples", "topk", "iterations", "actions_per_plan", "budget"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.topk > self.samples:
            raise ValueError(f"topk ({self.topk}) must be <= samples ({self.samples})")
        if self.actions_per_plan > self.horizon:
            raise ValueError(f"actions_per_plan ({self.actions_per_plan}) must be <= horizon ({self.horizon})")


GOAL_MODES = ("teleport", "episode")


@dataclass(frozen=True)
class GoalSource:
    """Where the start and goal of an episode come from (see the module docstring)."""

    mode: str = "teleport"
    data: str = ""
    """Episode goals: the held-out data set's path (as given; recorded, not keyed)."""
    data_sha256: str = ""
    """Episode goals: the data set's content sha256 (keys the results instead of the path)."""
    steps: int = 0
    """Episode goals: K, the goal is frame K of the episode (K recorded actions after the start)."""

    def __post_init__(self) -> None:
        if self.mode not in GOAL_MODES:
            raise ValueError(f"goal mode must be one of {', '.join(GOAL_MODES)}, got {self.mode!r}")
        if self.mode == "episode":
            if not self.data:
                raise ValueError("episode goals need a data set (--goal-data HELDOUT.h5)")
            if int(self.steps) < 1:
                raise ValueError(f"--goal-steps must be >= 1, got {self.steps}")

    @property
    def is_episode(self) -> bool:
        return self.mode == "episode"

    def is_training_data(self, training_data_sha256: str) -> bool:
        """Episode goals from the very data set the model was trained on (by content hash), so
        that its starts and goals are not held out."""
        return self.is_episode and bool(self.data_sha256) and self.data_sha256 == training_data_sha256

    def key_payload(self) -> dict[str, Any]:
        """What of the source decides the results: the data's content (or, lacking a hash, its path) and K."""
        if not self.is_episode:
            return {"mode": self.mode}
        return {"mode": self.mode, "data": self.data_sha256 or self.data, "steps": int(self.steps)}

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "data": self.data, "data_sha256": self.data_sha256, "steps": int(self.steps)}


def start_goal_seeds(seed: int, episode: int, scene: str) -> tuple[int, int, int]:
    """(reset seed, goal seed, first CEM seed) of episode ``episode`` of a benchmark seeded ``seed``."""
    salt = zlib.crc32(scene.encode())
    state = np.random.SeedSequence([int(seed), int(episode), salt]).generate_state(3)
    return int(state[0]), int(state[1]), int(state[2] % (2**31))


@dataclass(frozen=True)
class EpisodeSpec:
    """Which episode to run: the key of a benchmark result."""

    scene: str
    novelty_weight: float
    episode: int
    """Index of the start/goal pair within the benchmark."""
    seed: int
    """The benchmark's seed; with ``scene`` and ``episode`` it fixes start, goal and CEM seeds."""
    settings: PlannerSettings = field(default_factory=PlannerSettings)
    model: str = ""
    """Server model name ('' = the scene's name)."""
    scene_kwargs: tuple[tuple[str, Any], ...] = ()
    """Scene config overrides (e.g. image_size), as sorted pairs so that the spec hashes."""
    goal: GoalSource = field(default_factory=GoalSource)
    """Where start and goal come from; episode goals use the data set's scene config."""

    @property
    def seeds(self) -> tuple[int, int, int]:
        """(reset seed, goal seed, first CEM seed): independent of w by construction.

        Episode goals use only the CEM seed: start and goal come from the data set."""
        return start_goal_seeds(self.seed, self.episode, self.scene)

    @property
    def key(self) -> str:
        """A stable identifier of (scene, w, episode, seed, settings, scene config, model, goal source)."""
        payload = {
            "scene": self.scene,
            "w": round(float(self.novelty_weight), 9),
            "episode": int(self.episode),
            "seed": int(self.seed),
            "settings": self.settings.key_payload,
            "scene_kwargs": [list(kv) for kv in self.scene_kwargs],
            "model": self.model or self.scene,
        }
        if self.goal.is_episode:
            # Teleport keys leave the goal out, so results files written before goal modes
            # existed still resume.
            payload["goal"] = self.goal.key_payload()
        digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
        return f"{self.scene}-w{self.novelty_weight:g}-e{self.episode}-s{self.seed}-{digest}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "scene": self.scene,
            "novelty_weight": float(self.novelty_weight),
            "episode": int(self.episode),
            "seed": int(self.seed),
            "settings": asdict(self.settings),
            "model": self.model,
            "scene_kwargs": dict(self.scene_kwargs),
            "goal": self.goal.to_dict(),
        }
