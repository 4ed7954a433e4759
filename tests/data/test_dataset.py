"""The HDF5 schema: writer, reader, atomicity, resume and the reader's errors (no simulator)."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from wmvae.data import (
    SCHEMA_VERSION,
    DatasetError,
    DatasetMismatchError,
    DatasetSpec,
    DatasetWriter,
    open_dataset,
)
from wmvae.data.cli import main as data_main

pytestmark = pytest.mark.unit

E, T, H, W, P = 3, 4, 16, 12, 5


def spec(**overrides) -> DatasetSpec:
    kw = dict(
        scene="test",
        episodes=E,
        frames=T,
        image_size=(H, W),
        num_particles=P,
        action_low=[-1, -1, -1, -1],
        action_high=[1, 1, 1, 1],
        seeds=list(range(100, 100 + E)),
        params={"k": 1},
    )
    kw.update(overrides)
    return DatasetSpec(**kw)


def episode(i: int):
    rng = np.random.default_rng(i)
    return (
        rng.integers(0, 256, size=(T, H, W, 3), dtype=np.uint8),
        rng.uniform(-1, 1, size=(T - 1, 4)).astype(np.float32),
        rng.normal(size=(T, P, 3)).astype(np.float32),
    )


def write_all(path, s=None, compression="gzip"):
    with DatasetWriter(path, s or spec(), compression=compression) as w:
        for i in w.pending:
            w.write_episode(i, *episode(i))
        return w.finalize()


def test_round_trip(tmp_path):
    path = write_all(tmp_path / "d.h5")
    assert path == tmp_path / "d.h5" and not (tmp_path / "d.h5.partial").exists()
    with open_dataset(path) as ds:
        assert (ds.scene, ds.num_episodes, ds.num_frames, ds.image_shape, ds.num_particles) == ("test", E, T, (H, W), P)
        assert ds.schema_version == SCHEMA_VERSION and len(ds) == E
        assert ds.params == {"k": 1}
        np.testing.assert_array_equal(ds.seeds, [100, 101, 102])
        np.testing.assert_array_equal(ds.action_low, [-1] * 4)
        for i in range(E):
            img, act, par = episode(i)
            np.testing.assert_array_equal(ds.episode_images(i), img)
            np.testing.assert_array_equal(ds.actions[i], act)
            np.testing.assert_array_equal(ds.particles[i], par)
            np.testing.assert_array_equal(ds.frame(i, -1), img[-1])
        assert ds.images().shape == (E, T, H, W, 3)
        assert [x[0].shape for x in ds.iter_episodes()] == [(T, H, W, 3)] * E
        with pytest.raises(IndexError):
            ds.frame(0, T)
        with pytest.raises(IndexError):
            ds.episode_images(E)
        with h5py.File(path, "r") as f:
            assert f["images"].chunks == (1, 1, H, W, 3) and f["images"].compression == "gzip"


def test_content_sha256(tmp_path):
    a = write_all(tmp_path / "a.h5")
    b = write_all(tmp_path / "b.h5", compression="lzf")  # same arrays, other compression
    with open_dataset(a) as da, open_dataset(b) as db:
        assert len(da.content_sha256()) == 64
        assert da.content_sha256() == db.content_sha256()
    with h5py.File(b, "r+") as f:
        f["particles"][0, 0, 0, 0] += 1.0
    with open_dataset(b) as db:
        assert db.content_sha256() != open_dataset(a).content_sha256()


def test_interrupted_write_is_not_a_dataset_and_resumes(tmp_path):
    path = tmp_path / "d.h5"
    w = DatasetWriter(path, spec())
    w.write_episode(1, *episode(1))
    w.close()  # as an interruption would leave it
    assert not path.exists() and (tmp_path / "d.h5.partial").exists()
    with pytest.raises(DatasetError, match="does not exist.*interrupted"):
        open_dataset(path)
    with pytest.raises(DatasetError, match="incomplete"):
        open_dataset(tmp_path / "d.h5.partial")
    with DatasetWriter(path, spec()) as w2:
        assert w2.pending == [0, 2]
        with pytest.raises(RuntimeError, match="not written"):
            w2.finalize()
        for i in w2.pending:
            w2.write_episode(i, *episode(i))
        w2.finalize()
    with open_dataset(path) as ds, open_dataset(write_all(tmp_path / "ref.h5")) as ref:
        assert ds.content_sha256() == ref.content_sha256()


def test_mismatching_spec_is_refused(tmp_path):
    path = tmp_path / "d.h5"
    w = DatasetWriter(path, spec())
    w.write_episode(0, *episode(0))
    w.close()
    with pytest.raises(DatasetMismatchError, match="frames"):
        DatasetWriter(path, spec(frames=5))
    with pytest.raises(DatasetMismatchError, match="scene"):
        DatasetWriter(path, spec(scene="other"))
    os.remove(tmp_path / "d.h5.partial")
    write_all(path)
    assert DatasetWriter(path, spec()).finished  # complete and equal: nothing to do
    with pytest.raises(DatasetMismatchError, match="image_size"):
        DatasetWriter(path, spec(image_size=(8, 8)))


def test_write_episode_checks_shapes(tmp_path):
    with DatasetWriter(tmp_path / "d.h5", spec()) as w:
        img, act, par = episode(0)
        with pytest.raises(ValueError, match="images must have shape"):
            w.write_episode(0, img[:, :8], act, par)
        with pytest.raises(IndexError):
            w.write_episode(E, img, act, par)


def test_unreadable_partial_starts_over(tmp_path):
    path = tmp_path / "d.h5"
    (tmp_path / "d.h5.partial").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    with DatasetWriter(path, spec()) as w:
        assert "starting over" in w.discarded_partial
        assert w.pending == [0, 1, 2]


KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    sys.path[:0] = [sys.argv[2]]
    from test_dataset import spec, episode
    from wmvae.data import DatasetWriter
    w = DatasetWriter(sys.argv[1], spec())
    for i in w.pending:
        w.write_episode(i, *episode(i))
        print("wrote", i, flush=True)
        time.sleep(30)
    """
)


