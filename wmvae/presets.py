"""Named world models: ``tiny`` (tests, seconds), ``cpu`` (2-core laptop, minutes),
``cpu-dinowm`` (the cpu sizes with DINO-WM's architecture), ``cpu-resnet`` (the cpu sizes on
a ResNet-18 backbone with a fully connected VAE: the paper's Table II ablation) and ``paper``
(DINO-WM exactly, a GPU). Training schedules for each live in :mod:`wmvae.training.config`.

``cpu`` differs from DINO-WM in one measured way (docs/world-model.md): the predictor
outputs the change of the latent (``predict_delta``). With DINO-WM's next-latent output a
model trained on the paper's Granular data predicts worse than copying the last latent and
ranks the recorded action 19.5th of 64; with the change it beats copying and ranks it 2nd.
The per-patch action encoding (``action_encoding='patch'``) ranks actions still better but
made MPC worse, so it is an option, not the preset.
"""

from __future__ import annotations

from wmvae.config import DecoderConfig, EncoderConfig, PredictorConfig, VAEConfig, WorldModelConfig, tiny_config


def world_model_preset(name: str, *, scene: str = "granular", encoder_weights: str = "official") -> WorldModelConfig:
    """The world-model config of preset ``name`` for ``scene``."""
    if name == "tiny":
        cfg = tiny_config(scene)
        if encoder_weights != "official":
            cfg.encoder.weights = encoder_weights
        return cfg
    if name in ("cpu", "cpu-dinowm"):
        # 112 px -> 8 x 8 = 64 patches of ViT-S: 4x fewer tokens than DINO-WM, a predictor
        # about a fifth of its size, so that planning and training fit a 2-core CPU.
        dinowm = name == "cpu-dinowm"
        return WorldModelConfig(
            scene=scene,
            encoder=EncoderConfig(name="dinov2_vits14", weights=encoder_weights, image_size=112),
            predictor=PredictorConfig(
                depth=4, heads=8, dim_head=32, mlp_dim=768,
                predict_delta=not dinowm,
            ),
            vae=VAEConfig(hidden_channels=[128, 64], latent_channels=16),
            decoder=DecoderConfig(channels=64, residual_blocks=2, residual_channels=32, upsamples=4),
        )
    if name == "cpu-resnet":
        # The paper's backbone ablation (Table II) at the cpu sizes: ResNet-18 layer4 features of
        # 112 px images (4 x 4 tokens of 512) for the same predictor, and a fully connected VAE.
        return WorldModelConfig(
            scene=scene,
            encoder=EncoderConfig(name="resnet18", weights=encoder_weights, image_size=112),
            predictor=PredictorConfig(depth=4, heads=8, dim_head=32, mlp_dim=768, predict_delta=True),
            vae=VAEConfig(kind="fc", hidden_channels=[512, 128], latent_channels=32),
            decoder=DecoderConfig(channels=64, residual_blocks=2, residual_channels=32, upsamples=5),
        )
    if name == "paper":
        # DINO-WM: ViT-S/14 on 196 px -> 14 x 14 = 196 patches, predictor depth 6, 16 heads x 64.
        return WorldModelConfig(
            scene=scene,
            encoder=EncoderConfig(name="dinov2_vits14", weights=encoder_weights, image_size=196),
            predictor=PredictorConfig(depth=6, heads=16, dim_head=64, mlp_dim=2048),
            vae=VAEConfig(hidden_channels=[256, 128], latent_channels=32),
            decoder=DecoderConfig(channels=128, residual_blocks=2, residual_channels=64, upsamples=4),
        )
    raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")


PRESETS = ("tiny", "cpu", "cpu-dinowm", "cpu-resnet", "paper")
