"""Outputs equal an independent, plain float64 reimplementation of the DINOv2 forward pass.

The reference below spells the maths out (patches by reshaping, attention head by head with an
explicit softmax, LayerNorm and GELU by formula, bicubic resampling of the position grid by
PyTorch's documented kernels in numpy) so that it shares no code with the package.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import wmvae.encoders as enc
from wmvae.encoders.architectures import EncoderArch
from wmvae.encoders.layers import interpolate_pos_embed
from wmvae.encoders.model import DinoV2Encoder

# ---------------------------------------------------------------- bicubic references (numpy)


def _cubic(x: float, a: float) -> float:
    x = abs(x)
    if x < 1:
        return ((a + 2) * x - (a + 3)) * x * x + 1
    if x < 2:
        return a * (((x - 5) * x + 8) * x - 4)
    return 0.0


def bicubic_matrix(n_in: int, n_out: int, scale_factor: float | None) -> np.ndarray:
    """(n_out, n_in) weights of PyTorch bicubic (a = -0.75, align_corners=False, border clamped).

    With a scale factor given, output i samples input ``(i + 0.5) / scale_factor - 0.5``
    (the factor, not n_in / n_out, sets the spacing).
    """
    step = 1.0 / scale_factor if scale_factor is not None else n_in / n_out
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        src = step * (i + 0.5) - 0.5
        base = math.floor(src)
        t = src - base
        for k, w in zip(range(-1, 3), (_cubic(t + 1, -0.75), _cubic(t, -0.75), _cubic(1 - t, -0.75), _cubic(2 - t, -0.75))):
            m[i, min(max(base + k, 0), n_in - 1)] += w
    return m


def bicubic_aa_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of PyTorch's antialiased bicubic (a = -0.5, support widened by the scale)."""
    scale = n_in / n_out
    support = 2.0 * scale if scale >= 1 else 2.0
    inv = 1.0 / scale if scale >= 1 else 1.0
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        w = np.array([_cubic((j - center + 0.5) * inv, -0.5) for j in range(lo, hi)])
        m[i, lo:hi] = w / w.sum()
    return m


def reference_pos_embed(pos_embed: np.ndarray, gh: int, gw: int, *, offset: float, antialias: bool) -> np.ndarray:
    """(1, 1 + M*M, D) -> (1, 1 + gh*gw, D) as the official interpolate_pos_encoding, in float64."""
    n = pos_embed.shape[1] - 1
    m = int(round(n**0.5))
    if gh == gw == m:
        return pos_embed
    grid = pos_embed[0, 1:].reshape(m, m, -1)
    if antialias:
        assert offset == 0
        rows, cols = bicubic_aa_matrix(m, gh), bicubic_aa_matrix(m, gw)
    elif offset:
        rows, cols = bicubic_matrix(m, gh, (gh + offset) / m), bicubic_matrix(m, gw, (gw + offset) / m)
    else:
        rows, cols = bicubic_matrix(m, gh, None), bicubic_matrix(m, gw, None)
    out = np.einsum("ij,jkd,lk->ild", rows, grid, cols).reshape(1, gh * gw, -1)
    return np.concatenate([pos_embed[:, :1], out], axis=1)


# ---------------------------------------------------------------- forward reference (float64)


def _layer_norm(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + 1e-6) * w + b


