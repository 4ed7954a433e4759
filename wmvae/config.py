"""Typed configuration of the world model.

Every hyperparameter lives in one of these dataclasses. A field's ``help`` metadata is its
documentation and also its command-line help (see :mod:`wmvae.cliargs`). A checkpoint's
``config.json`` is :meth:`WorldModelConfig.to_dict` of the config it was trained with.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

CONFIG_FORMAT_VERSION = 1
ACTION_ENCODINGS = ("linear", "patch")
# Matmul precisions of training and inference; "auto" is bfloat16 where the hardware has it.
PRECISIONS = ("auto", "float32", "bfloat16")
NOVELTY_SOURCES = ("vae", "dropout")
"""What a planned step's novelty is scored by (:meth:`wmvae.world_model.WorldModel.set_novelty_source`)."""


def doc(help_text: str, default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A dataclass field whose ``help`` text is its documentation and CLI help."""
    if isinstance(default, (list, dict, tuple)):
        value = default
        return field(default_factory=lambda: type(value)(value), metadata={"help": help_text}, **kwargs)
    return field(default=default, metadata={"help": help_text}, **kwargs)


@dataclass
class EncoderConfig:
    """The frozen image encoder (DINOv2 ViT family)."""

    name: str = doc(
        "encoder architecture: dinov2_vit{s,b,l,g}14[_reg4], dinov2_tiny for tests, or resnet18 (the paper's "
        "backbone ablation: layer4 features as the patch grid)",
        "dinov2_vits14",
    )
    weights: str = doc(
        "where the weights come from: a .pth/.safetensors path, 'official' (torch hub cache, then "
        "download when online), or 'random' (seeded random init, offline only: not a real DINOv2)",
        "official",
    )
    image_size: int = doc("images are resized to this many pixels square before encoding (DINOv2: a multiple of 14)", 224)
    seed: int = doc("seed of the random-init encoder when weights='random'", 0)
    layers: int = doc(
        "read the patch tokens after this many transformer blocks (-1: all of them, the official "
        "encoder; 0: the patch embedding alone). A probe and an ablation on Granular found no gain "
        "from fewer with the random-init encoder (docs/world-model.md)",
        -1,
    )

    def __post_init__(self) -> None:
        if self.name.startswith("resnet"):
            if self.image_size < 32:
                raise ValueError(f"encoder.image_size must be >= 32 for {self.name}, got {self.image_size}")
            if self.layers != -1:
                raise ValueError(f"encoder.layers applies to DINOv2 encoders; {self.name} is read at layer4 (layers -1)")
        elif self.image_size <= 0 or self.image_size % 14 != 0:
            raise ValueError(f"encoder.image_size must be a positive multiple of 14, got {self.image_size}")
        if self.layers < -1:
            raise ValueError(f"encoder.layers must be -1 (all) or >= 0, got {self.layers}")


@dataclass
class PredictorConfig:
    """The ViT transition model g (eq. 2), after DINO-WM."""

    depth: int = doc("number of transformer blocks", 6)
    heads: int = doc("attention heads", 16)
    dim_head: int = doc("width of one attention head", 64)
    mlp_dim: int = doc("hidden width of the MLP in each block", 2048)
    dropout: float = doc("dropout inside the transformer blocks", 0.1)
    emb_dropout: float = doc("dropout applied to the tokens before the ViT (the paper's stabiliser)", 0.1)
    action_emb_dim: int = doc("each step's action is mapped linearly to this many channels, appended to every patch", 10)
    proprio_dim: int = doc("proprioceptive input size (0: no proprio, as in the paper)", 0)
    proprio_emb_dim: int = doc("channels of the proprio embedding when proprio_dim > 0", 10)
    action_encoding: str = doc(
        "how an action reaches the patches: 'linear' (the paper / DINO-WM: one linear embedding "
        "repeated on every patch) or 'patch' (a small MLP of the action and each patch's grid "
        "position, so every patch gets its own code of where the push runs relative to it)",
        "linear",
    )
    patch_action_hidden: int = doc("hidden width of the 'patch' action encoder's MLP", 128)
    predict_delta: bool = doc(
        "predict the change z_{t+1} - z_t, added to the input latent (False: the next latent itself, as "
        "DINO-WM). The change starts at zero, so an untrained model copies the last latent",
        False,
    )
    normalize_latents: bool = doc(
        "feed the predictor each latent minus the training frames' mean latent (per patch and "
        "channel), divided by their spread, and scale its output back (False: the raw latents, as "
        "DINO-WM). Where frames differ little (a thin rope on a plain floor) the raw latents are "
        "mostly the mean, and the predictor can lose the part that changes",
        False,
    )

    def __post_init__(self) -> None:
        if self.action_encoding not in ACTION_ENCODINGS:
            raise ValueError(f"predictor.action_encoding must be one of {ACTION_ENCODINGS}, got {self.action_encoding!r}")
        for name in ("depth", "heads", "dim_head", "mlp_dim", "action_emb_dim", "patch_action_hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"predictor.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0 or not 0.0 <= self.emb_dropout < 1.0:
            raise ValueError("predictor dropouts must be in [0, 1)")


@dataclass
class VAEConfig:
    """The novelty detector's VAE (eq. 3): convolutional over the patch grid, or fully connected
    over the flattened latent (the paper's choice for its ResNet backbone)."""

    kind: str = doc("'conv' (over the patch grid) or 'fc' (fully connected, over the flattened latent)", "conv")
    hidden_channels: list = doc(
        "conv: channels of the encoder stages (each stage after the first halves the grid); fc: widths of the hidden layers",
        [256, 128],
    )
    latent_channels: int = doc("conv: channels of the Gaussian latent map; fc: size of the Gaussian latent vector", 32)
    beta: float = doc("weight of the KL term in the training loss", 1e-3)

    def __post_init__(self) -> None:
        if self.kind not in ("conv", "fc"):
            raise ValueError(f"vae.kind must be 'conv' or 'fc', got {self.kind!r}")
        if not self.hidden_channels or any(c <= 0 for c in self.hidden_channels):
            raise ValueError(f"vae.hidden_channels must be a non-empty list of positive ints, got {self.hidden_channels}")
        if self.latent_channels <= 0 or self.beta < 0:
            raise ValueError("vae.latent_channels must be positive and vae.beta non-negative")


@dataclass
class DecoderConfig:
    """The visualisation decoder from the patch grid to RGB (VQ-VAE style, no quantisation)."""

    channels: int = doc("channels of the decoder trunk", 128)
    residual_blocks: int = doc("residual blocks before upsampling", 2)
    residual_channels: int = doc("hidden channels inside each residual block", 64)
    upsamples: int = doc("stride-2 transposed convolutions; output is grid * 2**upsamples, then resized", 4)

    def __post_init__(self) -> None:
        if self.channels <= 0 or self.residual_blocks < 0 or self.upsamples < 0:
            raise ValueError("decoder sizes must be non-negative (channels positive)")


@dataclass
class WorldModelConfig:
    """Everything needed to rebuild a world model; saved as a checkpoint's config.json."""

    scene: str = doc("scene the model was trained on (granular, rope, cloth, or a test name)", "granular")
    action_dim: int = doc("numbers per environment action (x_start, y_start, x_end, y_end)", 4)
    history: int = doc("H: frames of history the predictor sees (paper: 1)", 1)
    frameskip: int = doc("F: environment actions concatenated into one model step (paper: 1)", 1)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    # Filled in when the model is built or trained; they travel in config.json.
    latent_shape: list = doc("(N, D): patches and channels of one latent; set when the encoder is built", [])
    encoder_weights_source: str = doc("where the encoder weights came from (file path, hub cache, 'random(seed=S)')", "")
    encoder_weights_sha256: str = doc("sha256 over the encoder's state dict (see wmvae.encoders.state_dict_sha256)", "")
    action_mean: list = doc("per-dimension mean of model-step actions on the training split", [])
    action_std: list = doc("per-dimension standard deviation of model-step actions on the training split", [])
    action_low: list = doc("lower bound of one environment action in scene units", [])
    action_high: list = doc("upper bound of one environment action in scene units", [])
    novelty_train_mean: float = doc("mean VAE score on the training latents (for normalised novelty)", 0.0)
    dropout_train_mean: float = doc(
        "mean dropout disagreement of the predictor's open-loop predictions under the training split's recorded "
        "actions, steps 1..rollout_horizon (the unit of normalised novelty with the dropout source; 0: not measured)",
        0.0,
    )
    data_sha256: str = doc("content hash of the training data set", "")
    format_version: int = doc("checkpoint format version", CONFIG_FORMAT_VERSION)

    def __post_init__(self) -> None:
        if self.history < 1 or self.frameskip < 1 or self.action_dim < 1:
            raise ValueError("history, frameskip and action_dim must be >= 1")

    @property
    def step_action_dim(self) -> int:
        """Numbers in one model-step action: frameskip x action_dim."""
        return self.frameskip * self.action_dim

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "WorldModelConfig":
        data = dict(data)
        sub = {
            "encoder": EncoderConfig,
            "predictor": PredictorConfig,
            "vae": VAEConfig,
            "decoder": DecoderConfig,
        }
        kwargs: dict[str, Any] = {}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown world-model config keys: {sorted(unknown)}")
        for key, value in data.items():
            if key in sub:
                sub_cls = sub[key]
                sub_known = {f.name for f in dataclasses.fields(sub_cls)}
                bad = set(value) - sub_known
                if bad:
                    raise ValueError(f"unknown {key} config keys: {sorted(bad)}")
                kwargs[key] = sub_cls(**value)
            else:
                kwargs[key] = value
        return cls(**kwargs)


def tiny_config(scene: str = "test") -> WorldModelConfig:
    """A world model small enough for unit tests (dim-32 encoder, 2-layer predictor)."""
    return WorldModelConfig(
        scene=scene,
        encoder=EncoderConfig(name="dinov2_tiny", weights="random", image_size=56),
        predictor=PredictorConfig(depth=2, heads=2, dim_head=16, mlp_dim=64, action_emb_dim=4),
        vae=VAEConfig(hidden_channels=[32, 16], latent_channels=8),
        decoder=DecoderConfig(channels=16, residual_blocks=1, residual_channels=8, upsamples=2),
    )
