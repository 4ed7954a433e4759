"""``wmvae data merge``: collections of one scene concatenated, mismatches refused, resumable."""

import numpy as np
import pytest

from wmvae.data import DatasetWriter, open_dataset
from wmvae.data.cli import main as data_main
from wmvae.data.merge import merge_data_sets

from tests.data.test_dataset import E, episode, spec

pytestmark = pytest.mark.unit


def _collection(path, offset: int, **overrides):
    """A complete data set whose episode i holds ``episode(offset + i)``."""
    s = spec(seeds=[1000 + offset + i for i in range(E)], params={"scene_config": {"n": 1}, "seed": offset}, **overrides)
    with DatasetWriter(path, s) as w:
        for i in w.pending:
            w.write_episode(i, *episode(offset + i))
        return w.finalize()


def test_merge_concatenates_episodes_and_seeds(tmp_path):
    a = _collection(tmp_path / "a.h5", 0)
    b = _collection(tmp_path / "b.h5", 10)
    out = merge_data_sets([a, b], tmp_path / "ab.h5", progress=False)
    with open_dataset(out) as ds, open_dataset(a) as da, open_dataset(b) as db:
        assert ds.num_episodes == 2 * E
        assert ds.seeds.tolist() == da.seeds.tolist() + db.seeds.tolist()
        for i, (src, e) in enumerate([(da, e) for e in range(E)] + [(db, e) for e in range(E)]):
            np.testing.assert_array_equal(ds.episode_images(i), src.episode_images(e))
            np.testing.assert_array_equal(ds.actions[i], src.actions[e])
            np.testing.assert_array_equal(ds.particles[i], src.particles[e])
        assert ds.params["scene_config"] == {"n": 1}
        merged = ds.params["merged_from"]
        assert [m["source"] for m in merged] == ["a.h5", "b.h5"]
        assert [m["params"]["seed"] for m in merged] == [0, 10]
        assert merged[1]["source_sha256"] == db.content_sha256()
    # Re-running finds it complete and writes nothing.
    assert merge_data_sets([a, b], out, progress=False) == out


def test_merge_resumes_an_interrupted_merge(tmp_path, monkeypatch):
    a = _collection(tmp_path / "a.h5", 0)
    b = _collection(tmp_path / "b.h5", 10)
    full = merge_data_sets([a, b], tmp_path / "full.h5", progress=False)
    # Interrupt a second merge after its first episodes: the partial file keeps them.
    calls = {"n": 0}
    real_write = DatasetWriter.write_episode

    def failing_write(self, index, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 2:
            raise KeyboardInterrupt
        return real_write(self, index, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(DatasetWriter, "write_episode", failing_write)
        with pytest.raises(KeyboardInterrupt):
            merge_data_sets([a, b], tmp_path / "ab.h5", progress=False)
    assert (tmp_path / "ab.h5.partial").exists() and not (tmp_path / "ab.h5").exists()
    out = merge_data_sets([a, b], tmp_path / "ab.h5", progress=False)
    with open_dataset(out) as ds, open_dataset(full) as df:
        assert ds.content_sha256() == df.content_sha256()


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(frames=5), "frames"),
        (dict(image_size=(8, 8)), "image_size"),
        (dict(action_high=[2, 2, 2, 2]), "action_high"),
        (dict(scene="other"), "scene"),
    ],
)
def test_merge_refuses_mismatched_sources(tmp_path, overrides, field):
    a = _collection(tmp_path / "a.h5", 0)
    s = spec(params={"scene_config": {"n": 1}}, **overrides)
    t = s.frames
    rng = np.random.default_rng(0)
    with DatasetWriter(tmp_path / "b.h5", s) as w:
        for i in w.pending:
            w.write_episode(
                i,
                rng.integers(0, 256, size=(t, *s.image_size, 3), dtype=np.uint8),
                rng.uniform(-1, 1, size=(t - 1, 4)).astype(np.float32),
                rng.normal(size=(t, s.num_particles, 3)).astype(np.float32),
            )
        b = w.finalize()
    with pytest.raises(ValueError, match=field):
        merge_data_sets([a, b], tmp_path / "ab.h5", progress=False)
    assert not (tmp_path / "ab.h5").exists() and not (tmp_path / "ab.h5.partial").exists()


def test_merge_refuses_other_scene_config_augmented_and_bad_arguments(tmp_path):
    a = _collection(tmp_path / "a.h5", 0)
    with DatasetWriter(tmp_path / "c.h5", spec(params={"scene_config": {"n": 2}})) as w:
        for i in w.pending:
            w.write_episode(i, *episode(i))
        c = w.finalize()
    with pytest.raises(ValueError, match="scene_config"):
        merge_data_sets([a, c], tmp_path / "ac.h5", progress=False)
    with DatasetWriter(tmp_path / "m.h5", spec(params={"scene_config": {"n": 1}, "augment": {"kind": "mirror_x"}})) as w:
        for i in w.pending:
            w.write_episode(i, *episode(i))
        m = w.finalize()
    with pytest.raises(ValueError, match="augmented"):
        merge_data_sets([a, m], tmp_path / "am.h5", progress=False)
    with pytest.raises(ValueError, match="at least two"):
        merge_data_sets([a], tmp_path / "x.h5", progress=False)
    with pytest.raises(ValueError, match="named twice"):
        merge_data_sets([a, a], tmp_path / "x.h5", progress=False)
    with pytest.raises(ValueError, match="one of the sources"):
        merge_data_sets([a, c], a, progress=False)


def test_data_merge_cli(tmp_path, capsys):
    a = _collection(tmp_path / "a.h5", 0)
    b = _collection(tmp_path / "b.h5", 10)
    assert data_main(["merge", str(a), str(b), "--out", str(tmp_path / "ab.h5"), "--no-progress"]) == 0
    assert f"{2 * E} episodes" in capsys.readouterr().out
    assert data_main(["merge", str(a), str(tmp_path / "missing.h5"), "--out", str(tmp_path / "x.h5"), "--no-progress"]) == 1
    assert "missing.h5 does not exist" in capsys.readouterr().err
