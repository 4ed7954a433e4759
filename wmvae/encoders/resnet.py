"""A frozen ResNet-18 image encoder: the paper's backbone ablation (Table II).

The paper swaps DINOv2 for a pretrained ResNet and the convolutional VAE for a fully
connected one. Here the ResNet's last feature map (``layer4``, stride 32) is the latent: a
``g x g`` grid of 512-d tokens (g = 7 at 224 px, 4 at 112 px), so the transition model, the
planner and the decoder take it as they take DINOv2's patch tokens.

Written in the project (no torchvision), with the state-dict keys and shapes of torchvision's
``resnet18`` so that its ImageNet checkpoint (``resnet18-f37072fd.pth``) loads strictly, from
a file, the torch hub cache or a download, like the DINOv2 weights. ``weights='random'`` is a
seeded init (torchvision's scheme: Kaiming-normal convolutions, unit batch-norm scales),
labelled as such. The module is always in eval mode: its batch norms use their running
statistics.
"""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ResNetArch:
    """One ResNet of basic blocks; the fields the weight resolver reads as for a DINOv2 arch."""

    name: str
    blocks: tuple[int, int, int, int]
    checkpoint_filename: str
    official_url: str
    embed_dim: int = 512
    has_official_weights: bool = True


RESNETS = {
    "resnet18": ResNetArch(
        "resnet18", (2, 2, 2, 2), "resnet18-f37072fd.pth", "https://download.pytorch.org/models/resnet18-f37072fd.pth"
    ),
}


def feature_grid(image_size: int) -> int:
    """Side of layer4's feature map for a square input of ``image_size`` pixels (five stride-2 stages)."""
    side = image_size
    for _ in range(5):  # conv1, max pool, layer2, layer3, layer4: k3 or k7 with padding, stride 2
        side = (side - 1) // 2 + 1
    return side


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with batch norm and a residual (torchvision's names)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = (
            nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))
            if stride != 1 or c_in != c_out
            else None
        )

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


class ResNetEncoder(nn.Module):
    """Frozen ResNet: uint8 images -> ``(B, g*g, 512)`` layer4 tokens; see the module docstring.

    The same interface as :class:`~wmvae.encoders.model.DinoV2Encoder` where the world model
    uses it: ``preprocess``, ``patch_tokens``, ``encode_images``, ``num_patches``,
    ``embed_dim``, ``grid``, ``image_size`` and the weights' provenance.
    """

    def __init__(self, arch: ResNetArch, *, image_size: int = 224) -> None:
        super().__init__()
        if image_size < 32:
            raise ValueError(f"image_size must be >= 32 for {arch.name} (five stride-2 stages), got {image_size}")
        self.arch = arch
        self.name = arch.name
        self.readout_name = arch.name
        self.embed_dim = arch.embed_dim
        self.image_size = int(image_size)
        self.grid = feature_grid(self.image_size)
        self.num_patches = self.grid**2
        self.weights_source = "uninitialised"
        self.weights_sha256 = ""
        self.is_random = True
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        widths = (64, 128, 256, 512)
        c_in = 64
        for i, (n, width) in enumerate(zip(arch.blocks, widths)):
            stride = 1 if i == 0 else 2
            blocks = [BasicBlock(c_in, width, stride)] + [BasicBlock(width, width, 1) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            c_in = width
        # The classifier is never used; it is kept so that torchvision's checkpoint loads strictly.
        self.fc = nn.Linear(512, 1000)
        self.freeze()

    def set_readout_layers(self, layers: int) -> "ResNetEncoder":
        raise ValueError(f"{self.name} is read at layer4 only; encoder.layers applies to DINOv2 encoders")

    def freeze(self) -> "ResNetEncoder":
        """Eval mode (running batch-norm statistics) and ``requires_grad=False`` on every parameter."""
        super().train(False)
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    def train(self, mode: bool = True) -> "ResNetEncoder":
        """Stay in eval mode: the encoder is frozen, its batch norms never update."""
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return self.conv1.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.conv1.weight.dtype

    def extra_repr(self) -> str:
        return f"name={self.name}, image_size={self.image_size}, weights={self.weights_source}"

    @torch.no_grad()
    def init_random(self, generator: torch.Generator) -> None:
        """torchvision's init, driven by ``generator``: Kaiming-normal (fan_out) convolutions,
        batch-norm scale 1 and shift 0, the classifier PyTorch's default uniform."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                fan_out = m.out_channels * m.kernel_size[0] * m.kernel_size[1]
                m.weight.normal_(0.0, (2.0 / fan_out) ** 0.5, generator=generator)
            elif isinstance(m, nn.BatchNorm2d):
                m.weight.fill_(1.0)
                m.bias.zero_()
                m.running_mean.zero_()
                m.running_var.fill_(1.0)
                m.num_batches_tracked.zero_()
        bound = 1.0 / self.fc.in_features**0.5
        self.fc.weight.uniform_(-bound, bound, generator=generator)
        self.fc.bias.uniform_(-bound, bound, generator=generator)

    def patch_tokens(self, x: Tensor, *, batch_size: int | None = None) -> Tensor:
        """Normalised float ``(B, 3, S, S)`` -> layer4 tokens ``(B, g*g, 512)``, row-major over the grid."""
        if not isinstance(x, Tensor) or not x.is_floating_point() or x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected a normalised float tensor (B, 3, H, W), got {getattr(x, 'dtype', type(x))} {tuple(getattr(x, 'shape', ()))}")
        x = x.to(device=self.device, dtype=self.dtype)
        chunks = [x] if batch_size is None or x.shape[0] <= batch_size else list(x.split(batch_size))
        out = []
        for c in chunks:
            h = F.max_pool2d(F.relu(self.bn1(self.conv1(c))), 3, stride=2, padding=1)
            h = self.layer4(self.layer3(self.layer2(self.layer1(h))))
            out.append(h.flatten(2).transpose(1, 2))
        return torch.cat(out, dim=0)

    def forward(self, x: Tensor) -> Tensor:
        return self.patch_tokens(x)

    def preprocess(self, images: np.ndarray | Tensor) -> Tensor:
        """uint8 ``(B, H, W, 3)`` -> ImageNet-normalised float ``(B, 3, S, S)``: the DINOv2 encoder's
        centre crop and antialiased resize, then torchvision's mean and std."""
        from .model import crop_and_resize

        x = crop_and_resize(images, self.image_size, self.device) / 255.0
        mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
        return ((x - mean) / std).to(self.dtype)

    @torch.no_grad()
    def encode_images(self, images: np.ndarray | Tensor, *, batch_size: int = 64) -> Tensor:
        """uint8 ``(B, H, W, 3)`` -> float32 tokens ``(B, N, 512)``, in chunks of ``batch_size``."""
        from .model import _as_uint8_images

        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        images = _as_uint8_images(images)
        if images.shape[0] == 0:
            return torch.zeros(0, self.num_patches, self.embed_dim, device=self.device)
        return torch.cat([self.patch_tokens(self.preprocess(c)).float() for c in images.split(batch_size)], dim=0)


def resnet_state_dict_shapes(name: str) -> dict[str, tuple[int, ...]]:
    """Keys and shapes of ``name``'s checkpoint (torchvision's layout), without allocating it."""
    with torch.device("meta"):
        model = ResNetEncoder(RESNETS[name], image_size=224)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}

