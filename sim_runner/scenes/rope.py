"""Rope: a chain of 40 capsules joined by point-to-point constraints, pushed by a cylinder.

The capsules (radius 1 cm, one segment = 0.5 m / 40 long) overlap their neighbours, so
collisions between capsules i, i+1 and i, i+2 are disabled: left on, the overlapping
neighbours push each other apart, the rope stretches and never settles. At reset the rope
lies on the table along a gentle random curve with a random heading and offset (from the
seed). Particles are the capsule centres, (40, 3) metres, from one end to the other.

Workspace: x, y in [-0.35, 0.35] m (the rope is 0.5 m long).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet

from sim_runner.scenes.base import RigidScene
from sim_runner.scenes.config import CameraConfig, Goal, SceneConfig, Workspace


@dataclass
class RopeConfig(SceneConfig):
    """Rope scene parameters (metres, kilograms, degrees)."""

    num_segments: int = 40
    length: float = 0.5
    radius: float = 0.01
    segment_mass: float = 0.005
    joint_max_force: float = 100.0
    lateral_friction: float = 0.6
    linear_damping: float = 0.2
    angular_damping: float = 0.2
    curvature: float = 4.0  # std (degrees) of the heading change per segment at reset
    layout_shift: float = 0.05  # the rope's centre is U(-s, s) from the origin at reset
    goal_rotation: tuple = (0.0, 90.0)  # sample_goal rotates the rope by U(lo, hi) degrees ...
    goal_shift: float = 0.1  # ... about its centroid and shifts it by U(-s, s) in x and y
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(distance=0.95, pitch=-60.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_segments < 3 or self.length <= 0 or self.radius <= 0:
            raise ValueError("a rope needs >= 3 segments, a positive length and radius")


def _yaw_quat(theta: float) -> list:
    """Orientation of a capsule (local z axis) lying on the table along heading ``theta``."""
    return list(pybullet.getQuaternionFromEuler([0.0, math.pi / 2, theta]))


class RopeScene(RigidScene):
    """A capsule chain pushed by a cylinder; see the module docstring."""

    name = "rope"
    config_cls = RopeConfig
    workspace = Workspace(-0.35, 0.35, -0.35, 0.35)

    @property
    def num_particles(self) -> int:
        return self.config.num_segments

    def _build(self, rng: np.random.Generator) -> None:
        c = self.config
        n, seg = c.num_segments, c.length / c.num_segments
        heading0 = rng.uniform(-math.pi, math.pi)
        headings = heading0 + np.cumsum(rng.normal(0.0, math.radians(c.curvature), size=n))
        # Joint points between consecutive capsules, then capsule centres midway between them.
        joints = np.zeros((n + 1, 2))
        joints[1:] = np.cumsum(seg * np.stack([np.cos(headings), np.sin(headings)], axis=1), axis=0)
        centres = 0.5 * (joints[1:] + joints[:-1])
        offset = rng.uniform(-c.layout_shift, c.layout_shift, size=2) - centres.mean(axis=0)
        centres += offset
        # The cylinder part is one segment long, so neighbours i, i+1 and i, i+2 overlap.
        col = self._call(pybullet.createCollisionShape, pybullet.GEOM_CAPSULE, radius=c.radius, height=seg)
        vis = self._call(pybullet.createVisualShape, pybullet.GEOM_CAPSULE, radius=c.radius, length=seg, rgbaColor=[0.85, 0.3, 0.2, 1])
        self._ids = []
        for (x, y), th in zip(centres, headings):
            b = self._call(
                pybullet.createMultiBody,
                baseMass=c.segment_mass,
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=[x, y, c.radius],
                baseOrientation=_yaw_quat(th),
            )
            self._call(
                pybullet.changeDynamics,
                b,
                -1,
                lateralFriction=c.lateral_friction,
                linearDamping=c.linear_damping,
                angularDamping=c.angular_damping,
            )
            self._ids.append(b)
        for i in range(n - 1):
            cid = self._call(
                pybullet.createConstraint,
                self._ids[i],
                -1,
                self._ids[i + 1],
                -1,
                pybullet.JOINT_POINT2POINT,
                [0, 0, 0],
                [0, 0, seg / 2],
                [0, 0, -seg / 2],
            )
            self._call(pybullet.changeConstraint, cid, maxForce=c.joint_max_force)
        for i in range(n):
            for j in (i + 1, i + 2):
                if j < n:
                    self._call(pybullet.setCollisionFilterPair, self._ids[i], self._ids[j], -1, -1, 0)

    def sample_goal(self, seed: int) -> Goal:
        """The current rope rotated by U(goal_rotation) degrees about its centroid and shifted.

        As DINO-WM's random goals, the goal is teleported, not simulated; the shift is reduced
        where needed to keep the rope inside the workspace. The scene's state is saved and
        restored around it.
        """
        self._require_reset()
        c = self.config
        rng = np.random.default_rng(seed)
        theta = math.radians(rng.uniform(*c.goal_rotation))
        shift = rng.uniform(-c.goal_shift, c.goal_shift, size=2)
        rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        cur = self._particles()
        centre = cur[:, :2].mean(axis=0)
        goal = cur.copy()
        goal[:, :2] = (cur[:, :2] - centre) @ rot.T + centre + shift
        goal[:, :2] += self.workspace.fit_shift(goal[:, :2])
        q_rot = pybullet.getQuaternionFromEuler([0.0, 0.0, theta])
        orns = [
            pybullet.multiplyTransforms([0, 0, 0], q_rot, [0, 0, 0], self._call(pybullet.getBasePositionAndOrientation, b)[1])[1]
            for b in self._ids
        ]
        image = self._render_teleported(goal, orns)
        return Goal(image, goal.astype(np.float32))
