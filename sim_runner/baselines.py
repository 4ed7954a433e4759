"""Baselines on the benchmark's start/goal pairs, run in the simulator without a planner:
no action (the start CD), the random data-collection policy for the MPC's action budget, and
(episode goals) a replay of the held-out episode's recorded actions, the oracle.

Each baseline episode starts and aims exactly as the MPC episode of the same (scene, episode,
seed) does (:func:`sim_runner.episode.start_and_goal`), so the tables pair them row by row.
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_runner.episode import cd_ratio, make_scene, outcome_fields, start_and_goal
from sim_runner.episode_spec import EpisodeSpec, GoalSource

NO_ACTION = "no action"
RANDOM_POLICY = "random policy"
RECORDED_ACTIONS = "recorded actions"
BASELINE_METHODS = (NO_ACTION, RANDOM_POLICY, RECORDED_ACTIONS)
"""The planner-free reference rows; ``recorded actions`` needs episode goals (it is their oracle)."""
_POLICY_SALT = 0x5EED_BA5E  # keeps the random baseline's stream apart from the start/goal/CEM seeds


@dataclass(frozen=True)
class BaselineSpec:
    """A planner-free episode on the start/goal pair of (scene, episode, seed, goal source)."""

    method: str
    scene: str
    episode: int
    seed: int
    env_actions: int
    """Environment actions executed: the MPC budget for the random policy, K for the
    recorded actions, 0 for no action."""
    scene_kwargs: tuple[tuple[str, Any], ...] = ()
    goal: GoalSource = field(default_factory=GoalSource)

    def __post_init__(self) -> None:
        if self.method not in BASELINE_METHODS:
            raise ValueError(f"baseline method must be one of {', '.join(BASELINE_METHODS)}, got {self.method!r}")
        if self.method == RECORDED_ACTIONS and not self.goal.is_episode:
            raise ValueError("the recorded-actions baseline needs episode goals (--goals episode)")
        if int(self.env_actions) < 0:
            raise ValueError(f"env_actions must be >= 0, got {self.env_actions}")

    @classmethod
    def for_episode(cls, spec: EpisodeSpec, method: str, mpc_env_actions: int) -> "BaselineSpec":
        """The baseline ``method`` on ``spec``'s start/goal pair (its w, settings and model play no part)."""
        n = {NO_ACTION: 0, RANDOM_POLICY: int(mpc_env_actions), RECORDED_ACTIONS: int(spec.goal.steps)}.get(method, 0)
        return cls(method, spec.scene, spec.episode, spec.seed, n, spec.scene_kwargs, spec.goal)

    @property
    def policy_seed(self) -> int:
        """The random policy's seed: from (seed, scene, episode) alone, the same for every w."""
        salt = zlib.crc32(self.scene.encode())
        return int(np.random.SeedSequence([int(self.seed), int(self.episode), salt, _POLICY_SALT]).generate_state(1)[0])

    @property
    def key(self) -> str:
        payload = {
            "kind": "baseline",
            "method": self.method,
            "scene": self.scene,
            "episode": int(self.episode),
            "seed": int(self.seed),
            "env_actions": int(self.env_actions),
            "scene_kwargs": [list(kv) for kv in self.scene_kwargs],
            "goal": self.goal.key_payload(),
        }
        digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
        return f"{self.scene}-{self.method.replace(' ', '-')}-e{self.episode}-s{self.seed}-{digest}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "scene": self.scene,
            "episode": int(self.episode),
            "seed": int(self.seed),
            "env_actions": int(self.env_actions),
            "scene_kwargs": dict(self.scene_kwargs),
            "goal": self.goal.to_dict(),
        }


@dataclass
class BaselineResult:
    """One planner-free episode; :meth:`to_dict` is its JSON record."""

    spec: BaselineSpec
    reset_seed: int
    goal_seed: int | None
    initial_cd: float
    final_cd: float
    cd_per_step: list[float]
    actions: list[list[float]]
    clipped_actions: int = 0
    start_deviation: float | None = None
    wall_s: float = 0.0
    finished_at: float = 0.0

    @property
    def cd_ratio(self) -> float:
        return cd_ratio(self.final_cd, self.initial_cd)

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": self.spec.key,
            "kind": "baseline",
            **self.spec.to_dict(),
            **outcome_fields(self),
            "actions": self.actions,
            "clipped_actions": self.clipped_actions,
            "timings": {"wall_s": self.wall_s},
            "finished_at": self.finished_at,
        }


def run_baseline(spec: BaselineSpec, *, scene: Any = None) -> BaselineResult:
    """Run the planner-free episode ``spec`` in the simulator (no server involved).

    ``scene`` may be an already built scene of ``spec.scene`` (it is reset, not closed).
    """
    from sim_runner.metrics import chamfer_distance
    from sim_runner.policy import RandomPolicy

    t_start = time.perf_counter()
    own_scene = scene is None
    scene = make_scene(spec) if own_scene else scene
    try:
        start = start_and_goal(spec, scene)
        goal_particles = np.asarray(start.goal.particles)
        initial_cd = chamfer_distance(start.particles, goal_particles)
        if spec.method == RECORDED_ACTIONS:
            from wmvae.data import open_dataset

            with open_dataset(spec.goal.data) as ds:
                planned: Any = np.array(ds.actions[spec.episode, : spec.env_actions])
        elif spec.method == RANDOM_POLICY:
            policy = RandomPolicy(scene, np.random.default_rng(spec.policy_seed))
            planned = (policy() for _ in range(spec.env_actions))  # drawn lazily: each action sees the state it acts on
        else:
            planned = []
        cds: list[float] = []
        executed: list[list[float]] = []
        clipped = 0
        for action in planned:
            _, _, _, _, info = scene.step(action)
            clipped += int(bool(info.get("clipped", False)))
            executed.append(np.asarray(info.get("action", action), dtype=np.float64).tolist())
            cds.append(float(chamfer_distance(info["particles"], goal_particles)))
        return BaselineResult(
            spec=spec,
            reset_seed=start.reset_seed,
            goal_seed=start.goal_seed,
            initial_cd=float(initial_cd),
            final_cd=cds[-1] if cds else float(initial_cd),
            cd_per_step=cds,
            actions=executed,
            clipped_actions=clipped,
            start_deviation=start.start_deviation,
            wall_s=time.perf_counter() - t_start,
            finished_at=time.time(),
        )
    finally:
        if own_scene:
            scene.close()
