"""Granular: ~300 small spheres in one layer on a table, pushed by a cylinder.

Layout: the spheres sit on a jittered square grid centred near the origin (a random subset
of the grid's cells, the whole layer shifted a little; all from the reset seed). One layer
only: stacked spheres never come to rest. Particles are the sphere centres, (P, 3) metres.

Workspace: x, y in [-0.30, 0.30] m (the heap is about 0.37 m across at reset).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet

from sim_runner.scenes.base import RigidScene
from sim_runner.scenes.config import CameraConfig, Goal, SceneConfig, Workspace


@dataclass
class GranularConfig(SceneConfig):
    """Granular scene parameters (metres, kilograms)."""

    num_particles: int = 300
    radius: float = 0.01
    mass: float = 0.002
    spacing: float = 0.022  # grid pitch; > 2 * (radius + jitter) so no two spheres overlap
    jitter: float = 0.0008
    grid_side: int = 18  # cells per side; num_particles of the side**2 cells are filled
    layout_shift: float = 0.03  # the whole layer is shifted by U(-s, s) in x and y
    lateral_friction: float = 0.5
    rolling_friction: float = 0.002  # enough to stop rolling spheres within ~60 steps
    spinning_friction: float = 0.002
    linear_damping: float = 0.1
    angular_damping: float = 0.3
    goal_scale: tuple = (0.6, 0.9)  # sample_goal shrinks the heap by U(lo, hi) about its centroid ...
    goal_shift: float = 0.1  # ... and shifts it by U(-s, s) in x and y
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(distance=0.85, pitch=-60.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_particles < 1 or self.num_particles > self.grid_side**2:
            raise ValueError(f"num_particles must be in [1, grid_side**2 = {self.grid_side**2}], got {self.num_particles}")
        if self.spacing <= 2 * (self.radius + self.jitter):
            raise ValueError("spacing must exceed 2 * (radius + jitter): spheres would overlap")


class GranularScene(RigidScene):
    """A layer of spheres pushed by a cylinder; see the module docstring."""

    name = "granular"
    config_cls = GranularConfig
    workspace = Workspace(-0.30, 0.30, -0.30, 0.30)
    renders_from_particles = True  # identical spheres of one colour

    @property
    def num_particles(self) -> int:
        return self.config.num_particles

    def _build(self, rng: np.random.Generator) -> None:
        c = self.config
        n = c.grid_side
        cells = np.sort(rng.choice(n * n, size=c.num_particles, replace=False))
        ij = np.stack([cells // n, cells % n], axis=1).astype(np.float64)
        xy = (ij - (n - 1) / 2.0) * c.spacing
        xy += rng.uniform(-c.jitter, c.jitter, size=xy.shape) + rng.uniform(-c.layout_shift, c.layout_shift, size=2)
        pos = np.concatenate([xy, np.full((len(xy), 1), c.radius)], axis=1)
        col = self._call(pybullet.createCollisionShape, pybullet.GEOM_SPHERE, radius=c.radius)
        vis = self._call(pybullet.createVisualShape, pybullet.GEOM_SPHERE, radius=c.radius, rgbaColor=[0.25, 0.45, 0.85, 1])
        ids = self._call(
            pybullet.createMultiBody,
            baseMass=c.mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            batchPositions=pos.tolist(),
        )
        self._ids = list(ids) if isinstance(ids, (list, tuple)) else [ids]
        for b in self._ids:
            self._call(
                pybullet.changeDynamics,
                b,
                -1,
                lateralFriction=c.lateral_friction,
                rollingFriction=c.rolling_friction,
                spinningFriction=c.spinning_friction,
                linearDamping=c.linear_damping,
                angularDamping=c.angular_damping,
            )

    def render_particles(self, particles: np.ndarray) -> np.ndarray:
        self._require_reset()
        particles = np.asarray(particles, dtype=np.float64)
        if particles.shape != (len(self._ids), 3):
            raise ValueError(f"particles must have shape ({len(self._ids)}, 3), got {particles.shape}")
        return self._render_teleported(particles, [[0, 0, 0, 1]] * len(particles))

    def place_particles(self, particles: np.ndarray) -> None:
        """Put the spheres at ``particles`` (P, 3) metres, at rest: a recorded state to replay
        actions from (a sphere's orientation does not change how it looks or collides)."""
        self._require_reset()
        particles = np.asarray(particles, dtype=np.float64)
        if particles.shape != (len(self._ids), 3) or not np.isfinite(particles).all():
            raise ValueError(f"particles must be finite with shape ({len(self._ids)}, 3), got {particles.shape}")
        for body, pos in zip(self._ids, particles):
            self._call(pybullet.resetBasePositionAndOrientation, body, pos.tolist(), [0, 0, 0, 1])
            self._call(pybullet.resetBaseVelocity, body, [0, 0, 0], [0, 0, 0])

    def sample_goal(self, seed: int) -> Goal:
        """The current heap shrunk by U(goal_scale) about its centroid and shifted, rendered.

        As DINO-WM's random goals, the goal is teleported, not simulated: a strongly shrunk
        layer may overlap. The scene's state is saved and restored around it.
        """
        self._require_reset()
        c = self.config
        rng = np.random.default_rng(seed)
        cur = self._particles()
        centre = cur[:, :2].mean(axis=0)
        scale = rng.uniform(*c.goal_scale)
        shift = rng.uniform(-c.goal_shift, c.goal_shift, size=2)
        goal = cur.copy()
        goal[:, :2] = centre + (cur[:, :2] - centre) * scale + shift
        goal[:, :2] += self.workspace.fit_shift(goal[:, :2])
        image = self._render_teleported(goal, [[0, 0, 0, 1]] * len(goal))
        return Goal(image, goal.astype(np.float32))
