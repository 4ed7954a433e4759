"""The random data-collection policy: actions that mostly touch the object.

After DINO-WM's sampler: a push starts just outside the object next to a randomly chosen
particle and runs through it; a pick-and-place grasps a random node and carries it a random
distance in a random direction. A fraction ``random_fraction`` of the actions are uniform
in the workspace instead, so the data also covers pushes that miss. Every action lies
inside the workspace (no clipping).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_runner.scenes.base import Scene
from sim_runner.scenes.config import Workspace


@dataclass
class PolicyConfig:
    """Parameters of the random policy (metres)."""

    random_fraction: float = 0.2  # share of actions drawn uniformly in the workspace
    push_length: tuple = (0.06, 0.2)  # how far a push runs past the chosen particle
    place_distance: tuple = (0.05, 0.2)  # how far a pick-and-place carries the node
    clearance: float = 0.005  # a push starts this far from touching the object

    def __post_init__(self) -> None:
        if not 0.0 <= self.random_fraction <= 1.0:
            raise ValueError(f"random_fraction must be in [0, 1], got {self.random_fraction}")


def _clip(a: np.ndarray, ws: Workspace) -> np.ndarray:
    return np.clip(a, ws.low.astype(np.float64), ws.high.astype(np.float64))


def uniform_action(workspace: Workspace, rng: np.random.Generator) -> np.ndarray:
    """(4,) start and end drawn uniformly in the workspace."""
    return rng.uniform(workspace.low.astype(np.float64), workspace.high.astype(np.float64))


def random_push(
    particles: np.ndarray,
    workspace: Workspace,
    rng: np.random.Generator,
    contact_radius: float,
    push_length: tuple = (0.06, 0.2),
    max_approach: float = 0.08,
    tries: int = 10,
) -> np.ndarray:
    """(4,) a push through a random particle of ``particles`` (P, 3).

    The start is the first point, walking back from the particle against the push direction,
    where a pusher of ``contact_radius`` (its radius + a particle's + clearance) touches
    nothing; the end lies ``push_length`` past the particle. Particles deep inside the
    object (walk-back longer than ``max_approach``) are redrawn up to ``tries`` times, so
    pushes start at the object's edge rather than crossing all of it.
    """
    xy = np.asarray(particles, dtype=np.float64)[:, :2]
    angle = rng.uniform(-np.pi, np.pi)
    u = np.array([np.cos(angle), np.sin(angle)])
    for _ in range(tries):
        target = xy[rng.integers(len(xy))]
        back = _walk_back(xy, target, u, contact_radius, limit=max_approach)
        if back <= max_approach:
            break
    else:  # every draw was deep inside: walk the last one all the way out
        back = min(_walk_back(xy, target, u, contact_radius, limit=1.0), 1.0)
    start = target - back * u
    end = target + rng.uniform(*push_length) * u
    return _clip(np.concatenate([start, end]), workspace)


def _walk_back(xy: np.ndarray, target: np.ndarray, u: np.ndarray, contact_radius: float, limit: float) -> float:
    """Distance from ``target`` back along -u to the first contact-free point (> limit: inf)."""
    for back in np.arange(0.0, limit + 1e-9, 0.005):
        if np.min(np.linalg.norm(xy - (target - back * u), axis=1)) > contact_radius:
            return float(back)
    return float("inf")


def random_pick_and_place(
    particles: np.ndarray,
    workspace: Workspace,
    rng: np.random.Generator,
    place_distance: tuple = (0.05, 0.2),
) -> np.ndarray:
    """(4,) grasp a random node of ``particles`` (P, 3), place it ``place_distance`` away."""
    xy = np.asarray(particles, dtype=np.float64)[:, :2]
    pick = xy[rng.integers(len(xy))]
    angle = rng.uniform(-np.pi, np.pi)
    place = pick + rng.uniform(*place_distance) * np.array([np.cos(angle), np.sin(angle)])
    return _clip(np.concatenate([pick, place]), workspace)


class RandomPolicy:
    """Draws the next action for ``scene`` from its current particles; seeded by ``rng``."""

    def __init__(self, scene: Scene, rng: np.random.Generator, config: PolicyConfig | None = None) -> None:
        self.scene = scene
        self.rng = rng
        self.config = config or PolicyConfig()

    def __call__(self) -> np.ndarray:
        c, ws = self.config, self.scene.workspace
        if self.rng.uniform() < c.random_fraction:
            return uniform_action(ws, self.rng)
        if self.scene.action_kind == "pick_and_place":
            return random_pick_and_place(self.scene.particles, ws, self.rng, c.place_distance)
        scfg = self.scene.config
        contact = scfg.pusher_radius + getattr(scfg, "radius", 0.0) + c.clearance
        return random_push(self.scene.particles, ws, self.rng, contact, c.push_length)
