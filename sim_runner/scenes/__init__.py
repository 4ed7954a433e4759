"""The PyBullet scenes of the paper's experiments and their registry.

``SCENES`` maps a scene name to its class; ``make_scene(name, **kwargs)`` builds one
(keyword arguments are the scene config's fields, or ``config=`` a config or dict).
"""

from __future__ import annotations

from typing import Any

from sim_runner.scenes.cloth import ClothConfig, ClothScene
from sim_runner.scenes.base import RigidScene, Scene
from sim_runner.scenes.config import CameraConfig, Goal, SceneConfig, SimulationDiverged, Workspace, check_action
from sim_runner.scenes.granular import GranularConfig, GranularScene
from sim_runner.scenes.rope import RopeConfig, RopeScene

SCENES: dict[str, type[Scene]] = {
    "granular": GranularScene,
    "rope": RopeScene,
    "cloth": ClothScene,
}


def make_scene(name: str, **kwargs: Any) -> Scene:
    """Build the scene called ``name`` (one of ``SCENES``) with config overrides ``kwargs``."""
    try:
        cls = SCENES[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; known scenes: {sorted(SCENES)}") from None
    return cls(**kwargs)


__all__ = [
    "SCENES",
    "CameraConfig",
    "ClothConfig",
    "ClothScene",
    "Goal",
    "GranularConfig",
    "GranularScene",
    "RigidScene",
    "RopeConfig",
    "RopeScene",
    "Scene",
    "SceneConfig",
    "SimulationDiverged",
    "Workspace",
    "check_action",
    "make_scene",
]
