"""The world-model facade: the only object planners, the server and the sim runner talk to.

Verbs (shapes: B batch, T steps, H history, N patches, D channels, A model-step action):

- ``encode(images)``: uint8 (B, H_img, W_img, 3) -> (B, N, D)                      eq. 1
- ``rollout(z_history, actions)``: (B, H, N, D), normalised (B, T, A) -> (B, T, N, D)   eq. 2
- ``novelty(z)``: (B, [T,] N, D) -> (B, [T])  reconstruction MSE of the VAE          eq. 3
- ``decode(z)``: (B, [T,] N, D) -> uint8 (B, [T,] S, S, 3)  for visualisation only
- ``rollout_with_novelty(z_history, actions)``: both of the above in one pass -> ((B, T, N, D), (B, T))

Novelty source. The paper scores each predicted latent by the VAE's reconstruction error
(``novelty_source='vae'``, the default). :meth:`WorldModel.set_novelty_source` can make
``rollout_with_novelty`` score each step instead by the predictor's own disagreement: the
variance of S rollouts with dropout on (Monte Carlo dropout, ``'dropout'``), which needs the
actions, so ``novelty(z)`` of latents alone stays the VAE's. docs/world-model.md sections 18 to
20 compare the two: the VAE's score falls where the prediction is wrong, the disagreement rises.

Inference precision. :meth:`WorldModel.set_inference_dtype` makes ``rollout``,
``novelty`` and ``rollout_with_novelty`` run on copies of the predictor and the VAE cast once
to bfloat16 (``'auto'``: where the hardware has fast bf16, AMX / AVX512-BF16 on CPU, bf16 on
CUDA; float32 elsewhere). Outputs stay float32. Training (``model.train()`` or grad enabled)
always uses the float32 modules.
"""

from __future__ import annotations

import copy
import logging
from typing import Literal

import numpy as np
import torch
from torch import nn

from wmvae import encoders
from wmvae.config import NOVELTY_SOURCES, PRECISIONS, WorldModelConfig
from wmvae.models.decoder import ImageDecoder, to_uint8_images
from wmvae.models.disagreement import disagreement, dropout_predictor, has_dropout
from wmvae.models.inference import InferencePredictor
from wmvae.models.predictor import TransitionModel
from wmvae.models.vae import VAEBase, build_vae

log = logging.getLogger(__name__)



def encoder_from_config(config: WorldModelConfig, device: torch.device | str | None = None, weights: str | None = None):
    """Load the frozen encoder that ``config`` names (``weights`` overrides config.encoder.weights)."""
    enc = config.encoder
    encoder = encoders.load(enc.name, weights=weights or enc.weights, image_size=enc.image_size, seed=enc.seed, device=device)
    if enc.layers >= 0:
        encoder.set_readout_layers(enc.layers)
    return encoder


