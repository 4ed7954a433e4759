"""The DINOv2 family's state-dict layout equals the official checkpoints (built on the meta device)."""

from __future__ import annotations

import pytest
import torch

import wmvae.encoders as enc

# (embed_dim, depth, heads, ffn) of the official hub models; ViT-g uses the fused SwiGLU FFN.
OFFICIAL = {
    "dinov2_vits14": (384, 12, 6, "mlp"),
    "dinov2_vitb14": (768, 12, 12, "mlp"),
    "dinov2_vitl14": (1024, 24, 16, "mlp"),
    "dinov2_vitg14": (1536, 40, 24, "swiglu"),
}


def expected_layout(dim: int, depth: int, ffn: str, registers: int) -> list[tuple[str, tuple[int, ...]]]:
    """Keys and shapes of an official ``<name>_pretrain.pth``, in its order, written out by hand."""
    rows: list[tuple[str, tuple[int, ...]]] = [("cls_token", (1, 1, dim)), ("pos_embed", (1, 37 * 37 + 1, dim))]
    if registers:
        rows.append(("register_tokens", (1, registers, dim)))
    rows += [("mask_token", (1, dim)), ("patch_embed.proj.weight", (dim, 3, 14, 14)), ("patch_embed.proj.bias", (dim,))]
    for i in range(depth):
        p = f"blocks.{i}."
        rows += [
            (p + "norm1.weight", (dim,)),
            (p + "norm1.bias", (dim,)),
            (p + "attn.qkv.weight", (3 * dim, dim)),
            (p + "attn.qkv.bias", (3 * dim,)),
            (p + "attn.proj.weight", (dim, dim)),
            (p + "attn.proj.bias", (dim,)),
            (p + "ls1.gamma", (dim,)),
            (p + "norm2.weight", (dim,)),
            (p + "norm2.bias", (dim,)),
        ]
        if ffn == "swiglu":
            # hidden = round_up_8(int(4 * dim * 2 / 3)) = 4096 for ViT-g; w12 packs both gate projections.
            rows += [
                (p + "mlp.w12.weight", (2 * 4096, dim)),
                (p + "mlp.w12.bias", (2 * 4096,)),
                (p + "mlp.w3.weight", (dim, 4096)),
                (p + "mlp.w3.bias", (dim,)),
            ]
        else:
            rows += [
                (p + "mlp.fc1.weight", (4 * dim, dim)),
                (p + "mlp.fc1.bias", (4 * dim,)),
                (p + "mlp.fc2.weight", (dim, 4 * dim)),
                (p + "mlp.fc2.bias", (dim,)),
            ]
        rows.append((p + "ls2.gamma", (dim,)))
    rows += [("norm.weight", (dim,)), ("norm.bias", (dim,))]
    return rows


CASES = [(base, reg) for base in OFFICIAL for reg in (0, 4)]


@pytest.mark.parametrize("base,registers", CASES, ids=[f"{b}{'_reg4' if r else ''}" for b, r in CASES])
def test_state_dict_layout_equals_official(base: str, registers: int) -> None:
    name = base + ("_reg4" if registers else "")
    dim, depth, heads, ffn = OFFICIAL[base]
    model = enc.build_encoder(name, device="meta")
    got = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert got == expected_layout(dim, depth, ffn, registers)
    assert list(enc.official_state_dict_shapes(name).items()) == got
    assert model.embed_dim == dim and model.patch_size == 14 and model.arch.num_heads == heads
    assert model.num_register_tokens == registers
    assert all(p.device.type == "meta" for p in model.parameters())


def test_official_parameter_counts() -> None:
    # ViT-S/14: 22,056,576 parameters, as the official hub model.
    def count(name: str) -> int:
        return sum(p.numel() for p in enc.build_encoder(name, device="meta").parameters())

    counts = {n: count(n) for n in ("dinov2_vits14", "dinov2_vitg14")}
    assert counts["dinov2_vits14"] == 22_056_576
    assert counts["dinov2_vitg14"] == 1_136_480_768


def test_official_urls_and_cache_names() -> None:
    arch = enc.get_arch("dinov2_vits14")
    assert arch.official_url == "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth"
    reg = enc.get_arch("dinov2_vitg14_reg4")
    assert reg.official_url == "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitg14/dinov2_vitg14_reg4_pretrain.pth"
    assert reg.checkpoint_filename == "dinov2_vitg14_reg4_pretrain.pth"
    assert enc.get_arch("dinov2_tiny").official_url is None


def test_interpolation_settings_follow_official_hub() -> None:
    for name in enc.list_encoders():
        a = enc.get_arch(name)
        assert a.layernorm_eps == 1e-6 and a.layerscale_init == 1.0 and a.pos_grid == 37
        if a.num_register_tokens:
            assert (a.interpolate_offset, a.interpolate_antialias) == (0.0, True)
        else:
            assert (a.interpolate_offset, a.interpolate_antialias) == (0.1, False)


def test_registry() -> None:
    names = enc.list_encoders()
    expected = {f"dinov2_vit{s}14{r}" for s in "sblg" for r in ("", "_reg4")} | {"dinov2_tiny"}
    assert set(names) == expected
    tiny = enc.get_arch("dinov2_tiny")
    assert (tiny.embed_dim, tiny.depth, tiny.num_heads, tiny.patch_size, tiny.num_register_tokens) == (32, 2, 2, 14, 0)
    with pytest.raises(ValueError, match="unknown encoder"):
        enc.get_arch("dinov2_vitx14")
    assert enc.dinov2_vitl14_reg4(device="meta").name == "dinov2_vitl14_reg4"
    with pytest.raises(TypeError):
        enc.dinov2_tiny(56)  # builders take keyword-only arguments


def test_meta_build_allocates_nothing() -> None:
    model = enc.load("dinov2_vitg14_reg4", weights="random", device="meta", dtype=torch.bfloat16)
    assert model.dtype == torch.bfloat16 and model.device.type == "meta"
    assert not model.training and not any(p.requires_grad for p in model.parameters())
