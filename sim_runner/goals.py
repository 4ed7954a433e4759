"""Goals taken from recorded episodes (the alternative to a scene's ``sample_goal``).

A goal from a later frame of a collected episode is reachable by construction: the random
policy reached it from that episode's first frame.
"""

from __future__ import annotations

from wmvae.data import Dataset

from sim_runner.scenes.base import Goal


def goal_from_episode(dataset: Dataset, episode: int, frame: int = -1) -> Goal:
    """The image (H, W, 3) and particles (P, 3) of ``frame`` of ``episode`` (default: the last)."""
    image = dataset.frame(episode, frame)
    particles = dataset.particles[episode, frame]  # frame() above checked both indices
    return Goal(image, particles.copy())
