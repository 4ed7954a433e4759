"""The plain parts of a scene: its configuration and camera, its workspace and goals, the
action check and the divergence test. No physics here (see :mod:`sim_runner.scenes.base`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from wmvae.data import ACTION_DIM

# A particle this far below the table top has fallen through it; one this high has been flung.
SUNK_BELOW_M = 0.02
FLUNG_ABOVE_M = 0.5


class SimulationDiverged(RuntimeError):
    """The physics blew up: a particle left the table (fell through it, flew off) or is NaN.

    Soft bodies in PyBullet occasionally explode; a frame taken after that is not a state of
    the scene, and its Chamfer distances run to metres, so callers redo or drop the episode.
    """


def divergence(particles: np.ndarray, table_half_extent: float) -> str | None:
    """Why ``particles`` (P, 3) metres are not a state of the scene, or None when they are."""
    p = np.asarray(particles, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        return "a particle position is not finite"
    off = np.abs(p[:, :2]).max()
    if off > table_half_extent:
        return f"a particle is {off:.2f} m from the centre, off the table (half extent {table_half_extent} m)"
    if p[:, 2].min() < -SUNK_BELOW_M:
        return f"a particle fell through the table (z = {p[:, 2].min():.3f} m)"
    if p[:, 2].max() > FLUNG_ABOVE_M:
        return f"a particle was flung to z = {p[:, 2].max():.2f} m"
    return None


class Goal(NamedTuple):
    """A goal state: what it looks like and where its particles are."""

    image: np.ndarray  # (H, W, 3) uint8
    particles: np.ndarray  # (P, 3) float32, metres


@dataclass(frozen=True)
class Workspace:
    """The rectangle, in metres on the table plane (z = 0), where actions may start and end."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @property
    def low(self) -> np.ndarray:
        """(4,) float32 lower bound of an action (x_start, y_start, x_end, y_end)."""
        return np.array([self.x_min, self.y_min, self.x_min, self.y_min], dtype=np.float32)

    @property
    def high(self) -> np.ndarray:
        """(4,) float32 upper bound of an action."""
        return np.array([self.x_max, self.y_max, self.x_max, self.y_max], dtype=np.float32)

    def fit_shift(self, xy: np.ndarray) -> np.ndarray:
        """(2,) smallest shift that moves the points ``xy`` (P, 2) inside (centres them if too wide)."""
        out = np.zeros(2)
        for k, (lo, hi) in enumerate([(self.x_min, self.x_max), (self.y_min, self.y_max)]):
            v_min, v_max = float(xy[:, k].min()), float(xy[:, k].max())
            if v_max - v_min > hi - lo:
                out[k] = (lo + hi) / 2 - (v_min + v_max) / 2
            else:
                out[k] = max(0.0, lo - v_min) - max(0.0, v_max - hi)
        return out


@dataclass
class CameraConfig:
    """A pinhole camera looking at ``target`` from ``distance`` metres (angles in degrees)."""

    target: tuple = (0.0, 0.0, 0.0)
    distance: float = 0.95
    yaw: float = 0.0
    pitch: float = -60.0
    fov: float = 45.0
    near: float = 0.05
    far: float = 5.0
    light_direction: tuple = (0.4, -0.6, 1.0)


@dataclass
class SceneConfig:
    """Parameters shared by every scene. Lengths in metres, speeds in m/s, times in steps."""

    image_size: int = 224  # observations are image_size x image_size RGB
    time_step: float = 1.0 / 240.0
    solver_iterations: int = 10
    push_speed: float = 0.4  # along the pushing path: slow pushes keep the contacts stable
    lift_speed: float = 0.8  # lowering and lifting the end-effector
    settle_steps: int = 200  # at most this many steps after an action before the frame is taken
    settle_check_every: int = 20  # settling stops early once particles move slower than settle_speed
    settle_speed: float = 0.005
    pusher_radius: float = 0.02
    pusher_height: float = 0.06
    pusher_mass: float = 1.0
    pusher_clearance: float = 0.002  # gap between the pusher's bottom and the table while pushing
    pusher_max_force: float = 500.0
    lift_height: float = 0.05  # height of the pusher's bottom between pushes: clear of every object
    table_half_extent: float = 0.6
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        if isinstance(self.camera, dict):  # configs round-trip through JSON
            self.camera = CameraConfig(**self.camera)
        if self.image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {self.image_size}")
        if self.settle_steps < 0 or self.settle_check_every < 1:
            raise ValueError("settle_steps must be >= 0 and settle_check_every >= 1")
        if self.push_speed <= 0 or self.lift_speed <= 0 or self.time_step <= 0:
            raise ValueError("push_speed, lift_speed and time_step must be positive")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_config(config_cls: type, config: Any = None, **overrides: Any) -> Any:
    """A ``config_cls`` from an instance, a dict (e.g. JSON params) or defaults, plus overrides."""
    if config is None:
        base: dict = {}
    elif isinstance(config, dict):
        base = dict(config)
    elif isinstance(config, config_cls):
        base = dataclasses.asdict(config)
    else:
        raise TypeError(f"config must be a {config_cls.__name__} or a dict, got {type(config).__name__}")
    base.update(overrides)
    known = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(base) - known)
    if unknown:
        raise ValueError(f"unknown {config_cls.__name__} parameters: {unknown}; known: {sorted(known)}")
    return config_cls(**base)


def check_action(action: Any, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, bool]:
    """Validate one action and clip it to [low, high].

    Returns the clipped (4,) float64 action and whether clipping changed it. Raises
    ValueError for a wrong shape or a non-finite value.
    """
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be {ACTION_DIM} numbers (x_start, y_start, x_end, y_end), got {action!r}") from exc
    if a.shape != (ACTION_DIM,):
        raise ValueError(
            f"action must have shape ({ACTION_DIM},) = (x_start, y_start, x_end, y_end) in metres, got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()}")
    clipped = np.clip(a, low.astype(np.float64), high.astype(np.float64))
    return clipped, bool(np.any(clipped != a))
