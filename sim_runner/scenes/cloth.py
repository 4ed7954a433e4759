"""Cloth: a 15 x 15 mass-spring cloth, grasped at one point and placed at another.

The cloth is a generated square grid mesh (.obj, written to a temporary directory owned by
the scene) loaded as a soft body in PyBullet's deformable world. At reset it lies flat with
a random heading and offset (from the seed). Particles are the simulation-mesh nodes,
(225, 3) metres.

An action (x_pick, y_pick, x_place, y_place) grasps the node nearest to the pick point (if
one lies within ``grasp_radius`` in the table plane; otherwise nothing is grasped), lifts it
by ``lift_height``, carries it over the place point, lowers it and lets go. The gripper has
no collision shape: it holds the node through a soft-body anchor, and can therefore be
placed onto the node directly without disturbing anything. ``step``'s info adds
``grasped`` (bool).

Workspace: x, y in [-0.25, 0.25] m (the cloth is 0.3 m square).

Determinism: a cloth episode replays bit-exactly only as the first episode of a fresh
process; a second episode, or a second cloth scene, in the same process diverges (the
deformable solver keeps process-wide state; divergences of centimetres after a few
actions were measured). The collector therefore runs each cloth episode in its own process,
and, since soft bodies are not covered by saveState/restoreState,
:meth:`ClothScene.sample_goal` replays the episode in a twin process.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet

from sim_runner.scenes.base import Scene
from sim_runner.scenes.config import CameraConfig, Goal, SceneConfig, Workspace


@dataclass
class ClothConfig(SceneConfig):
    """Cloth scene parameters (metres, kilograms; spring constants as PyBullet's)."""

    grid: int = 15  # nodes per side
    size: float = 0.3  # side length
    mass: float = 0.5
    elastic_stiffness: float = 40.0
    bending_stiffness: float = 0.5
    damping_stiffness: float = 0.1
    friction: float = 2.0
    collision_margin: float = 0.004
    # Off by default: with self-collision on, 21 of 100 random 4-action episodes blew up (nodes
    # fell through the table or flew off); with it off, none of 124 (a folded cloth may then
    # pass through itself, as PyBullet's self-collision lets it do anyway at times).
    self_collision: bool = False
    spawn_height: float = 0.01  # the flat cloth is created this high and dropped onto the table
    layout_shift: float = 0.03  # the cloth's centre is U(-s, s) from the origin at reset
    layout_rotation: float = 45.0  # and its heading U(-r, r) degrees
    checker: int = 6  # squares per side of the cloth's checker texture
    grasp_radius: float = 0.03  # a pick point farther than this from every node grasps nothing
    lift_height: float = 0.08
    push_speed: float = 0.3  # carrying speed
    lift_speed: float = 0.3
    settle_steps: int = 160
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(distance=0.75, pitch=-60.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.grid < 2 or self.size <= 0:
            raise ValueError("a cloth needs grid >= 2 and a positive size")


def write_grid_obj(path: str, grid: int, size: float, vertices: np.ndarray | None = None) -> None:
    """Write a square ``grid`` x ``grid`` triangle mesh: flat, of side ``size`` and centred at 0,
    or with its nodes at ``vertices`` (grid * grid, 3) metres. Node (i, j) is vertex j * grid + i,
    with texture coordinates (i, j) / (grid - 1); each grid square is split along its diagonal
    from (i, j) to (i + 1, j + 1)."""
    lines = []
    if vertices is None:
        coords = np.linspace(-size / 2, size / 2, grid)
        for j in range(grid):
            for i in range(grid):
                lines.append(f"v {coords[i]:.6f} {coords[j]:.6f} 0.000000")
    else:
        lines.extend(f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in np.asarray(vertices, dtype=np.float64))
    for j in range(grid):
        for i in range(grid):
            lines.append(f"vt {i / (grid - 1):.6f} {j / (grid - 1):.6f}")
    for j in range(grid - 1):
        for i in range(grid - 1):
            a = j * grid + i + 1  # .obj indices start at 1
            b, c, d = a + 1, a + grid, a + grid + 1
            lines.append(f"f {a}/{a} {b}/{b} {d}/{d}")
            lines.append(f"f {a}/{a} {d}/{d} {c}/{c}")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def write_checker_png(path: str, squares: int, pixels: int = 16) -> None:
    """Write a ``squares`` x ``squares`` two-tone green checkerboard texture."""
    from PIL import Image

    ij = np.add.outer(np.arange(squares * pixels) // pixels, np.arange(squares * pixels) // pixels) % 2
    light, dark = np.array([120, 190, 120], np.uint8), np.array([40, 110, 60], np.uint8)
    Image.fromarray(np.where(ij[..., None] == 0, light, dark)).save(path)


def grid_relabeling(grid: int, matrix: Any) -> np.ndarray:
    """(grid * grid,) int ``order``: ``nodes[..., order, :]`` labels a cloth moved by the 2 x 2
    orthogonal integer ``matrix`` m as reset labels a cloth laid out that way.

    At reset, node (i, j) lies at R(yaw) (c_i, c_j) + shift, with c_i linear in i and symmetric
    about the grid's centre. m R(yaw) is R(yaw) m for a rotation and R(-yaw) m for a
    reflection, so the moved node (i, j) lies where reset puts node m (i, j) (about the centre)
    of a cloth with heading +-yaw: that node takes its label. Without it a mirrored cloth would
    be drawn with its checker texture mirrored, a cloth no reset lays out.
    """
    m = np.rint(np.asarray(matrix, dtype=np.float64)).astype(int)
    h = (grid - 1) / 2.0
    j, i = np.divmod(np.arange(grid * grid), grid)
    new_labels = np.stack([i - h, j - h], axis=1)
    source = new_labels @ m + h  # m^T (i', j'): the node whose image is (i', j')
    si, sj = np.rint(source).astype(int).T
    return sj * grid + si


class ClothScene(Scene):
    """A soft cloth moved by pick-and-place; see the module docstring."""

    name = "cloth"
    config_cls = ClothConfig
    workspace = Workspace(-0.25, 0.25, -0.25, 0.25)
    fresh_process_per_episode = True
    action_kind = "pick_and_place"
    # The view is the mesh drawn at its nodes with the texture on their labels (a freshly loaded
    # mesh renders within ~0.4 grey levels of the simulated one; see render_particles).
    renders_from_particles = True

    def __init__(self, config: Any = None, **overrides: Any) -> None:
        super().__init__(config, **overrides)
        self._tmpdir = tempfile.mkdtemp(prefix="wmvae-cloth-")
        self._mesh = os.path.join(self._tmpdir, "cloth.obj")
        write_grid_obj(self._mesh, self.config.grid, self.config.size)
        self._texture = os.path.join(self._tmpdir, "checker.png")
        write_checker_png(self._texture, self.config.checker)
        self._history: list[np.ndarray] = []
        self._cloth = -1
        # render_particles draws in a physics client of its own (the table and one cloth).
        self._viewer = -1
        self._viewer_texture = -1
        self._viewer_cloth = -1
        self._drawings = 0

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        self._history = []
        return super().reset(seed)

    def close(self) -> None:
        super().close()
        if getattr(self, "_viewer", -1) >= 0:
            try:
                pybullet.disconnect(physicsClientId=self._viewer)
            except pybullet.error:
                pass
            self._viewer = -1
        tmp = getattr(self, "_tmpdir", None)
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
            self._tmpdir = None

    def _reset_world(self, flags: int = 0) -> None:
        super()._reset_world(pybullet.RESET_USE_DEFORMABLE_WORLD)

    def _pusher_collides(self) -> bool:
        return False  # the gripper holds the cloth through an anchor, never by contact

    @property
    def num_particles(self) -> int:
        return self.config.grid**2

    def render_particles(self, particles: np.ndarray) -> np.ndarray:
        """The view (H, W, 3) uint8 of the cloth with its nodes at ``particles`` (P, 3) metres.

        The mesh is loaded again with its nodes there, in a second physics client that holds
        only the table, and drawn from the scene's camera: this scene's simulation is not
        touched (nothing steps there). The recorded frames of collected episodes re-render
        within ~0.4 grey levels (of 255) on average; the residue is the shading of the
        simulated mesh's normals.
        """
        if self._cid < 0:
            raise RuntimeError(f"{type(self).__name__} is closed")
        nodes = np.asarray(particles, dtype=np.float64)
        if nodes.shape != (self.num_particles, 3) or not np.isfinite(nodes).all():
            raise ValueError(f"particles must be finite with shape ({self.num_particles}, 3), got {nodes.shape}")
        viewer = self._viewer_client()
        if self._viewer_cloth >= 0:
            pybullet.removeBody(self._viewer_cloth, physicsClientId=viewer)
            self._viewer_cloth = -1
        # PyBullet caches a loaded mesh under its file name: every drawing needs a name of its own.
        self._drawings += 1
        mesh = os.path.join(self._tmpdir, f"drawn-{self._drawings}.obj")
        write_grid_obj(mesh, self.config.grid, self.config.size, vertices=nodes)
        try:
            self._viewer_cloth = self._load_cloth(viewer, mesh, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
        finally:
            os.remove(mesh)
        self._texture_cloth(viewer, self._viewer_cloth, self._viewer_texture)
        return self._render_client(viewer)

    def relabel(self, particles: np.ndarray, matrix: Any) -> np.ndarray:
        """The nodes (..., P, 3) of a moved cloth in reset's labelling (:func:`grid_relabeling`)."""
        return np.asarray(particles)[..., grid_relabeling(self.config.grid, matrix), :]

    def _viewer_client(self) -> int:
        """The physics client that ``render_particles`` draws in (created on first use)."""
        if self._viewer < 0:
            self._viewer = pybullet.connect(pybullet.DIRECT)
            pybullet.resetSimulation(flags=pybullet.RESET_USE_DEFORMABLE_WORLD, physicsClientId=self._viewer)
            self._make_table(self._viewer)
            self._viewer_texture = pybullet.loadTexture(self._texture, physicsClientId=self._viewer)
        return self._viewer

    def _load_cloth(self, client: int, mesh: str, position: list, orientation: list) -> int:
        """Load the mesh file ``mesh`` as the cloth soft body into ``client``; returns its id."""
        c = self.config
        return pybullet.loadSoftBody(
            mesh,
            basePosition=position,
            baseOrientation=orientation,
            mass=c.mass,
            useMassSpring=1,
            useBendingSprings=1,
            springElasticStiffness=c.elastic_stiffness,
            springBendingStiffness=c.bending_stiffness,
            springDampingStiffness=c.damping_stiffness,
            frictionCoeff=c.friction,
            useFaceContact=1,
            collisionMargin=c.collision_margin,
            useSelfCollision=int(c.self_collision),
            physicsClientId=client,
        )

    @staticmethod
    def _texture_cloth(client: int, cloth: int, texture: int) -> None:
        # A checker texture makes folds and the cloth's orientation visible in the image.
        pybullet.changeVisualShape(cloth, -1, rgbaColor=[1, 1, 1, 1], textureUniqueId=texture, flags=0, physicsClientId=client)

    def _layout(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """The reset cloth's centre (2,) metres and heading in radians, drawn from ``rng``."""
        c = self.config
        shift = rng.uniform(-c.layout_shift, c.layout_shift, size=2)
        return shift, math.radians(rng.uniform(-c.layout_rotation, c.layout_rotation))

    def _build(self, rng: np.random.Generator) -> None:
        c = self.config
        shift, yaw = self._layout(rng)
        position = [float(shift[0]), float(shift[1]), c.spawn_height]
        self._cloth = self._load_cloth(self._cid, self._mesh, position, list(pybullet.getQuaternionFromEuler([0, 0, yaw])))
        self._texture_cloth(self._cid, self._cloth, self._call(pybullet.loadTexture, self._texture))

    def _particles(self) -> np.ndarray:
        _, nodes = self._call(pybullet.getMeshData, self._cloth, -1, flags=pybullet.MESH_DATA_SIMULATION_MESH)
        return np.asarray(nodes, dtype=np.float64)

    def _execute(self, action: np.ndarray) -> dict:
        c = self.config
        self._history.append(action.copy())
        nodes = self._particles()
        d = np.linalg.norm(nodes[:, :2] - action[:2], axis=1)
        node = int(np.argmin(d))
        if d[node] > c.grasp_radius:
            return {"grasped": False}
        grab = nodes[node]
        self._teleport_pusher(grab)  # collision-free gripper: placing it on the node touches nothing
        anchor = self._call(pybullet.createSoftBodyAnchor, self._cloth, node, self._pusher, -1)
        up = grab[2] + c.lift_height
        self._move_pusher(np.array([grab[0], grab[1], up]), c.lift_speed)
        self._move_pusher(np.array([action[2], action[3], up]), c.push_speed)
        self._move_pusher(np.array([action[2], action[3], grab[2]]), c.lift_speed)
        self._call(pybullet.removeConstraint, anchor)
        self._teleport_pusher(self._park_position())
        return {"grasped": True}

    def sample_goal(self, seed: int) -> Goal:
        """The current cloth after one more random pick-and-place, simulated in a twin.

        The twin runs in a fresh Python process (the only place a cloth replay is exact, and
        where it leaves no trace on this process's simulation): it rebuilds the episode from
        its seed, replays the actions executed so far, then grasps a random node and places it
        at a random offset. This scene is not touched. Costs a process start (about a second)
        plus one pick-and-place per action so far, plus one.
        """
        self._require_reset()
        request = os.path.join(self._tmpdir, "twin.json")
        result = os.path.join(self._tmpdir, "twin.npz")
        with open(request, "w") as fh:
            json.dump(
                {"config": self.config.to_dict(), "seed": self._seed, "history": [a.tolist() for a in self._history], "goal_seed": int(seed)},
                fh,
            )
        package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in [package_root, os.environ.get("PYTHONPATH", "")] if p)}
        code = "import sys; from sim_runner.scenes.cloth import twin_goal_main; twin_goal_main(sys.argv[1], sys.argv[2])"
        proc = subprocess.run([sys.executable, "-c", code, request, result], env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"cloth goal twin failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
        with np.load(result) as data:
            return Goal(data["image"], data["particles"])


def twin_goal_main(request: str, result: str) -> None:
    """Entry point of the twin process: replay the request's episode plus one random pick-and-place."""
    from sim_runner.policy import random_pick_and_place

    with open(request) as fh:
        req = json.load(fh)
    rng = np.random.default_rng(req["goal_seed"])
    with ClothScene(req["config"]) as twin:
        twin.reset(req["seed"])
        for a in req["history"]:
            twin.step(a)
        obs, _, _, _, info = twin.step(random_pick_and_place(twin.particles, twin.workspace, rng))
    np.savez(result, image=obs, particles=info["particles"])
