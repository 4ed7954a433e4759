"""The encoder's public surface: shapes, freezing, the uint8 entry point and input validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import wmvae.encoders as enc


def _images(b: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(b, h, w, 3), dtype=np.uint8)


def test_attributes(tiny: enc.DinoV2Encoder) -> None:
    assert tiny.name == "dinov2_tiny" and tiny.embed_dim == 32 and tiny.patch_size == 14
    assert tiny.image_size == 56 and tiny.grid == 4 and tiny.num_patches == 16
    assert tiny.is_random and tiny.weights_source == "random(seed=0)" and len(tiny.weights_sha256) == 64
    big = enc.build_encoder("dinov2_vitb14_reg4", image_size=196, device="meta")
    assert (big.grid, big.num_patches, big.embed_dim, big.num_register_tokens) == (14, 196, 768, 4)


def test_frozen_and_eval(tiny: enc.DinoV2Encoder) -> None:
    assert not tiny.training and not any(p.requires_grad for p in tiny.parameters())
    tiny.train()
    assert not tiny.training and not any(m.training for m in tiny.modules())
    # Frozen weights, but gradients still reach the input (e.g. for attribution).
    x = torch.randn(1, 3, 28, 28, requires_grad=True)
    tokens = tiny.patch_tokens(x)
    # A weighted sum: the plain sum (or the squared norm) of LayerNorm outputs with a unit scale
    # is constant in the input, so its gradient is zero up to rounding.
    weights = torch.randn(tokens.shape, generator=torch.Generator().manual_seed(0))
    (tokens * weights).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in tiny.parameters())


def test_forward_features_shapes(tiny: enc.DinoV2Encoder) -> None:
    out = tiny.forward_features(torch.randn(3, 3, 56, 84))
    assert out["x_norm_clstoken"].shape == (3, 32)
    assert out["x_norm_regtokens"].shape == (3, 0, 32)
    assert out["x_norm_patchtokens"].shape == (3, 4 * 6, 32)
    assert out["x_prenorm"].shape == (3, 1 + 24, 32)
    assert torch.equal(tiny(torch.ones(1, 3, 56, 56)), tiny.patch_tokens(torch.ones(1, 3, 56, 56)))
    reg = enc.build_encoder("dinov2_vits14_reg4", image_size=28)
    out = reg.forward_features(torch.randn(1, 3, 28, 28))
    assert out["x_norm_regtokens"].shape == (1, 4, 384) and out["x_norm_patchtokens"].shape == (1, 4, 384)
    assert out["x_prenorm"].shape == (1, 1 + 4 + 4, 384)


def test_patch_tokens_batching_and_dtype(tiny: enc.DinoV2Encoder) -> None:
    x = torch.randn(5, 3, 56, 56)
    full = tiny.patch_tokens(x)
    torch.testing.assert_close(tiny.patch_tokens(x, batch_size=2), full, atol=1e-6, rtol=0)
    wide = enc.load("dinov2_tiny", weights="random", image_size=56, dtype=torch.float64)
    assert wide.dtype == torch.float64 and wide.patch_tokens(x).dtype == torch.float64
    torch.testing.assert_close(wide.patch_tokens(x).float(), full, atol=1e-4, rtol=0)
    assert wide.encode_images(_images(1, 56, 56)).dtype == torch.float32


def test_masks_replace_patches_with_mask_token(tiny: enc.DinoV2Encoder) -> None:
    masks = torch.ones(2, 16, dtype=torch.bool)
    a = tiny.forward_features(torch.randn(2, 3, 56, 56), masks=masks)["x_norm_patchtokens"]
    b = tiny.forward_features(torch.randn(2, 3, 56, 56), masks=masks)["x_norm_patchtokens"]
    torch.testing.assert_close(a, b)


def test_encode_images_equals_manual_preprocessing(tiny: enc.DinoV2Encoder) -> None:
    imgs = _images(5, 70, 70)
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(56, 56), mode="bilinear", antialias=True, align_corners=False)
    x = (x / 255.0 - 0.5) / 0.5
    want = tiny.patch_tokens(x)
    got = tiny.encode_images(imgs)
    assert got.shape == (5, 16, 32) and got.dtype == torch.float32
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    torch.testing.assert_close(tiny.encode_images(torch.from_numpy(imgs), batch_size=2), want, atol=1e-5, rtol=0)


def test_encode_images_at_native_size_skips_resize(tiny: enc.DinoV2Encoder) -> None:
    imgs = _images(2, 56, 56, seed=1)
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    torch.testing.assert_close(tiny.encode_images(imgs), tiny.patch_tokens(x), atol=1e-5, rtol=0)


def test_encode_images_non_square_centre_crops(tiny: enc.DinoV2Encoder) -> None:
    imgs = _images(2, 60, 90, seed=2)
    crop = np.ascontiguousarray(imgs[:, :, 15:75])
    torch.testing.assert_close(tiny.encode_images(imgs), tiny.encode_images(crop), atol=0, rtol=0)


def test_encode_images_empty_batch(tiny: enc.DinoV2Encoder) -> None:
    assert tiny.encode_images(np.zeros((0, 64, 64, 3), np.uint8)).shape == (0, 16, 32)


@pytest.mark.parametrize(
    "images,match",
    [
        (np.zeros((1, 56, 56, 3), np.float32), "uint8"),
        (torch.zeros(1, 56, 56, 3), "uint8"),
        (np.zeros((56, 56, 3), np.uint8), "rank 4.*images\\[None\\]"),
        (np.zeros((1, 1, 56, 56, 3), np.uint8), "rank 4"),
        (np.zeros((1, 56, 56, 4), np.uint8), "3 channels"),
        (np.zeros((1, 3, 56, 56), np.uint8), "3 channels last"),
        (np.zeros((1, 0, 56, 3), np.uint8), "positive height"),
        ([[1, 2, 3]], "numpy array or tensor"),
    ],
)
def test_encode_images_rejects_bad_input(tiny: enc.DinoV2Encoder, images, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        tiny.encode_images(images)


@pytest.mark.parametrize(
    "x,match",
    [
        (torch.zeros(1, 3, 56, 56, dtype=torch.uint8), "encode_images"),
        (torch.zeros(3, 56, 56), "rank 4"),
        (torch.zeros(1, 1, 56, 56), "3 channels"),
        (torch.zeros(1, 3, 50, 56), "multiples of 14"),
        (np.zeros((1, 3, 56, 56), np.float32), "float tensor"),
    ],
)
def test_patch_tokens_rejects_bad_input(tiny: enc.DinoV2Encoder, x, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        tiny.patch_tokens(x)


def test_load_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="multiple of 14"):
        enc.load("dinov2_tiny", weights="random", image_size=50)
    with pytest.raises(ValueError, match="unknown encoder"):
        enc.load("resnet50", weights="random")
    with pytest.raises(ValueError, match="floating"):
        enc.load("dinov2_tiny", weights="random", dtype=torch.int64)
    with pytest.raises(ValueError, match="weights must be"):
        enc.load("dinov2_tiny", weights=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="batch_size"):
        enc.load("dinov2_tiny", weights="random").encode_images(_images(1, 28, 28), batch_size=0)


def test_pos_embed_cache_follows_weight_changes(official_state_dict) -> None:
    model = enc.load("dinov2_tiny", weights="random", image_size=56)
    x = torch.randn(1, 3, 56, 56)
    first = model.patch_tokens(x)
    torch.testing.assert_close(model.patch_tokens(x), first, atol=0, rtol=0)  # served from the cache
    sd = official_state_dict("dinov2_tiny", seed=12)
    model.load_state_dict(sd)  # in-place copy: the cached table must be recomputed
    fresh = enc.DinoV2Encoder(enc.get_arch("dinov2_tiny"))
    fresh.load_state_dict(sd)
    torch.testing.assert_close(model.patch_tokens(x), fresh.patch_tokens(x), atol=0, rtol=0)
    with torch.no_grad():
        model.pos_embed.mul_(2.0)
        fresh.pos_embed.mul_(2.0)
    torch.testing.assert_close(model.patch_tokens(x), fresh.patch_tokens(x), atol=0, rtol=0)
    with torch.inference_mode():
        torch.testing.assert_close(model.patch_tokens(x), fresh.patch_tokens(x), atol=0, rtol=0)