def test_killed_writer_resumes(tmp_path):
    """SIGKILL after the first episode: the partial file resumes with that episode kept."""
    path = tmp_path / "d.h5"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(path), os.path.dirname(__file__)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "wrote 0"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not path.exists()
    with DatasetWriter(path, spec()) as w:
        assert w.pending == [1, 2]
        for i in w.pending:
            w.write_episode(i, *episode(i))
        w.finalize()
    with open_dataset(path) as ds:
        np.testing.assert_array_equal(ds.episode_images(0), episode(0)[0])


def _rewrite(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda f: f.attrs.__setitem__("schema_version", 99), "schema version 99"),
        (lambda f: f.attrs.__delitem__("schema_version"), "no schema_version"),
        (lambda f: f.attrs.__setitem__("complete", False), "incomplete"),
        (lambda f: f.__delitem__("particles"), "lacks particles"),
        (lambda f: f.attrs.__delitem__("seeds"), "lacks seeds"),
        (lambda f: (f.__delitem__("actions"), f.create_dataset("actions", data=np.zeros((E, T, 4), np.float32))), "actions must be"),
        (lambda f: (f.__delitem__("particles"), f.create_dataset("particles", data=np.zeros((E, T + 1, P, 3), np.float32))), "particles must be"),
        (lambda f: f.attrs.__setitem__("action_low", np.zeros(3, np.float32)), "action_low"),
        (lambda f: f.attrs.__setitem__("params", "{not json"), "params is not valid JSON"),
        (lambda f: f["done"].__setitem__(1, 0), "not every episode"),
    ],
)
def test_reader_rejects_malformed(tmp_path, damage, message):
    path = write_all(tmp_path / "d.h5")
    _rewrite(path, damage)
    with pytest.raises(DatasetError, match=message):
        open_dataset(path)


def test_reader_rejects_missing_and_truncated(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "none.h5")
    path = write_all(tmp_path / "d.h5")
    data = path.read_bytes()
    (tmp_path / "t.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated"):
        open_dataset(tmp_path / "t.h5")
    (tmp_path / "x.h5").write_text("not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        open_dataset(tmp_path / "x.h5")


def test_data_info_cli(tmp_path, capsys):
    path = write_all(tmp_path / "d.h5")
    assert data_main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "3 x 4 frames" in out and "content sha256" in out and "valid          yes" in out
    assert data_main(["info", str(path), "--json", "--no-hash"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == E and report["valid"] and "content_sha256" not in report
    assert data_main(["info", str(tmp_path / "none.h5")]) == 1
    assert "does not exist" in capsys.readouterr().err
    _rewrite(path, lambda f: f["actions"].__setitem__((0, 0, 0), 5.0))
    assert data_main(["info", str(path)]) == 1
    assert "outside" in capsys.readouterr().out


def test_partial_held_by_another_writer_is_not_touched(tmp_path):
    path = tmp_path / "d.h5"
    holder = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(path), os.path.dirname(__file__)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "wrote 0"
        with pytest.raises(DatasetError, match="another process"):
            DatasetWriter(path, spec())
        assert (tmp_path / "d.h5.partial").exists()
    finally:
        holder.kill()
        holder.wait()


def test_writer_creates_the_output_folder(tmp_path):
    path = write_all(tmp_path / "new" / "folder" / "d.h5")
    with open_dataset(path) as ds:
        assert ds.num_episodes == E
