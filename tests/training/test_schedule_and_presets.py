"""The learning-rate schedule, the encoder's readout depth and the presets' predictor choices."""

import dataclasses
import math

import pytest
import torch

from wmvae.config import EncoderConfig, WorldModelConfig
from wmvae.presets import world_model_preset
from wmvae.training.config import TrainConfig, lr_factor, train_preset
from wmvae.world_model import encoder_from_config

pytestmark = pytest.mark.unit


def test_constant_schedule_keeps_the_rate():
    assert all(lr_factor("constant", s, 100, 10) == 1.0 for s in range(100))


def test_cosine_warms_up_linearly_then_decays_to_the_floor():
    total, warmup = 200, 20
    factors = [lr_factor("cosine", s, total, warmup) for s in range(total)]
    assert factors[0] == pytest.approx(1 / warmup) and factors[warmup - 1] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(factors[warmup:], factors[warmup + 1:]))  # non-increasing after warm-up
    assert lr_factor("cosine", total, total, warmup) == pytest.approx(0.01)
    assert not math.isnan(lr_factor("cosine", 5, 5, 10))  # warm-up longer than the stage


def test_bad_schedule_is_a_clear_error():
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")


def test_readout_depth_changes_the_latents_and_the_name():
    full = encoder_from_config(WorldModelConfig(encoder=EncoderConfig(name="dinov2_tiny", weights="random", image_size=56)))
    shallow = encoder_from_config(WorldModelConfig(encoder=EncoderConfig(name="dinov2_tiny", weights="random", image_size=56, layers=0)))
    x = torch.randn(1, 3, 56, 56)
    assert full.readout_name == "dinov2_tiny" and shallow.readout_name == "dinov2_tiny@0"
    assert not torch.allclose(full(x), shallow(x))
    with pytest.raises(ValueError, match="readout layers"):
        full.set_readout_layers(full.arch.depth + 1)
    with pytest.raises(ValueError, match="encoder.layers"):
        EncoderConfig(layers=-2)


def test_presets_keep_dinowm_available():
    assert world_model_preset("cpu").predictor.predict_delta
    assert not world_model_preset("cpu-dinowm").predictor.predict_delta
    assert not world_model_preset("paper").predictor.predict_delta
    assert world_model_preset("cpu").predictor.action_encoding == "linear"
    assert train_preset("cpu").lr_schedule == "cosine" and train_preset("cpu-dinowm").lr_schedule == "constant"


def test_a_recorded_train_config_drops_retired_fields_and_refuses_set_ones():
    recorded = {**dataclasses.asdict(TrainConfig(epochs=3)), "novelty_other_scene": "", "novelty_scene_frames": 32}
    assert TrainConfig.from_dict(recorded).epochs == 3
    with pytest.raises(ValueError, match="--novelty-other-data"):
        TrainConfig.from_dict({**recorded, "novelty_other_scene": "rope"})
