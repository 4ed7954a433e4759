"""Weight sources (file, torch hub cache, download), their errors, and the weights hash."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

import wmvae.encoders as enc
import wmvae.encoders.weights as weights_mod


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str]]:
    """Make every download fail (and record it), so no test touches the network."""
    calls: list[tuple[str, str]] = []

    def fail(url: str, dst: Path) -> None:
        calls.append((url, str(dst)))
        raise OSError("network disabled in tests")

    monkeypatch.setattr(weights_mod, "_download", fail)
    return calls


@pytest.fixture
def torch_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    return tmp_path / "torch_home"


def test_file_round_trip_pth_and_safetensors(tmp_path: Path, official_state_dict) -> None:
    sd = official_state_dict("dinov2_tiny", seed=7)
    pth, st = tmp_path / "tiny.pth", tmp_path / "tiny.safetensors"
    torch.save(sd, pth)
    save_file(sd, str(st))
    a = enc.load("dinov2_tiny", weights=str(pth), image_size=56)
    b = enc.load("dinov2_tiny", weights=st, image_size=56)
    for model, path in ((a, pth), (b, st)):
        assert not model.is_random and model.weights_source == str(path.resolve())
        assert model.weights_sha256 == enc.state_dict_sha256(sd)
        assert set(model.state_dict()) == set(sd)
        assert all(torch.equal(model.state_dict()[k], sd[k]) for k in sd)
        assert not model.training and not any(p.requires_grad for p in model.parameters())
    x = torch.randn(2, 3, 56, 56)
    strict = enc.DinoV2Encoder(enc.get_arch("dinov2_tiny"))
    strict.load_state_dict(sd, strict=True)
    torch.testing.assert_close(a.patch_tokens(x), strict.patch_tokens(x), atol=0, rtol=0)
    torch.testing.assert_close(b.patch_tokens(x), strict.patch_tokens(x), atol=0, rtol=0)


def test_torch_hub_cache_is_used(torch_home: Path, no_network, official_state_dict) -> None:
    sd = official_state_dict("dinov2_vits14", seed=8)
    cached = torch_home / "hub" / "checkpoints" / "dinov2_vits14_pretrain.pth"
    cached.parent.mkdir(parents=True)
    torch.save(sd, cached)
    assert enc.hub_cache_path(enc.get_arch("dinov2_vits14")) == cached
    model = enc.load("dinov2_vits14", image_size=28)
    assert no_network == []
    assert model.weights_source == f"torch hub cache: {cached}"
    assert model.weights_sha256 == enc.state_dict_sha256(sd) and not model.is_random
    assert all(torch.equal(model.state_dict()[k], sd[k]) for k in ("pos_embed", "blocks.11.mlp.fc2.weight", "norm.bias"))
    assert model.patch_tokens(torch.zeros(1, 3, 28, 28)).shape == (1, 4, 384)


def test_download_goes_into_the_hub_cache(torch_home: Path, monkeypatch: pytest.MonkeyPatch, official_state_dict) -> None:
    sd = official_state_dict("dinov2_vits14_reg4", seed=9)
    seen: list[str] = []

    def fake_download(url: str, dst: Path) -> None:
        seen.append(url)
        dst.parent.mkdir(parents=True, exist_ok=True)
        torch.save(sd, dst)

    monkeypatch.setattr(weights_mod, "_download", fake_download)
    model = enc.load("dinov2_vits14_reg4", image_size=28)
    url = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_reg4_pretrain.pth"
    assert seen == [url] and model.weights_source == f"download: {url}"
    assert (torch_home / "hub" / "checkpoints" / "dinov2_vits14_reg4_pretrain.pth").is_file()
    assert model.weights_sha256 == enc.state_dict_sha256(sd)


def test_no_source_error_names_all_three_places(torch_home: Path, no_network) -> None:
    with pytest.raises(enc.EncoderWeightsNotFound) as info:
        enc.load("dinov2_vitb14")
    msg = str(info.value)
    assert isinstance(info.value, FileNotFoundError)
    assert "explicit weights file" in msg
    assert str(torch_home / "hub" / "checkpoints" / "dinov2_vitb14_pretrain.pth") in msg
    assert "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth" in msg
    assert "network disabled in tests" in msg and "weights='random'" in msg
    assert len(no_network) == 1


def test_tiny_has_no_official_weights(no_network) -> None:
    with pytest.raises(enc.EncoderWeightsNotFound, match="no official weights.*random"):
        enc.load("dinov2_tiny", weights="official")
    assert no_network == []


def test_missing_explicit_path(tmp_path: Path, no_network) -> None:
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="weights file not found.*nope.pth"):
        enc.load("dinov2_tiny", weights=missing)
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        enc.load("dinov2_vits14", weights="ofical")  # a typo is read as a path, and reported
    assert no_network == []


def test_mismatching_file_names_the_keys(tmp_path: Path, official_state_dict) -> None:
    sd = official_state_dict("dinov2_tiny", seed=10)
    del sd["blocks.1.ls2.gamma"]
    sd["extra.weight"] = torch.zeros(3)
    sd["pos_embed"] = torch.zeros(1, 257, 32)
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(enc.EncoderWeightsMismatch) as info:
        enc.load("dinov2_tiny", weights=path)
    msg = str(info.value)
    assert "blocks.1.ls2.gamma" in msg and "extra.weight" in msg and "pos_embed" in msg and "(1, 1370, 32)" in msg
    torch.save(official_state_dict("dinov2_tiny"), path)
    with pytest.raises(ValueError, match="do not fit dinov2_vits14.*looks like dinov2_tiny"):
        enc.load("dinov2_vits14", weights=path)  # wrong architecture for the file


def test_non_state_dict_file(tmp_path: Path) -> None:
    path = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], path)
    with pytest.raises(ValueError, match="expected a state dict"):
        enc.load("dinov2_tiny", weights=path)


def test_random_is_deterministic_and_warns(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="wmvae.encoders"):
        a = enc.load("dinov2_tiny", weights="random", seed=3)
    assert any("NOT a pretrained DINOv2" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    b = enc.load("dinov2_tiny", weights="random", seed=3)
    c = enc.load("dinov2_tiny", weights="random", seed=4)
    assert a.is_random and a.weights_source == "random(seed=3)"
    assert a.weights_sha256 == b.weights_sha256 == enc.state_dict_sha256(a.state_dict())
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    assert c.weights_sha256 != a.weights_sha256
    # Random init must not disturb (or depend on) the global RNG.
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    d = enc.load("dinov2_tiny", weights="random", seed=3)
    assert torch.equal(torch.rand(1), before) and d.weights_sha256 == a.weights_sha256


def test_random_init_follows_official_scheme() -> None:
    sd = enc.load("dinov2_tiny", weights="random", seed=0).state_dict()
    assert torch.all(sd["blocks.0.ls1.gamma"] == 1.0) and torch.all(sd["mask_token"] == 0)
    assert torch.all(sd["blocks.0.attn.qkv.bias"] == 0) and torch.all(sd["norm.weight"] == 1)
    assert sd["cls_token"].abs().max() < 1e-4 and 0.01 < sd["pos_embed"].std() < 0.03
    assert 0.015 < sd["blocks.0.mlp.fc1.weight"].std() < 0.025


def test_state_dict_sha256_properties(official_state_dict) -> None:
    sd = official_state_dict("dinov2_tiny", seed=11)
    h = enc.state_dict_sha256(sd)
    assert len(h) == 64 and h == enc.state_dict_sha256(dict(reversed(list(sd.items()))))
    assert enc.state_dict_sha256({k: v.clone() for k, v in sd.items()}) == h
    changed = dict(sd)
    changed["norm.bias"] = sd["norm.bias"].clone()
    changed["norm.bias"][0] += 1e-3
    assert enc.state_dict_sha256(changed) != h
    renamed = {("x." + k if k == "norm.bias" else k): v for k, v in sd.items()}
    assert enc.state_dict_sha256(renamed) != h
    reshaped = dict(sd)
    reshaped["norm.bias"] = sd["norm.bias"].reshape(1, -1)
    assert enc.state_dict_sha256(reshaped) != h
    half = {k: v.half() for k, v in sd.items()}
    assert enc.state_dict_sha256(half) == enc.state_dict_sha256({k: v.float() for k, v in half.items()})
    with pytest.raises(ValueError, match="meta"):
        enc.state_dict_sha256({"a": torch.empty(2, device="meta")})
