"""The DINOv2 ViT family: one frozen dataclass per architecture, in a name -> arch registry.

The numbers are those of the official DINOv2 hub models (facebookresearch/dinov2,
``dinov2/hub/backbones.py``): every model is built for 518 px (a 37 x 37 grid of 14 px
patches, so ``pos_embed`` is ``(1, 1 + 37 * 37, D)``), LayerScale is initialised to 1.0, the
non-register models interpolate position embeddings with a 0.1 scale-factor offset and no
antialiasing, and the ``_reg4`` models with an explicit output size and antialiasing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

# Checkpoints live at <base>/<name without register suffix>/<name>_pretrain.pth.
OFFICIAL_BASE_URL = "https://dl.fbaipublicfiles.com/dinov2"


@dataclass(frozen=True)
class EncoderArch:
    """Hyperparameters of one DINOv2 vision transformer."""

    name: str
    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 14
    mlp_ratio: float = 4.0
    ffn: Literal["mlp", "swiglu"] = "mlp"
    num_register_tokens: int = 0
    # Pixel size the position embeddings were trained at (pos_embed holds (pretrain_size // patch_size)**2 + 1 rows).
    pretrain_size: int = 518
    # Official interpolation of pos_embed to other grids: a scale factor of (grid + offset) / 37 when the
    # offset is non-zero (a historical work-around kept for checkpoint compatibility), else an output size.
    interpolate_offset: float = 0.1
    interpolate_antialias: bool = False
    layerscale_init: float = 1.0
    layernorm_eps: float = 1e-6
    has_official_weights: bool = True

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads != 0:
            raise ValueError(f"{self.name}: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if self.ffn not in ("mlp", "swiglu"):
            raise ValueError(f"{self.name}: ffn must be 'mlp' or 'swiglu', got {self.ffn!r}")

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def pos_grid(self) -> int:
        """Patches per side of the stored position-embedding grid (37 for 518 px)."""
        return self.pretrain_size // self.patch_size

    @property
    def ffn_hidden_dim(self) -> int:
        """Hidden width of the FFN: 4 x dim for the MLP; for the fused SwiGLU, 2/3 of that rounded up to 8."""
        hidden = int(self.embed_dim * self.mlp_ratio)
        if self.ffn == "swiglu":
            hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
        return hidden

    @property
    def checkpoint_filename(self) -> str:
        return f"{self.name}_pretrain.pth"

    @property
    def official_url(self) -> str | None:
        """Download address of the official checkpoint, or None for project-only architectures."""
        if not self.has_official_weights:
            return None
        folder = self.name.removesuffix(f"_reg{self.num_register_tokens}") if self.num_register_tokens else self.name
        return f"{OFFICIAL_BASE_URL}/{folder}/{self.checkpoint_filename}"


def _family() -> dict[str, EncoderArch]:
    sizes = {
        "s": dict(embed_dim=384, depth=12, num_heads=6),
        "b": dict(embed_dim=768, depth=12, num_heads=12),
        "l": dict(embed_dim=1024, depth=24, num_heads=16),
        "g": dict(embed_dim=1536, depth=40, num_heads=24, ffn="swiglu"),
    }
    archs: dict[str, EncoderArch] = {}
    for size, kwargs in sizes.items():
        name = f"dinov2_vit{size}14"
        archs[name] = EncoderArch(name=name, **kwargs)
        archs[f"{name}_reg4"] = EncoderArch(
            name=f"{name}_reg4",
            num_register_tokens=4,
            interpolate_offset=0.0,
            interpolate_antialias=True,
            **kwargs,
        )
    # Project-only test model: same layout as ViT-S, tiny enough for unit tests.
    archs["dinov2_tiny"] = EncoderArch(name="dinov2_tiny", embed_dim=32, depth=2, num_heads=2, has_official_weights=False)
    return archs


ARCHITECTURES: dict[str, EncoderArch] = _family()


def get_arch(name: str) -> EncoderArch:
    """The architecture registered under ``name``; a ValueError listing the known names otherwise."""
    try:
        return ARCHITECTURES[name]
    except KeyError:
        raise ValueError(f"unknown encoder {name!r}; known encoders: {', '.join(ARCHITECTURES)}") from None


def list_encoders() -> list[str]:
    """Names of every registered encoder architecture."""
    return list(ARCHITECTURES)


def official_state_dict_shapes(name: str) -> dict[str, tuple[int, ...]]:
    """Keys and shapes of ``name``'s official checkpoint, in the official order, from the arch alone."""
    a = get_arch(name)
    d, p = a.embed_dim, a.patch_size
    shapes: dict[str, tuple[int, ...]] = {
        "cls_token": (1, 1, d),
        "pos_embed": (1, a.pos_grid**2 + 1, d),
    }
    if a.num_register_tokens:
        shapes["register_tokens"] = (1, a.num_register_tokens, d)
    shapes["mask_token"] = (1, d)
    shapes["patch_embed.proj.weight"] = (d, 3, p, p)
    shapes["patch_embed.proj.bias"] = (d,)
    h = a.ffn_hidden_dim
    for i in range(a.depth):
        b = f"blocks.{i}."
        shapes[b + "norm1.weight"] = (d,)
        shapes[b + "norm1.bias"] = (d,)
        shapes[b + "attn.qkv.weight"] = (3 * d, d)
        shapes[b + "attn.qkv.bias"] = (3 * d,)
        shapes[b + "attn.proj.weight"] = (d, d)
        shapes[b + "attn.proj.bias"] = (d,)
        shapes[b + "ls1.gamma"] = (d,)
        shapes[b + "norm2.weight"] = (d,)
        shapes[b + "norm2.bias"] = (d,)
        if a.ffn == "swiglu":
            shapes[b + "mlp.w12.weight"] = (2 * h, d)
            shapes[b + "mlp.w12.bias"] = (2 * h,)
            shapes[b + "mlp.w3.weight"] = (d, h)
            shapes[b + "mlp.w3.bias"] = (d,)
        else:
            shapes[b + "mlp.fc1.weight"] = (h, d)
            shapes[b + "mlp.fc1.bias"] = (h,)
            shapes[b + "mlp.fc2.weight"] = (d, h)
            shapes[b + "mlp.fc2.bias"] = (d,)
        shapes[b + "ls2.gamma"] = (d,)
    shapes["norm.weight"] = (d,)
    shapes["norm.bias"] = (d,)
    return shapes
