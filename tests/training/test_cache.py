import numpy as np
import pytest
import torch

from wmvae import encoders
from wmvae.training import cache as cache_mod
from wmvae.training.cache import LatentCache, cache_key, cached_latents, default_cache_dir

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def encoder():
    return encoders.load("dinov2_tiny", weights="random", image_size=56)


def _images(e=2, t=3):
    return np.random.default_rng(0).integers(0, 256, (e, t, 40, 40, 3), dtype=np.uint8)


def test_key_depends_on_every_identity_field():
    base = ("d" * 64, "dinov2_vits14", "w" * 64, 112, "float32")
    keys = {cache_key(*base)}
    for i, other in enumerate(("e" * 64, "dinov2_vitb14", "x" * 64, 224, "bfloat16")):
        changed = list(base)
        changed[i] = other
        keys.add(cache_key(*changed))
    assert len(keys) == 6


def test_default_dir_follows_env(monkeypatch, tmp_path):
    monkeypatch.setenv("WMVAE_CACHE", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("WMVAE_CACHE")
    assert default_cache_dir().parts[-3:] == (".cache", "wmvae", "latents")


def test_second_call_reuses_the_cache_without_encoding(encoder, tmp_path, monkeypatch):
    images = _images()
    first, info = cached_latents(encoder, images, data_sha256="abc", cache_dir=tmp_path, precision="float32", batch_size=4)
    assert not info.hit and first.shape == (2, 3, encoder.num_patches, encoder.embed_dim)
    assert list(tmp_path.glob("*.tmp")) == []  # written atomically
    expected = encoder.encode_images(images[1]).float()
    torch.testing.assert_close(first[1], expected)

    def boom(*args, **kwargs):
        raise AssertionError("the encoder must not run on a cache hit")

    monkeypatch.setattr(encoder, "encode_images", boom)
    again, info2 = cached_latents(encoder, images, data_sha256="abc", cache_dir=tmp_path, precision="auto", batch_size=4)
    assert info2.hit and torch.equal(again, first)


def test_bfloat16_is_checked_against_float32(encoder, tmp_path, monkeypatch):
    images = _images()
    if not cache_mod.cpu_has_bf16():
        with pytest.raises(ValueError, match="bfloat16"):
            cached_latents(encoder, images, data_sha256="x", cache_dir=tmp_path, precision="bfloat16", batch_size=4)
        return
    latents, info = cached_latents(encoder, images, data_sha256="x", cache_dir=tmp_path, precision="auto", batch_size=4)
    assert info.precision == "bfloat16" and info.bf16_relative_error < cache_mod.BF16_TOLERANCE
    ref = encoder.encode_images(images.reshape(-1, 40, 40, 3)).float().reshape(latents.shape)
    assert float((latents - ref).norm() / ref.norm()) < cache_mod.BF16_TOLERANCE
    # A check that fails falls back to float32.
    monkeypatch.setattr(cache_mod, "BF16_TOLERANCE", 0.0)
    _, info2 = cached_latents(encoder, images, data_sha256="y", cache_dir=tmp_path, precision="auto", batch_size=4)
    assert info2.precision == "float32"


def test_damaged_entry_is_rebuilt(encoder, tmp_path):
    images = _images()
    _, info = cached_latents(encoder, images, data_sha256="abc", cache_dir=tmp_path, precision="float32", batch_size=4)
    LatentCache(tmp_path).path(info.key).write_bytes(b"not a safetensors file")
    latents, info2 = cached_latents(encoder, images, data_sha256="abc", cache_dir=tmp_path, precision="float32", batch_size=4)
    assert not info2.hit and latents.shape[:2] == (2, 3)


def test_a_new_data_set_encodes_only_the_episodes_no_entry_holds(encoder, tmp_path, monkeypatch):
    images = _images(e=3)
    first, _ = cached_latents(encoder, images, data_sha256="collection", cache_dir=tmp_path, precision="float32", batch_size=4)
    # A merge of that collection with one new episode, in another order: one episode to encode.
    new = np.random.default_rng(1).integers(0, 256, (1, 3, 40, 40, 3), dtype=np.uint8)
    merged = np.concatenate([images[[2, 0]], new, images[[1]]])
    encoded: list[int] = []
    real = encoder.encode_images

    def counting(frames, **kwargs):
        encoded.append(len(frames))
        return real(frames, **kwargs)

    monkeypatch.setattr(encoder, "encode_images", counting)
    latents, info = cached_latents(encoder, merged, data_sha256="merged", cache_dir=tmp_path, precision="float32", batch_size=4)
    assert not info.hit and info.reused_episodes == 3 and encoded == [3]
    for row, source in ((0, 2), (1, 0), (3, 1)):
        assert torch.equal(latents[row], first[source])
    torch.testing.assert_close(latents[2], real(new[0]).float())
    # The merged entry records its episodes too: a later data set reuses from it as well.
    again, info2 = cached_latents(encoder, merged[[2]], data_sha256="only-new", cache_dir=tmp_path, precision="float32", batch_size=4)
    assert info2.reused_episodes == 1 and encoded == [3] and torch.equal(again[0], latents[2])
