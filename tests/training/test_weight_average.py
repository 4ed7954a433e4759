"""The moving average of the transition model's weights (``--ema-decay``): its arithmetic, what
the checkpoint holds, and resuming with it."""

import json

import pytest
import torch
from safetensors.torch import load_file

from wmvae.config import tiny_config
from wmvae.training import TrainConfig, train, train_preset
from wmvae.training.fit import holding_average, moving_average
from wmvae.training.state import load_stage

pytestmark = pytest.mark.unit


def test_the_average_ramps_its_decay_up_from_the_first_update():
    layer = torch.nn.Linear(1, 1, bias=False)
    averaged = moving_average(layer, decay=0.5)
    expected = None
    for n, value in enumerate([4.0, 2.0, 1.0, -3.0]):
        with torch.no_grad():
            layer.weight.fill_(value)
        averaged.update_parameters(layer)
        if expected is None:
            expected = value  # the first update copies
        else:
            d = min(0.5, (1 + n) / (10 + n))
            expected = d * expected + (1 - d) * value
        assert float(averaged.module.weight.detach()) == pytest.approx(expected)


def test_holding_the_average_swaps_the_weights_in_and_back():
    layer = torch.nn.Linear(2, 2)
    averaged = moving_average(layer, decay=0.9)
    averaged.update_parameters(layer)
    own = {k: v.clone() for k, v in layer.state_dict().items()}
    with torch.no_grad():
        averaged.module.weight.add_(1.0)
    with holding_average(layer, averaged) as saved:
        torch.testing.assert_close(layer.weight, own["weight"] + 1.0)
        torch.testing.assert_close(saved["weight"], own["weight"])
    torch.testing.assert_close(layer.weight, own["weight"])
    with holding_average(layer, None) as saved:
        assert saved is None


def test_a_decay_outside_zero_to_one_is_refused_by_name():
    with pytest.raises(ValueError, match="ema_decay must be in \\[0, 1\\), got 1.0"):
        TrainConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=-0.1)


def _config(tmp_path, epochs: int) -> TrainConfig:
    cfg = train_preset("tiny")
    cfg.progress = False
    cfg.cache_dir = str(tmp_path / "latents")
    cfg.epochs, cfg.vae_epochs, cfg.decoder_epochs, cfg.ema_decay = epochs, 1, 1, 0.9
    return cfg


def test_the_checkpoint_holds_the_average_and_a_resumed_run_ends_where_a_whole_one_does(tmp_path, tiny_h5):
    whole = train(tiny_h5, tmp_path / "whole", tiny_config(), _config(tmp_path, 2)).run_dir
    state = load_stage(whole, "transition")
    checkpoint = load_file(whole / "transition.safetensors")
    average = {k.removeprefix("module."): v for k, v in state.averaged.items() if k.startswith("module.")}
    changed = 0
    for name, own in state.module.items():
        saved = checkpoint[name]
        torch.testing.assert_close(saved, average[name])
        changed += int(not torch.equal(saved, own))
    assert changed > 0  # the checkpoint is the average, not the weights training stopped at
    assert int(state.averaged["n_averaged"]) == state.epoch * _steps_per_epoch(whole)

    halves = tmp_path / "halves"
    train(tiny_h5, halves, tiny_config(), _config(tmp_path, 1))
    train(tiny_h5, halves, tiny_config(), _config(tmp_path, 2))
    resumed = load_file(halves / "transition.safetensors")
    for name, value in checkpoint.items():
        torch.testing.assert_close(resumed[name], value)


def _steps_per_epoch(run_dir) -> int:
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    transition = [r for r in records if r["stage"] == "transition"]
    return transition[0]["steps"]
