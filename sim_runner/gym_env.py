"""The scenes as gymnasium environments: ``wmvae/Granular-v0``, ``wmvae/Rope-v0``, ``wmvae/Cloth-v0``.

    import gymnasium
    import sim_runner.gym_env  # registers the three ids
    env = gymnasium.make("wmvae/Granular-v0", image_size=112, max_episode_steps=5)
    obs, info = env.reset(seed=0)                          # a sampled goal
    obs, info = env.reset(seed=0, options={"goal": goal})  # a given one: a Goal, or {"image", "particles"}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

- **Observation**: a Dict of ``image`` (H, W, 3) uint8 and ``particles`` (P, 3) float32 metres.
- **Action**: a Box of the scene's action bounds, ``(x_start, y_start, x_end, y_end)`` metres
  (Cloth: pick at the start, place at the end); an action outside is clipped, and
  ``info["clipped"]`` says so.
- **Reset**: ``reset(seed=s)`` resets the scene with its own seed ``s``, so the episodes of a
  ``wmvae collect`` file (whose ``seeds`` it records) start here exactly as they did.
- **Goal**: ``reset(options={"goal": ...})``, else the scene's ``sample_goal`` (a teleported
  state, DINO-WM's protocol) seeded from the reset's generator.
- **Reward**: minus the Chamfer distance (metres) from the particles to the goal's;
  ``info`` carries ``cd`` (metres), ``goal_image`` and ``goal_particles``.
- ``terminated`` is True once the CD is below ``success_cd`` (default 0: never); the time
  limit is gymnasium's ``max_episode_steps`` (registered: 20).

The simulator is deterministic, so a reset with the same seed gives the same observation;
Cloth's soft body replays bit-exactly only in a fresh process (``sim_runner.scenes.cloth``),
which is why its benchmark episodes each run in one.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from sim_runner.metrics import chamfer_distance
from sim_runner.scenes import SCENES, make_scene
from sim_runner.scenes.config import FLUNG_ABOVE_M, SUNK_BELOW_M, Goal

ENV_IDS = {"granular": "wmvae/Granular-v0", "rope": "wmvae/Rope-v0", "cloth": "wmvae/Cloth-v0"}
MAX_EPISODE_STEPS = 20


class SceneEnv(gymnasium.Env):
    """One PyBullet scene of :mod:`sim_runner.scenes` behind gymnasium's API; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scene: str = "granular", render_mode: str | None = None, success_cd: float = 0.0, **scene_params: Any) -> None:
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}; known scenes: {sorted(SCENES)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not success_cd >= 0:
            raise ValueError(f"success_cd must be >= 0 metres, got {success_cd!r}")
        self.render_mode = render_mode
        self.success_cd = float(success_cd)
        self.scene = make_scene(scene, **scene_params)
        size = self.scene.config.image_size
        half = float(self.scene.config.table_half_extent)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, shape=(size, size, 3), dtype=np.uint8),
                # What the scene's divergence check lets through: on the table, neither sunk nor flung.
                "particles": spaces.Box(
                    np.tile(np.array([-half, -half, -SUNK_BELOW_M], dtype=np.float32), (self.scene.num_particles, 1)),
                    np.tile(np.array([half, half, FLUNG_ABOVE_M], dtype=np.float32), (self.scene.num_particles, 1)),
                    dtype=np.float32,
                ),
            }
        )
        self.action_space = spaces.Box(self.scene.action_low, self.scene.action_high, dtype=np.float32)
        self.goal: Goal | None = None
        self._image: np.ndarray | None = None

    def _obs(self, image: np.ndarray, particles: np.ndarray) -> dict[str, np.ndarray]:
        self._image = image
        return {"image": image, "particles": np.asarray(particles, dtype=np.float32)}

    def _info(self, particles: np.ndarray, cd: float | None = None, **extra: Any) -> dict[str, Any]:
        assert self.goal is not None
        cd = float(chamfer_distance(particles, self.goal.particles)) if cd is None else float(cd)
        # Copies: gymnasium's users keep the info dicts they are given.
        return {"cd": cd, "goal_image": self.goal.image.copy(), "goal_particles": self.goal.particles.copy(), **extra}

    def _goal_from(self, goal: Any) -> Goal:
        if isinstance(goal, Goal):
            image, particles = goal.image, goal.particles
        elif isinstance(goal, dict) and {"image", "particles"} <= set(goal):
            image, particles = goal["image"], goal["particles"]
        else:
            raise ValueError("options['goal'] must be a Goal or a dict with 'image' and 'particles'")
        image = np.asarray(image, dtype=np.uint8)
        particles = np.asarray(particles, dtype=np.float32)
        if particles.shape != (self.scene.num_particles, 3):
            raise ValueError(f"goal particles must have shape ({self.scene.num_particles}, 3), got {particles.shape}")
        if image.shape != self.observation_space["image"].shape:
            raise ValueError(f"goal image must have shape {self.observation_space['image'].shape}, got {image.shape}")
        return Goal(image, particles)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"goal"})
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; known: ['goal']")
        # The seed is the scene's own reset seed, so that a collected episode (whose file records
        # it) starts here exactly as it did; the goal's seed comes from the seeded generator.
        drawn, goal_seed = (int(v) for v in self.np_random.integers(0, 2**31 - 1, size=2))
        image, info = self.scene.reset(int(seed) if seed is not None else drawn)
        self.goal = self._goal_from(options["goal"]) if "goal" in options else self.scene.sample_goal(goal_seed)
        self.scene.set_goal(self.goal)
        return self._obs(image, info["particles"]), self._info(info["particles"], clipped=False)

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        if self.goal is None:
            raise RuntimeError("call reset() before step()")
        image, reward, _, _, info = self.scene.step(action)  # the scene's reward: -CD to the goal set at reset
        particles = info["particles"]
        out = self._info(particles, cd=-reward, clipped=bool(info["clipped"]), action=info["action"])
        return self._obs(image, particles), -out["cd"], out["cd"] < self.success_cd, False, out

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return None if self._image is None else self._image.copy()

    def close(self) -> None:
        self.scene.close()


def register_envs() -> None:
    """Register the three ids with gymnasium (idempotent)."""
    for scene, env_id in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="sim_runner.gym_env:SceneEnv", kwargs={"scene": scene}, max_episode_steps=MAX_EPISODE_STEPS)


register_envs()
