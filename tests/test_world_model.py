import json

import numpy as np
import pytest
import torch

from wmvae.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from wmvae.config import WorldModelConfig, tiny_config
from wmvae.models.disagreement import DROPOUT_SEED, SharedMaskDropout, dropout_predictor
from wmvae.world_model import WorldModel

pytestmark = pytest.mark.unit


def test_facade_verbs_and_shapes(tiny_model):
    images = np.random.default_rng(0).integers(0, 255, (2, 70, 90, 3), dtype=np.uint8)
    z = tiny_model.encode(images)
    n, d = tiny_model.latent_shape
    assert z.shape == (2, n, d) and z.dtype == torch.float32
    history = z[:, None]
    actions = torch.randn(2, 4, tiny_model.step_action_dim)
    with torch.no_grad():
        pred = tiny_model.rollout(history, actions)
        assert pred.shape == (2, 4, n, d)
        assert tiny_model.novelty(pred).shape == (2, 4)
        assert tiny_model.novelty(z).shape == (2,)
    frames = tiny_model.decode(pred)
    size = tiny_model.config.encoder.image_size
    assert frames.shape == (2, 4, size, size, 3) and frames.dtype == torch.uint8


def test_action_normalisation_round_trip(tiny_model):
    tiny_model.set_action_stats(torch.tensor([0.1, -0.2, 0.3, 0.0]), torch.tensor([0.5, 2.0, 1.0, 0.1]))
    a = torch.randn(3, 5, 4)
    torch.testing.assert_close(tiny_model.denormalize_actions(tiny_model.normalize_actions(a)), a)


def test_config_round_trip_is_json():
    cfg = tiny_config()
    again = WorldModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    with pytest.raises(ValueError, match="unknown"):
        WorldModelConfig.from_dict({**cfg.to_dict(), "surprise": 1})


def _trained_like(model):
    """Perturb every trainable parameter so a round trip cannot pass by re-initialisation."""
    with torch.no_grad():
        for p in list(model.transition.parameters()) + list(model.vae.parameters()) + list(model.decoder.parameters()):
            p.add_(torch.randn_like(p) * 0.01)
    model.set_action_stats(torch.ones(4) * 0.2, torch.ones(4) * 0.3)
    model.set_action_bounds([0, 0, 0, 0], [1, 1, 1, 1])
    return model


def test_checkpoint_round_trip(tiny_model, tmp_path):
    model = _trained_like(tiny_model)
    save_checkpoint(model, tmp_path / "run")
    loaded = load_checkpoint(tmp_path / "run")
    z = torch.randn(2, 1, *model.latent_shape)
    a = torch.randn(2, 3, 4)
    with torch.no_grad():
        torch.testing.assert_close(loaded.rollout(z, a), model.rollout(z, a))
        torch.testing.assert_close(loaded.novelty(z[:, 0]), model.novelty(z[:, 0]))
        torch.testing.assert_close(loaded.decoder(z[:, 0]), model.decoder(z[:, 0]))
    torch.testing.assert_close(loaded.action_std, model.action_std)
    assert loaded.config.encoder_weights_source.startswith("random")
    assert loaded.config.encoder_weights_sha256 == model.encoder.weights_sha256


