"""The ResNet-18 backbone of the paper's ablation: torchvision's layout, weight sources, frozen
tokens, the fully connected VAE and a world model on top of them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import wmvae.encoders as enc
import wmvae.encoders.weights as weights_mod
from wmvae.checkpoint import load_checkpoint, save_checkpoint
from wmvae.config import EncoderConfig, VAEConfig
from wmvae.encoders.resnet import feature_grid, resnet_state_dict_shapes
from wmvae.models.vae import FCNoveltyVAE, NoveltyVAE, build_vae
from wmvae.presets import world_model_preset
from wmvae.world_model import WorldModel

pytestmark = pytest.mark.unit


def test_state_dict_has_torchvision_resnet18_layout():
    shapes = resnet_state_dict_shapes("resnet18")
    assert len(shapes) == 122  # torchvision's resnet18().state_dict(), num_batches_tracked included
    params = sum(int(np.prod(s)) for k, s in shapes.items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    assert params == 11_689_512  # torchvision's resnet18 parameter count
    assert shapes["conv1.weight"] == (64, 3, 7, 7)
    assert shapes["layer2.0.downsample.0.weight"] == (128, 64, 1, 1)
    assert shapes["layer4.1.bn2.running_var"] == (512,)
    assert shapes["fc.weight"] == (1000, 512)


@pytest.mark.parametrize("size, grid", [(224, 7), (112, 4), (64, 2), (32, 1)])
def test_tokens_are_the_layer4_grid(size, grid):
    assert feature_grid(size) == grid
    model = enc.load("resnet18", weights="random", image_size=size)
    z = model.encode_images(np.zeros((2, 90, 120, 3), np.uint8))
    assert z.shape == (2, grid * grid, 512) and model.num_patches == grid * grid and model.grid == grid
    assert torch.isfinite(z).all()


def test_random_init_is_seeded_labelled_and_frozen():
    a = enc.load("resnet18", weights="random", image_size=64, seed=3)
    b = enc.load("resnet18", weights="random", image_size=64, seed=3)
    c = enc.load("resnet18", weights="random", image_size=64, seed=4)
    assert a.weights_sha256 == b.weights_sha256 != c.weights_sha256
    assert a.is_random and a.weights_source == "random(seed=3)"
    assert not any(p.requires_grad for p in a.parameters())
    a.train()
    assert not a.training  # the batch norms keep their running statistics
    before = a.bn1.running_mean.clone()
    a.encode_images(np.full((2, 64, 64, 3), 200, np.uint8))
    torch.testing.assert_close(a.bn1.running_mean, before)
    with pytest.raises(ValueError, match="layer4"):
        a.set_readout_layers(2)


def test_weights_from_a_file_load_strictly(tmp_path: Path):
    source = enc.load("resnet18", weights="random", image_size=64, seed=5)
    sd = {k: v.clone() for k, v in source.state_dict().items()}
    pth, st = tmp_path / "r18.pth", tmp_path / "r18.safetensors"
    torch.save(sd, pth)
    save_file(sd, str(st))
    images = np.random.default_rng(0).integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
    for path in (pth, st):
        loaded = enc.load("resnet18", weights=str(path), image_size=64)
        assert not loaded.is_random and loaded.weights_source == str(path.resolve())
        assert loaded.weights_sha256 == source.weights_sha256
        torch.testing.assert_close(loaded.encode_images(images), source.encode_images(images))
    tiny = enc.load("dinov2_tiny", weights="random", image_size=56)
    torch.save(tiny.state_dict(), tmp_path / "tiny.pth")
    with pytest.raises(enc.EncoderWeightsMismatch, match="resnet18"):
        enc.load("resnet18", weights=str(tmp_path / "tiny.pth"))
    with pytest.raises(enc.EncoderWeightsNotFound, match="not found"):
        enc.load("resnet18", weights=str(tmp_path / "missing.pth"))


def test_official_weights_come_from_the_hub_cache_or_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    tried = []

    def offline(url: str, dst: Path) -> None:
        tried.append(url)
        raise OSError("network disabled in tests")

    monkeypatch.setattr(weights_mod, "_download", offline)
    with pytest.raises(enc.EncoderWeightsNotFound) as info:
        enc.load("resnet18", weights="official", image_size=64)
    assert "resnet18-f37072fd.pth" in str(info.value) and "random" in str(info.value)
    assert tried == ["https://download.pytorch.org/models/resnet18-f37072fd.pth"]
    # With torchvision's checkpoint in the hub cache, it loads from there.
    cache = tmp_path / "torch_home" / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    cache.parent.mkdir(parents=True)
    torch.save(enc.load("resnet18", weights="random", image_size=64, seed=9).state_dict(), cache)
    model = enc.load("resnet18", weights="official", image_size=64)
    assert model.weights_source.startswith("torch hub cache") and not model.is_random


def test_encoder_config_rules_for_resnet():
    EncoderConfig(name="resnet18", image_size=112)  # not a multiple of 14 is fine here
    with pytest.raises(ValueError, match=">= 32"):
        EncoderConfig(name="resnet18", image_size=16)
    with pytest.raises(ValueError, match="layer4"):
        EncoderConfig(name="resnet18", image_size=112, layers=2)
    with pytest.raises(ValueError, match="kind"):
        VAEConfig(kind="dense")


def test_fully_connected_vae_scores_and_trains():
    cfg = VAEConfig(kind="fc", hidden_channels=[64, 16], latent_channels=8, beta=1e-4)
    vae = build_vae((4, 12), cfg)
    assert isinstance(vae, FCNoveltyVAE) and isinstance(build_vae((4, 12), VAEConfig(hidden_channels=[8], latent_channels=2)), NoveltyVAE)
    z = torch.randn(64, 4, 12)
    vae.set_input_stats(z)
    assert vae.score(z).shape == (64,) and vae.score(z.reshape(8, 8, 4, 12)).shape == (8, 8)
    # Linear layers counted: 2 FLOPs per MAC of encoder, both heads and decoder.
    macs = 48 * 64 + 64 * 16 + 2 * 16 * 8 + 8 * 16 + 16 * 64 + 64 * 48
    assert vae.flops_per_score() == 2 * macs
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    with torch.no_grad():
        first = float(vae.loss(z)["recon"])
    for _ in range(150):
        opt.zero_grad()
        vae.loss(z)["loss"].backward()
        opt.step()
    with torch.no_grad():
        assert float(vae.loss(z)["recon"]) < 0.5 * first


def test_cpu_resnet_world_model_round_trips_through_a_checkpoint(tmp_path: Path):
    cfg = world_model_preset("cpu-resnet", encoder_weights="random")
    cfg.encoder.image_size = 64  # a 2 x 2 grid keeps the test fast; the preset reads 112 px
    model = WorldModel.build(cfg).eval()
    assert isinstance(model.vae, FCNoveltyVAE) and tuple(cfg.latent_shape) == (4, 512)
    save_checkpoint(model, tmp_path / "run")
    loaded = load_checkpoint(tmp_path / "run")
    assert loaded.config.encoder.name == "resnet18" and loaded.encoder_random_init
    images = np.random.default_rng(1).integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
    with torch.no_grad():
        z = model.encode(images)
        torch.testing.assert_close(loaded.encode(images), z)
        a = torch.randn(2, 3, cfg.step_action_dim)
        torch.testing.assert_close(loaded.rollout(z[:, None], a), model.rollout(z[:, None], a))
        torch.testing.assert_close(loaded.novelty(z), model.novelty(z))
        assert loaded.decoder(z).shape == (2, 3, 64, 64)