def reference_forward(sd: dict[str, torch.Tensor], arch: EncoderArch, x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Official forward_features outputs from a state dict, written as plainly as possible."""
    sd = {k: v.double() for k, v in sd.items()}
    x = x.double()
    b, _, h, w = x.shape
    p, d, heads = arch.patch_size, arch.embed_dim, arch.num_heads
    hd = d // heads
    gh, gw = h // p, w // p
    patches = x.reshape(b, 3, gh, p, gw, p).permute(0, 2, 4, 1, 3, 5).reshape(b, gh * gw, 3 * p * p)
    tokens = patches @ sd["patch_embed.proj.weight"].reshape(d, -1).T + sd["patch_embed.proj.bias"]
    tokens = torch.cat([sd["cls_token"].expand(b, 1, d), tokens], dim=1)
    pe = reference_pos_embed(
        sd["pos_embed"].numpy(), gh, gw, offset=arch.interpolate_offset, antialias=arch.interpolate_antialias
    )
    tokens = tokens + torch.from_numpy(pe)
    r = arch.num_register_tokens
    if r:
        tokens = torch.cat([tokens[:, :1], sd["register_tokens"].expand(b, r, d), tokens[:, 1:]], dim=1)
    for i in range(arch.depth):
        k = f"blocks.{i}."
        y = _layer_norm(tokens, sd[k + "norm1.weight"], sd[k + "norm1.bias"])
        qkv = y @ sd[k + "attn.qkv.weight"].T + sd[k + "attn.qkv.bias"]
        q, kk, v = qkv[..., :d], qkv[..., d : 2 * d], qkv[..., 2 * d :]
        outs = []
        for j in range(heads):
            sl = slice(j * hd, (j + 1) * hd)
            logits = q[..., sl] @ kk[..., sl].transpose(1, 2) / math.sqrt(hd)
            att = torch.exp(logits - logits.amax(-1, keepdim=True))
            att = att / att.sum(-1, keepdim=True)
            outs.append(att @ v[..., sl])
        attn = torch.cat(outs, dim=-1) @ sd[k + "attn.proj.weight"].T + sd[k + "attn.proj.bias"]
        tokens = tokens + sd[k + "ls1.gamma"] * attn
        y = _layer_norm(tokens, sd[k + "norm2.weight"], sd[k + "norm2.bias"])
        if arch.ffn == "swiglu":
            u = y @ sd[k + "mlp.w12.weight"].T + sd[k + "mlp.w12.bias"]
            half = u.shape[-1] // 2
            gate, val = u[..., :half], u[..., half:]
            hidden = gate / (1 + torch.exp(-gate)) * val
            f = hidden @ sd[k + "mlp.w3.weight"].T + sd[k + "mlp.w3.bias"]
        else:
            u = y @ sd[k + "mlp.fc1.weight"].T + sd[k + "mlp.fc1.bias"]
            hidden = 0.5 * u * (1 + torch.erf(u / math.sqrt(2)))
            f = hidden @ sd[k + "mlp.fc2.weight"].T + sd[k + "mlp.fc2.bias"]
        tokens = tokens + sd[k + "ls2.gamma"] * f
    normed = _layer_norm(tokens, sd["norm.weight"], sd["norm.bias"])
    return {
        "x_norm_clstoken": normed[:, 0],
        "x_norm_regtokens": normed[:, 1 : 1 + r],
        "x_norm_patchtokens": normed[:, 1 + r :],
        "x_prenorm": tokens,
    }


# ---------------------------------------------------------------- tests


@pytest.mark.parametrize(
    "offset,antialias,grid",
    [(0.1, False, (16, 16)), (0.1, False, (8, 8)), (0.1, False, (4, 6)), (0.1, False, (40, 40)),
     (0.0, True, (16, 16)), (0.0, True, (8, 8)), (0.0, True, (4, 6)), (0.0, True, (40, 40)),
     (0.0, False, (5, 5))],
)
def test_pos_embed_interpolation_matches_reference(offset: float, antialias: bool, grid: tuple[int, int]) -> None:
    g = torch.Generator().manual_seed(1)
    pos = torch.randn(1, 37 * 37 + 1, 8, generator=g)
    got = interpolate_pos_embed(pos, *grid, offset=offset, antialias=antialias)
    want = reference_pos_embed(pos.double().numpy(), *grid, offset=offset, antialias=antialias)
    assert got.shape == (1, 1 + grid[0] * grid[1], 8)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-5)
    assert torch.equal(got[:, 0], pos[:, 0])  # the class-token row is never resampled


def test_pos_embed_offset_matters() -> None:
    # The 0.1 offset shifts the samples: a plain resize to 16 x 16 differs measurably.
    pos = torch.randn(1, 37 * 37 + 1, 4, generator=torch.Generator().manual_seed(2))
    with_offset = interpolate_pos_embed(pos, 16, 16, offset=0.1, antialias=False)
    plain = interpolate_pos_embed(pos, 16, 16, offset=0.0, antialias=False)
    assert (with_offset - plain).abs().max() > 1e-3


def test_pos_embed_identity_at_pretrain_grid() -> None:
    pos = torch.randn(1, 37 * 37 + 1, 4)
    assert interpolate_pos_embed(pos, 37, 37, offset=0.1, antialias=False) is pos


TINY_REG = EncoderArch(
    name="tiny_reg4", embed_dim=32, depth=2, num_heads=2, num_register_tokens=4,
    interpolate_offset=0.0, interpolate_antialias=True, has_official_weights=False,
)
TINY_SWIGLU = EncoderArch(name="tiny_swiglu", embed_dim=48, depth=2, num_heads=3, ffn="swiglu", has_official_weights=False)


def _state_dict_for(arch: EncoderArch, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    model = DinoV2Encoder(arch)
    sd = {}
    for k, v in model.state_dict().items():
        t = torch.randn(v.shape, generator=g)
        sd[k] = 1.0 + 0.2 * t if k.endswith("norm1.weight") or k.endswith("norm2.weight") or k == "norm.weight" else 0.3 * t
    return sd


@pytest.mark.parametrize("size", [(56, 56), (112, 112), (518, 518), (42, 70)])
def test_tiny_matches_reference(official_state_dict, size: tuple[int, int]) -> None:
    sd = official_state_dict("dinov2_tiny", seed=3)
    model = DinoV2Encoder(enc.get_arch("dinov2_tiny"))
    model.load_state_dict(sd, strict=True)
    x = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(4))
    got = model.forward_features(x)
    want = reference_forward(sd, model.arch, x)
    for key, value in want.items():
        torch.testing.assert_close(got[key].double(), value, atol=1e-4, rtol=0)
    torch.testing.assert_close(model.patch_tokens(x).double(), want["x_norm_patchtokens"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("arch", [TINY_REG, TINY_SWIGLU], ids=lambda a: a.name)
@pytest.mark.parametrize("size", [(56, 56), (112, 112), (28, 56)])
def test_registers_and_swiglu_match_reference(arch: EncoderArch, size: tuple[int, int]) -> None:
    sd = _state_dict_for(arch, seed=5)
    model = DinoV2Encoder(arch)
    model.load_state_dict(sd, strict=True)
    x = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(6))
    got = model.forward_features(x)
    want = reference_forward(sd, arch, x)
    assert got["x_norm_regtokens"].shape == (2, arch.num_register_tokens, arch.embed_dim)
    for key, value in want.items():
        torch.testing.assert_close(got[key].double(), value, atol=1e-4, rtol=0)