Precision = Literal["auto", "float32", "bfloat16"]


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def fast_bf16_available(device: torch.device | str) -> bool:
    """True where bfloat16 matmuls run in hardware: CUDA with bf16 support, or a CPU with AMX-BF16
    or AVX512-BF16 (read from /proc/cpuinfo where it exists, else from oneDNN's own check)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    flags = _cpu_flags()
    if flags:
        return bool(flags & {"amx_bf16", "avx512_bf16"})
    # No cpuinfo (macOS, Windows): torch's own probe says whether oneDNN has native bf16 kernels.
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(probe()) if probe is not None else False


def resolve_precision(
    precision: "Precision | torch.dtype", device: torch.device | str, require_native: bool = False
) -> torch.dtype:
    """'auto' -> bfloat16 where :func:`fast_bf16_available`, else float32; names and dtypes pass through.

    ``require_native``: refuse an explicit bfloat16 where it would be emulated (training, where
    an emulated bf16 step is many times slower than float32).
    """
    if isinstance(precision, torch.dtype):
        return precision
    if precision == "auto":
        return torch.bfloat16 if fast_bf16_available(device) else torch.float32
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)} or a torch dtype, got {precision!r}")
    if require_native and precision == "bfloat16" and not fast_bf16_available(device):
        raise ValueError(f"precision=bfloat16 needs native bf16 on {device} (AMX / avx512_bf16 on a CPU); use float32")
    return getattr(torch, precision)


class WorldModel(nn.Module):
    """Frozen encoder + transition model + novelty VAE + image decoder.

    Build a fresh one with :meth:`build`; load a trained one with
    :func:`wmvae.checkpoint.load_checkpoint`.
    """

    def __init__(self, config: WorldModelConfig, encoder: nn.Module) -> None:
        super().__init__()
        latent_shape = (int(encoder.num_patches), int(encoder.embed_dim))
        if config.latent_shape and tuple(config.latent_shape) != latent_shape:
            raise ValueError(f"config latent shape {tuple(config.latent_shape)} does not match the encoder's {latent_shape}")
        config.latent_shape = list(latent_shape)
        config.encoder_weights_source = config.encoder_weights_source or encoder.weights_source
        config.encoder_weights_sha256 = config.encoder_weights_sha256 or encoder.weights_sha256
        self.config = config
        self.encoder = encoder
        a = config.step_action_dim
        self.transition = TransitionModel(latent_shape, a, config.history, config.predictor)
        self.vae = build_vae(latent_shape, config.vae)
        self.decoder = ImageDecoder(latent_shape[1], config.encoder.image_size, config.decoder)
        mean = torch.tensor(config.action_mean or [0.0] * a, dtype=torch.float32)
        std = torch.tensor(config.action_std or [1.0] * a, dtype=torch.float32)
        if mean.shape != (a,) or std.shape != (a,):
            raise ValueError(f"action statistics must have {a} entries (frameskip x action_dim)")
        self.register_buffer("action_mean", mean, persistent=False)
        self.register_buffer("action_std", std, persistent=False)
        low = torch.tensor(config.action_low or [-np.inf] * config.action_dim, dtype=torch.float32)
        high = torch.tensor(config.action_high or [np.inf] * config.action_dim, dtype=torch.float32)
        self.register_buffer("action_low", low, persistent=False)
        self.register_buffer("action_high", high, persistent=False)
        self.inference_dtype: torch.dtype = torch.float32
        """Compute dtype of rollout / novelty at inference (see :meth:`set_inference_dtype`)."""
        self.inference_chunk: int | None = None
        """Largest number of trajectories per predictor call at inference (None: all at once)."""
        self.fused_linear: bool | None = None
        """oneDNN fused linear in the inference copy (None: where available)."""
        self.pad_width: bool | None = None
        """Padded residual stream in the inference copy (None: where the fused linear runs)."""
        self._fast: tuple[InferencePredictor, VAEBase] | None = None
        self.novelty_source: str = "vae"
        """What ``rollout_with_novelty`` scores: one of :data:`NOVELTY_SOURCES`."""
        self.dropout_samples: int = 0
        """S: dropout rollouts per disagreement score (0 with the VAE source)."""
        self._dropout_net: tuple[TransitionModel] | None = None  # a tuple: not a registered submodule

    @classmethod
    def build(cls, config: WorldModelConfig, device: torch.device | str | None = None, encoder: nn.Module | None = None) -> "WorldModel":
        """A new, untrained world model on ``device`` (its encoder loaded as the config says)."""
        encoder = encoder if encoder is not None else encoder_from_config(config, device)
        return cls(config, encoder).to(device or "cpu")

    # --- properties the planner and the server rely on -------------------------------------
    @property
    def history(self) -> int:
        return self.config.history

    @property
    def latent_shape(self) -> tuple[int, int]:
        n, d = self.config.latent_shape
        return (n, d)

    @property
    def step_action_dim(self) -> int:
        return self.config.step_action_dim

    @property
    def novelty_train_mean(self) -> float:
        return float(self.config.novelty_train_mean)

    @property
    def dropout_train_mean(self) -> float:
        return float(self.config.dropout_train_mean)

    @property
    def encoder_random_init(self) -> bool:
        """True when the encoder is a seeded random init, not a pretrained DINOv2: the one rule
        every checkpoint, table and model description uses to say so."""
        return bool(getattr(self.encoder, "is_random", False))

    @property
    def device(self) -> torch.device:
        return self.action_mean.device

    def set_action_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Store the training split's model-step action statistics (A,) in the model and its config."""
        self.action_mean.copy_(mean)
        self.action_std.copy_(std.clamp_min(1e-6))
        self.config.action_mean = [float(v) for v in self.action_mean]
        self.config.action_std = [float(v) for v in self.action_std]

    def set_action_bounds(self, low: list[float], high: list[float]) -> None:
        """Store the scene's bounds of one environment action (action_dim,) in scene units."""
        self.action_low.copy_(torch.as_tensor(low, dtype=torch.float32))
        self.action_high.copy_(torch.as_tensor(high, dtype=torch.float32))
        self.config.action_low = [float(v) for v in low]
        self.config.action_high = [float(v) for v in high]

    # --- inference precision -------------------------------------------------------------------
    def set_inference_dtype(
        self,
        precision: "Precision | torch.dtype" = "auto",
        *,
        chunk: int | None = None,
        fused_linear: bool | None = None,
        pad_width: bool | None = None,
    ) -> torch.dtype:
        """Choose the compute dtype of ``rollout`` / ``novelty`` at inference; returns it.

        precision: 'float32' (the reference path: the trained modules as they are),
            'bfloat16', 'auto' (bfloat16 where :func:`fast_bf16_available`) or a dtype.
        chunk: at most this many trajectories per predictor call (None: one call).
        fused_linear: use oneDNN's fused linear kernels in the reduced-precision copy (None:
            where available).
        pad_width: carry the predictor's residual stream padded to a multiple of 32 channels
            (exact; see :class:`InferencePredictor`; None: where the fused linear runs).
        The reduced-precision copies are built here and rebuilt on first use whenever the
        weights or the device change (``load_state_dict``, ``.to()``).
        """
        if chunk is not None and chunk < 1:
            raise ValueError(f"chunk must be >= 1 or None, got {chunk}")
        self.inference_dtype = resolve_precision(precision, self.device)
        self.inference_chunk = chunk
        self.fused_linear = fused_linear
        self.pad_width = pad_width
        self._fast = None
        if self.inference_dtype != torch.float32:
            self._fast_modules()
        return self.inference_dtype

    def _apply(self, fn, *args, **kwargs):  # .to(), .cuda(), .half(): the copies are stale
        self._fast = self._dropout_net = None
        return super()._apply(fn, *args, **kwargs)

    def load_state_dict(self, *args, **kwargs):
        self._fast = self._dropout_net = None
        return super().load_state_dict(*args, **kwargs)

    # --- novelty source ------------------------------------------------------------------------
    def set_novelty_source(self, source: str, dropout_samples: int = 4) -> None:
        """Choose what ``rollout_with_novelty`` scores each predicted step by.

        source: 'vae' (eq. 3, the paper's) or 'dropout': the variance over ``dropout_samples``
            float32 rollouts with the predictor's dropout on, averaged over patches and
            channels (:mod:`wmvae.models.disagreement`: one mask per draw shared by the
            batch, so a trajectory's score does not depend on its batch). The goal cost still reads the deterministic prediction, so w = 0 plans
            are the same under either source; a dropout-scored candidate costs S + 1 rollouts.
        Raises ValueError naming the bad value.
        """
        if source not in NOVELTY_SOURCES:
            raise ValueError(f"novelty source must be one of {', '.join(NOVELTY_SOURCES)}, got {source!r}")
        if source == "dropout":
            if isinstance(dropout_samples, bool) or not isinstance(dropout_samples, int) or dropout_samples < 2:
                raise ValueError(f"dropout samples must be an integer >= 2 (a variance over samples), got {dropout_samples!r}")
            if not has_dropout(self.transition):
                raise ValueError("novelty source 'dropout' needs a predictor trained with dropout > 0; this one has none")
        self.novelty_source = source
        self.dropout_samples = int(dropout_samples) if source == "dropout" else 0
        self._dropout_net = None

    def _dropout_disagreement(self, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None) -> torch.Tensor:
        """(B, H, N, D), (B, T, A) [, (B, H-1, A)] -> (B, T): :func:`wmvae.models.disagreement.disagreement`
        of a dropout copy of the predictor (a copy, so the model's own mode is never switched
        under a concurrent call), built on first use after the weights or the device change."""
        if self._dropout_net is None:
            self._dropout_net = (dropout_predictor(self.transition),)
        return disagreement(self._dropout_net[0], self.dropout_samples, z_history, actions, past_actions)

    def _use_fast(self) -> bool:
        return self.inference_dtype != torch.float32 and not self.training and not torch.is_grad_enabled()

    def _fast_modules(self) -> tuple[InferencePredictor, VAEBase]:
        if self._fast is None:
            vae = copy.deepcopy(self.vae).to(self.inference_dtype).eval()
            vae.requires_grad_(False)
            self._fast = (InferencePredictor(
                self.transition, self.inference_dtype, fused=self.fused_linear, pad=self.pad_width
            ), vae)
        return self._fast

    def _chunks(self, batch: int) -> list[slice]:
        size = self.inference_chunk or batch
        return [slice(i, min(i + size, batch)) for i in range(0, batch, size)]

    def _novelty_fast(self, vae: VAEBase, z: torch.Tensor) -> torch.Tensor:
        """L_r of (B, T, N, D) latents in the VAE copy's dtype; the MSE is taken in float32."""
        lead = z.shape[:-2]
        flat = z.reshape(-1, *self.latent_shape)
        x = flat.to(self.inference_dtype)
        recon = vae.decode(vae.encode(x)[0])
        return (recon.float() - flat.float()).pow(2).mean(dim=(1, 2)).reshape(lead)

    # --- the verbs ----------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 images (B, H_img, W_img, 3), any size -> latents (B, N, D) float32 (eq. 1)."""
        return self.encoder.encode_images(images).float()

    @torch.no_grad()
    def preprocess(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 images (B, H_img, W_img, 3), any size -> the encoder's normalised input (B, 3, S, S);
        ``encode_normalized(preprocess(x))`` is ``encode(x)``."""
        return self.encoder.preprocess(images)

    @torch.no_grad()
    def encode_normalized(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised float images (B, 3, S, S) -> latents (B, N, D)."""
        return self.encoder.patch_tokens(x).float()

    def rollout(self, z_history: torch.Tensor, actions: torch.Tensor, past_actions: torch.Tensor | None = None) -> torch.Tensor:
        """(B, H, N, D) latent history + normalised actions (B, T, A) -> predicted (B, T, N, D) (eq. 2)."""
        if not self._use_fast() and self.inference_chunk is None:
            return self.transition.rollout(z_history, actions, past_actions)
        return self.rollout_with_novelty(z_history, actions, past_actions, novelty=False)[0]

    def novelty(self, z: torch.Tensor) -> torch.Tensor:
        """VAE reconstruction MSE per latent (eq. 3): (B, N, D) -> (B,), (B, T, N, D) -> (B, T)."""
        if not self._use_fast():
            return self.vae.score(z)
        return self._novelty_fast(self._fast_modules()[1], z)

    def rollout_with_novelty(
        self,
        z_history: torch.Tensor,
        actions: torch.Tensor,
        past_actions: torch.Tensor | None = None,
        *,
        novelty: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``rollout`` and ``novelty`` of its predictions in one pass, chunk by chunk.

        (B, H, N, D), (B, T, A) [, (B, H-1, A)] -> z (B, T, N, D) float32, L_r (B, T) float32
        (None with ``novelty=False``). Each chunk of ``inference_chunk`` trajectories is rolled
        out and scored while its latents are still in cache, and the reduced-precision
        latents go to the VAE without a round trip through float32. L_r is the score of
        :attr:`novelty_source`: the VAE's, or the dropout disagreement of the same chunk.
        """
        fast = self._use_fast()
        predictor, vae = self._fast_modules() if fast else (self.transition, self.vae)
        z_out, nov_out = [], []
        for part in self._chunks(actions.shape[0]):
            past = past_actions[part] if past_actions is not None else None
            z = predictor.rollout(z_history[part], actions[part], past)
            if novelty and self.novelty_source == "dropout":
                nov_out.append(self._dropout_disagreement(z_history[part], actions[part], past))
            elif novelty:
                nov_out.append(self._novelty_fast(vae, z) if fast else vae.score(z))
            z_out.append(z.float())
        z_pred = z_out[0] if len(z_out) == 1 else torch.cat(z_out)
        if not novelty:
            return z_pred, None
        return z_pred, nov_out[0] if len(nov_out) == 1 else torch.cat(nov_out)

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents (B, [T,] N, D) -> uint8 images (B, [T,] S, S, 3)."""
        lead = z.shape[:-2]
        images = self.decoder(z.reshape(-1, *self.latent_shape))
        return to_uint8_images(images).reshape(*lead, *images.shape[-2:], 3)

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Scene units -> z-scored model-step actions, (..., A)."""
        return (actions - self.action_mean) / self.action_std

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Z-scored model-step actions -> scene units, (..., A)."""
        return actions * self.action_std + self.action_mean
