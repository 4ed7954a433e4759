"""What every PyBullet scene shares: the pusher, rendering and the API (the configuration, camera,
workspace, goals and action checks are in :mod:`sim_runner.scenes.config`).

A scene is a small gymnasium-style environment (no gymnasium dependency):

- ``reset(seed) -> (obs, info)``
- ``step(action) -> (obs, reward, terminated, truncated, info)`` (gymnasium's 5-tuple;
  ``reward`` is minus the Chamfer distance to the goal set with :meth:`Scene.set_goal`, 0.0
  when no goal is set; ``terminated`` and ``truncated`` are always False: a scene has no
  time limit, episodes are cut by their caller)
- ``render() -> (H, W, 3) uint8``, ``close()``; a scene is also a context manager.

``obs`` is the rendered RGB image, uint8 ``(H, W, 3)``. ``info`` always carries
``particles`` (P, 3) float32 in metres and ``clipped`` (bool: the action was outside the
workspace and was clipped); ``step`` adds ``action`` (the (4,) action actually executed).

An action is ``(x_start, y_start, x_end, y_end)`` in metres, a planar motion of the
end-effector inside the scene's ``workspace``; ``action_low`` / ``action_high`` are its
bounds as (4,) float32 arrays. The end-effector is a dynamic body held by a fixed
constraint whose target moves along the path, so it pushes instead of tunnelling; it is
only ever teleported while lifted clear of the object. Between actions it is parked far
above the table, out of the camera's view, so an observation shows the object alone.

Each scene owns its own ``p.DIRECT`` physics client, so several scenes live in one process.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import pybullet

from sim_runner.metrics import chamfer_distance
from sim_runner.scenes.config import (
    Goal,
    SceneConfig,
    SimulationDiverged,
    Workspace,
    check_action,
    divergence,
    make_config,
)

class Scene:
    """Base class of the PyBullet scenes; subclasses build the object and execute an action.

    Subclasses set ``name``, ``config_cls`` and ``workspace`` and implement
    ``_build(rng)``, ``_particles()`` and ``_execute(action) -> dict``.
    """

    name: ClassVar[str] = ""
    config_cls: ClassVar[type] = SceneConfig
    workspace: ClassVar[Workspace]
    # True where a replay is bit-exact only as the first episode of a fresh process (cloth);
    # the collector then gives every episode its own worker process.
    fresh_process_per_episode: ClassVar[bool] = False
    # "push" (the end-effector sweeps the table from start to end) or "pick_and_place".
    action_kind: ClassVar[str] = "push"
    # True where an observation is a function of the particles alone (identical bodies whose
    # look does not depend on their orientation, or the nodes of one mesh drawn at them), so
    # ``render_particles`` draws any state.
    renders_from_particles: ClassVar[bool] = False

    def __init__(self, config: Any = None, **overrides: Any) -> None:
        self.config = make_config(self.config_cls, config, **overrides)
        self._cid = pybullet.connect(pybullet.DIRECT)
        self._goal: np.ndarray | None = None
        self._seed: int | None = None
        self._pusher: int | None = None
        self._pusher_constraint: int | None = None
        self._pusher_pos = np.zeros(3)
        self._view, self._proj = self._camera_matrices()

    # ------------------------------------------------------------------ public API
    @property
    def action_low(self) -> np.ndarray:
        """(4,) float32: lower bound of (x_start, y_start, x_end, y_end), metres."""
        return self.workspace.low

    @property
    def action_high(self) -> np.ndarray:
        """(4,) float32: upper bound of (x_start, y_start, x_end, y_end), metres."""
        return self.workspace.high

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return (self.config.image_size, self.config.image_size, 3)

    @property
    def num_particles(self) -> int:
        """P, the number of particles, fixed by the config."""
        raise NotImplementedError

    @property
    def particles(self) -> np.ndarray:
        """(P, 3) float32 positions of the object's particles, metres."""
        return np.asarray(self._particles(), dtype=np.float32)

    @property
    def seed(self) -> int | None:
        """The seed of the last reset."""
        return self._seed

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Rebuild the scene; ``seed`` fixes the object's initial layout. Returns (obs, info)."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._seed = int(seed)
        rng = np.random.default_rng(self._seed)
        self._reset_world()
        self._build(rng)
        self._settle()
        return self.render(), {"particles": self.particles, "clipped": False}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Execute one action, let the scene settle, return the gymnasium 5-tuple."""
        self._require_reset()
        a, clipped = check_action(action, self.action_low, self.action_high)
        extra = self._execute(a)
        self._settle()
        particles = self.particles
        why = divergence(particles, self.config.table_half_extent)
        if why is not None:
            raise SimulationDiverged(f"{self.name} (seed {self._seed}) diverged after action {np.round(a, 4).tolist()}: {why}")
        reward = 0.0 if self._goal is None else -chamfer_distance(particles, self._goal)
        info = {"particles": particles, "clipped": clipped, "action": a.astype(np.float32), **extra}
        return self.render(), reward, False, False, info

    def render(self) -> np.ndarray:
        """The current view, (H, W, 3) uint8, from the configured camera (ER_TINY_RENDERER)."""
        return self._render_client(self._cid)

    def _render_client(self, client: int) -> np.ndarray:
        """The view of physics client ``client`` from this scene's camera, (H, W, 3) uint8."""
        size = self.config.image_size
        _, _, rgba, _, _ = pybullet.getCameraImage(
            size,
            size,
            viewMatrix=self._view,
            projectionMatrix=self._proj,
            renderer=pybullet.ER_TINY_RENDERER,
            lightDirection=list(self.config.camera.light_direction),
            shadow=0,
            flags=pybullet.ER_NO_SEGMENTATION_MASK,
            physicsClientId=client,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3].copy()

    def set_goal(self, goal: Goal | np.ndarray | None) -> None:
        """Set the particles that ``step``'s reward is measured against (None clears it)."""
        if goal is None:
            self._goal = None
            return
        particles = goal.particles if isinstance(goal, Goal) else goal
        self._goal = np.asarray(particles, dtype=np.float32).reshape(-1, 3)

    def sample_goal(self, seed: int) -> Goal:
        """A random goal derived from the current state, which is left untouched."""
        raise NotImplementedError

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if self._cid >= 0:
            try:
                pybullet.disconnect(physicsClientId=self._cid)
            except pybullet.error:
                pass
            self._cid = -1

    def __enter__(self) -> "Scene":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ subclass hooks
    def _build(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _particles(self) -> np.ndarray:
        raise NotImplementedError

    def _execute(self, action: np.ndarray) -> dict:
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def render_particles(self, particles: np.ndarray) -> np.ndarray:
        """The view (H, W, 3) uint8 of the object with its particles at ``particles`` (P, 3).

        Only for scenes with ``renders_from_particles``; the scene's own state is unchanged.
        """
        raise NotImplementedError(f"{self.name}: an observation is not a function of the particles alone")

    def relabel(self, particles: np.ndarray, matrix: Any) -> np.ndarray:
        """``particles`` (..., P, 3) of a state moved by the 2 x 2 orthogonal ``matrix``, in the
        order in which this scene labels such a state (for ``render_particles`` and the data).

        The identity here: where every particle looks alike (Granular), labels carry no look.
        A scene whose particles are the nodes of one textured body (Cloth) permutes them.
        """
        return particles

    def _require_reset(self) -> None:
        if self._cid < 0:
            raise RuntimeError(f"{type(self).__name__} is closed")
        if self._seed is None:
            raise RuntimeError(f"call {type(self).__name__}.reset() before step()")

    def _call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        return fn(*args, physicsClientId=self._cid, **kwargs)

    def _reset_world(self, flags: int = 0) -> None:
        c = self.config
        pybullet.resetSimulation(flags=flags, physicsClientId=self._cid)
        pybullet.setGravity(0, 0, -9.81, physicsClientId=self._cid)
        pybullet.setTimeStep(c.time_step, physicsClientId=self._cid)
        # deterministicOverlappingPairs makes the contact order, hence a replay, reproducible.
        pybullet.setPhysicsEngineParameter(
            numSolverIterations=c.solver_iterations, deterministicOverlappingPairs=1, physicsClientId=self._cid
        )
        self._make_table()
        self._make_pusher()

    def _make_table(self, client: int | None = None) -> int:
        """The table in this scene's physics client, or in ``client`` (a view-only twin)."""
        # A static box rather than a GEOM_PLANE: a plane makes the cloth hover and run slower.
        on = {"physicsClientId": self._cid if client is None else client}
        h = self.config.table_half_extent
        col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[h, h, 0.02], **on)
        vis = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=[h, h, 0.02], rgbaColor=[0.78, 0.74, 0.68, 1], **on)
        table = pybullet.createMultiBody(baseMass=0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis, basePosition=[0, 0, -0.02], **on)
        pybullet.changeDynamics(table, -1, lateralFriction=0.5, **on)
        return table

    def _pusher_collides(self) -> bool:
        return True

    def _make_pusher(self) -> None:
        c = self.config
        col = (
            self._call(pybullet.createCollisionShape, pybullet.GEOM_CYLINDER, radius=c.pusher_radius, height=c.pusher_height)
            if self._pusher_collides()
            else -1
        )
        vis = self._call(
            pybullet.createVisualShape, pybullet.GEOM_CYLINDER, radius=c.pusher_radius, length=c.pusher_height, rgbaColor=[0.2, 0.2, 0.25, 1]
        )
        self._pusher_pos = self._park_position()
        self._pusher = self._call(
            pybullet.createMultiBody,
            baseMass=c.pusher_mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=self._pusher_pos.tolist(),
        )
        self._call(pybullet.changeDynamics, self._pusher, -1, lateralFriction=0.3, linearDamping=0.0, angularDamping=0.0)
        self._pusher_constraint = self._call(
            pybullet.createConstraint,
            self._pusher,
            -1,
            -1,
            -1,
            pybullet.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            self._pusher_pos.tolist(),
        )
        self._call(pybullet.changeConstraint, self._pusher_constraint, self._pusher_pos.tolist(), maxForce=c.pusher_max_force)

    def _park_position(self) -> np.ndarray:
        # Far above the table: out of the camera's view and of every contact.
        return np.array([0.0, 0.0, 3.0])

    def _pusher_z(self, bottom: float) -> float:
        """Centre height of the pusher whose bottom is at ``bottom``."""
        return bottom + 0.5 * self.config.pusher_height

    def _teleport_pusher(self, pos: np.ndarray) -> None:
        """Move the pusher instantly; only ever called while it touches nothing."""
        self._pusher_pos = np.asarray(pos, dtype=np.float64)
        self._call(pybullet.resetBasePositionAndOrientation, self._pusher, self._pusher_pos.tolist(), [0, 0, 0, 1])
        self._call(pybullet.resetBaseVelocity, self._pusher, [0, 0, 0], [0, 0, 0])
        self._call(pybullet.changeConstraint, self._pusher_constraint, self._pusher_pos.tolist(), maxForce=self.config.pusher_max_force)

    def _move_pusher(self, target: np.ndarray, speed: float) -> None:
        """Drag the constraint target in a straight line to ``target`` at ``speed``, stepping."""
        start = self._pusher_pos
        target = np.asarray(target, dtype=np.float64)
        dist = float(np.linalg.norm(target - start))
        n = max(1, int(math.ceil(dist / (speed * self.config.time_step))))
        for i in range(1, n + 1):
            pos = start + (target - start) * (i / n)
            self._call(pybullet.changeConstraint, self._pusher_constraint, pos.tolist(), maxForce=self.config.pusher_max_force)
            self._call(pybullet.stepSimulation)
        self._pusher_pos = target

    def _hold(self, steps: int) -> None:
        for _ in range(steps):
            self._call(pybullet.stepSimulation)

    def _push(self, start_xy: np.ndarray, end_xy: np.ndarray) -> None:
        """Lower the pusher at ``start_xy``, push to ``end_xy`` along the table, lift, park."""
        c = self.config
        up, down = self._pusher_z(c.lift_height), self._pusher_z(c.pusher_clearance)
        self._teleport_pusher(np.array([start_xy[0], start_xy[1], up]))
        self._move_pusher(np.array([start_xy[0], start_xy[1], down]), c.lift_speed)
        self._move_pusher(np.array([end_xy[0], end_xy[1], down]), c.push_speed)
        self._move_pusher(np.array([end_xy[0], end_xy[1], up]), c.lift_speed)
        self._teleport_pusher(self._park_position())

    def _settle(self) -> int:
        """Step until every particle is slower than settle_speed, at most settle_steps; returns steps."""
        c = self.config
        prev = self._particles()
        steps = 0
        while steps < c.settle_steps:
            n = min(c.settle_check_every, c.settle_steps - steps)
            self._hold(n)
            steps += n
            cur = self._particles()
            if np.max(np.linalg.norm(cur - prev, axis=1)) < c.settle_speed * n * c.time_step:
                break
            prev = cur
        return steps

    def _camera_matrices(self) -> tuple[list, list]:
        cam = self.config.camera
        view = pybullet.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=list(cam.target), distance=cam.distance, yaw=cam.yaw, pitch=cam.pitch, roll=0, upAxisIndex=2
        )
        proj = pybullet.computeProjectionMatrixFOV(fov=cam.fov, aspect=1.0, nearVal=cam.near, farVal=cam.far)
        return view, proj


class RigidScene(Scene):
    """A scene whose object is a set of rigid bodies ``self._ids``, one particle per body.

    Its state round-trips through saveState/restoreState exactly, so goals are made by
    teleporting the bodies, rendering, and restoring.
    """

    _ids: list

    def _particles(self) -> np.ndarray:
        get = pybullet.getBasePositionAndOrientation
        return np.array([get(b, physicsClientId=self._cid)[0] for b in self._ids], dtype=np.float64)

    def _execute(self, action: np.ndarray) -> dict:
        self._push(action[:2], action[2:])
        return {}

    def _render_teleported(self, positions: np.ndarray, orientations: list) -> np.ndarray:
        """Render the bodies at ``positions`` (P, 3) / ``orientations``; the state is restored after."""
        state = self._call(pybullet.saveState)
        try:
            for b, pos, orn in zip(self._ids, positions, orientations):
                self._call(pybullet.resetBasePositionAndOrientation, b, list(map(float, pos)), orn)
            return self.render()
        finally:
            self._call(pybullet.restoreState, stateId=state)
            self._call(pybullet.removeState, state)