def test_missing_and_corrupt_checkpoints_give_clear_errors(tiny_model, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")
    run = save_checkpoint(tiny_model, tmp_path / "run")
    (run / "vae.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="vae.safetensors is corrupt"):
        load_checkpoint(run)
    (run / "vae.safetensors").unlink()
    with pytest.raises(CheckpointError, match="vae.safetensors is missing"):
        load_checkpoint(run)
    assert load_checkpoint(run, parts=("transition",)) is not None
    (run / "config.json").write_text("{ not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(run)


def test_parts_of_different_runs_do_not_mix(tmp_path):
    torch.manual_seed(0)
    a = WorldModel.build(tiny_config())
    other_cfg = tiny_config()
    other_cfg.encoder.seed = 1  # another encoder: another sha256
    b = WorldModel.build(other_cfg)
    save_checkpoint(a, tmp_path / "a")
    save_checkpoint(b, tmp_path / "b")
    (tmp_path / "a" / "vae.safetensors").write_bytes((tmp_path / "b" / "vae.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="does not fit this checkpoint"):
        load_checkpoint(tmp_path / "a")


def test_mismatched_architecture_is_reported(tiny_model, tmp_path):
    run = save_checkpoint(tiny_model, tmp_path / "run")
    cfg = json.loads((run / "config.json").read_text())
    cfg["predictor"]["depth"] = 3
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="does not match the architecture"):
        load_checkpoint(run)


def test_encoder_weights_mismatch_is_reported(tiny_model, tmp_path):
    run = save_checkpoint(tiny_model, tmp_path / "run")
    cfg = json.loads((run / "config.json").read_text())
    cfg["encoder"]["seed"] = 7  # rebuilds another random encoder than the recorded one
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="differ from the ones this model was trained on"):
        load_checkpoint(run)


# --- novelty source: the predictor's dropout disagreement --------------------------------------
def _rollout_inputs(model, batch=3, steps=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    n, d = model.latent_shape
    return torch.randn(batch, model.history, n, d, generator=g), torch.randn(batch, steps, model.step_action_dim, generator=g)


def test_dropout_source_scores_the_disagreement_and_keeps_the_prediction(tiny_model):
    zh, a = _rollout_inputs(tiny_model)
    with torch.no_grad():
        z_vae, nov_vae = tiny_model.rollout_with_novelty(zh, a)
        tiny_model.set_novelty_source("dropout", 4)
        z, nov = tiny_model.rollout_with_novelty(zh, a)
        _, again = tiny_model.rollout_with_novelty(zh, a)
    assert tiny_model.novelty_source == "dropout" and tiny_model.dropout_samples == 4
    torch.testing.assert_close(z, z_vae, rtol=0, atol=0)  # the goal cost's prediction is the same
    assert nov.shape == (3, 4) and bool((nov > 0).all())
    assert not torch.equal(nov, nov_vae)
    torch.testing.assert_close(nov, again, rtol=0, atol=0)  # seeded masks: the same inputs score the same
    assert not tiny_model.transition.training  # the model's own mode is never switched

    # The disagreement is the variance over S dropout rollouts, computed here the long way.
    net = dropout_predictor(tiny_model.transition)
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(DROPOUT_SEED)
        draws = torch.stack([net.rollout(zh, a) for _ in range(4)])
    torch.testing.assert_close(nov, draws.var(dim=0).mean(dim=(-2, -1)), rtol=1e-4, atol=1e-7)

    # Each draw is one sub-network for the whole batch: a row scores the same alone.
    with torch.no_grad():
        alone = tiny_model.rollout_with_novelty(zh[1:2], a[1:2])[1]
    torch.testing.assert_close(alone, nov[1:2], rtol=1e-4, atol=1e-8)

    tiny_model.set_novelty_source("vae")
    with torch.no_grad():
        torch.testing.assert_close(tiny_model.rollout_with_novelty(zh, a)[1], nov_vae, rtol=0, atol=0)


def test_dropout_disagreement_follows_the_loaded_weights(tiny_model):
    zh, a = _rollout_inputs(tiny_model)
    tiny_model.set_novelty_source("dropout", 2)
    with torch.no_grad():
        before = tiny_model.rollout_with_novelty(zh, a)[1]
        state = {k: v * 1.5 if k.startswith("transition.") and v.is_floating_point() else v
                 for k, v in tiny_model.state_dict().items()}
        tiny_model.load_state_dict(state)
        after = tiny_model.rollout_with_novelty(zh, a)[1]
    assert not torch.allclose(before, after)


@pytest.mark.parametrize("source, samples, match", [
    ("ensemble", 4, "one of vae, dropout"),
    ("dropout", 1, "integer >= 2"),
    ("dropout", True, "integer >= 2"),
    ("dropout", 2.5, "integer >= 2"),
])
def test_bad_novelty_sources_raise_naming_the_value(tiny_model, source, samples, match):
    with pytest.raises(ValueError, match=match):
        tiny_model.set_novelty_source(source, samples)
    assert tiny_model.novelty_source == "vae"


def test_dropout_source_needs_a_predictor_trained_with_dropout():
    cfg = tiny_config()
    cfg.predictor.dropout = cfg.predictor.emb_dropout = 0.0
    model = WorldModel.build(cfg).eval()
    with pytest.raises(ValueError, match="dropout > 0"):
        model.set_novelty_source("dropout", 4)


def test_the_dropout_copy_shares_one_mask_over_the_batch_and_leaves_the_model_alone(tiny_model):
    net = dropout_predictor(tiny_model.transition)
    shared = [m for m in net.modules() if isinstance(m, SharedMaskDropout)]
    assert shared and not any(isinstance(m, torch.nn.Dropout) for m in net.modules())
    assert not any(isinstance(m, SharedMaskDropout) for m in tiny_model.transition.modules())
    x = torch.ones(5, 7, 11)
    y = shared[0](x)
    assert bool((y == y[:1]).all()) and 0 < int((y[0] == 0).sum()) < 77
