"""``wmvae data merge``: one data set from several collections of the same scene.

    wmvae data merge data/granular-200x20.h5 data/granular-200x20-s2.h5 --out data/granular-400x20.h5

More data is the lever that moves the world model most (``docs/world-model.md``), and a second
collection with another ``--seed`` adds episodes without recollecting the first. The sources
must agree on everything that fixes the layout and the physics: the scene, the frames per
episode, the image size, the particle count, the action bounds and the recorded scene config;
their collection settings (seed, policy) may differ and are kept per source in
``params["merged_from"]``. The episodes are copied in the order given, with the seeds they were
reset with, so benchmark goals and replays still work on the merged file.

Augmented data sets are refused: their episode pairing (``params["augment"]``) would not
survive the concatenation. Merge the collections first, then ``wmvae augment`` the result.
Re-running an interrupted merge resumes it, as ``collect`` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from wmvae.data.dataset import Dataset, DatasetSpec, open_dataset
from wmvae.data.writer import write_data_set

SHARED_PARAMS = ("scene_config",)
"""Collection parameters that must be equal across the sources (the rest is kept per source)."""


def _layout(ds: Dataset) -> dict[str, Any]:
    """What must match between sources for their episodes to share one file."""
    return {
        "scene": ds.scene,
        "frames": ds.num_frames,
        "image_size": list(ds.image_shape),
        "particles": ds.num_particles,
        "action_low": [float(v) for v in ds.action_low],
        "action_high": [float(v) for v in ds.action_high],
        **{k: ds.params.get(k) for k in SHARED_PARAMS},
    }


def merge_data_sets(sources: Sequence[str | Path], out: str | Path, progress: bool = True) -> Path:
    """Write ``out``: the episodes of every file in ``sources``, in order; see the module docstring."""
    if len(sources) < 2:
        raise ValueError(f"merge needs at least two data sets, got {len(sources)}")
    out = Path(out)
    paths = [Path(p) for p in sources]
    if any(p.resolve() == out.resolve() for p in paths):
        raise ValueError(f"--out {out} is one of the sources; choose another path")
    if len({p.resolve() for p in paths}) < len(paths):
        raise ValueError("a data set is named twice; each source must be another collection")
    datasets: list[Dataset] = []
    try:
        for p in paths:  # opened one by one, so that a bad source closes the ones before it
            datasets.append(open_dataset(p))
        first = _layout(datasets[0])
        for ds in datasets:
            if "augment" in ds.params:
                raise ValueError(f"{ds.path} is augmented ({ds.params['augment'].get('kind')}): merge its source, then augment the result")
            layout = _layout(ds)
            diff = sorted(k for k in first if layout[k] != first[k])
            if diff:
                raise ValueError(f"{ds.path} does not match {datasets[0].path} in: {', '.join(diff)}")
        params: dict[str, Any] = {k: first[k] for k in SHARED_PARAMS if first[k] is not None}
        params["merged_from"] = [
            {
                "source": ds.path.name,
                "source_sha256": ds.content_sha256(),
                "episodes": ds.num_episodes,
                "params": {k: v for k, v in ds.params.items() if k not in SHARED_PARAMS},
            }
            for ds in datasets
        ]
        spec = DatasetSpec(
            scene=first["scene"],
            episodes=sum(ds.num_episodes for ds in datasets),
            frames=first["frames"],
            image_size=tuple(first["image_size"]),
            num_particles=first["particles"],
            action_low=first["action_low"],
            action_high=first["action_high"],
            seeds=[int(s) for ds in datasets for s in ds.seeds],
            params=params,
        )
        origin = [(ds, e) for ds in datasets for e in range(ds.num_episodes)]  # merged index -> (source, episode)

        def episode(index: int) -> tuple:
            ds, e = origin[index]
            return ds.episode_images(e), ds.actions[e], ds.particles[e], int(ds.seeds[e])

        return write_data_set(out, spec, episode, progress=progress)
    finally:
        for ds in datasets:
            ds.close()
