import pytest
import torch

from wmvae.config import PredictorConfig
from wmvae.models.predictor import TransitionModel, frame_causal_mask

pytestmark = pytest.mark.unit
CFG = PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, action_emb_dim=4)


def test_forward_and_rollout_shapes():
    model = TransitionModel((9, 12), step_action_dim=4, history=2, cfg=CFG).eval()
    z = torch.randn(3, 2, 9, 12)
    a = torch.randn(3, 2, 4)
    assert model(z, a).shape == (3, 2, 9, 12)
    assert model.rollout(z, torch.randn(3, 5, 4)).shape == (3, 5, 9, 12)


def test_frame_causal_mask_blocks():
    mask = frame_causal_mask(3, 2)
    assert mask.shape == (6, 6)
    assert mask[0, 1] and not mask[0, 2] and mask[5, 0]
    assert frame_causal_mask(1, 4) is None


def test_later_frame_does_not_change_earlier_predictions():
    torch.manual_seed(0)
    model = TransitionModel((4, 8), step_action_dim=4, history=3, cfg=CFG).eval()
    z = torch.randn(1, 3, 4, 8)
    a = torch.randn(1, 3, 4)
    out = model(z, a)
    z2, a2 = z.clone(), a.clone()
    z2[:, 2] += 5.0
    a2[:, 2] += 5.0
    out2 = model(z2, a2)
    torch.testing.assert_close(out[:, :2], out2[:, :2])
    assert not torch.allclose(out[:, 2], out2[:, 2])


def test_eval_is_deterministic_and_train_uses_dropout():
    model = TransitionModel((4, 8), 4, 1, PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=16, action_emb_dim=4, dropout=0.5, emb_dropout=0.5))
    z, a = torch.randn(2, 1, 4, 8), torch.randn(2, 1, 4)
    model.eval()
    torch.testing.assert_close(model(z, a), model(z, a))
    model.train()
    assert not torch.allclose(model(z, a), model(z, a))


def test_bad_shapes_raise_clear_errors():
    model = TransitionModel((4, 8), 4, 1, CFG)
    with pytest.raises(ValueError, match="latent shape"):
        model(torch.randn(1, 1, 5, 8), torch.randn(1, 1, 4))
    with pytest.raises(ValueError, match="H=1"):
        model.rollout(torch.randn(1, 2, 4, 8), torch.randn(1, 3, 4))


def _normalised_pair(predict_delta: bool) -> tuple[TransitionModel, TransitionModel, torch.Tensor]:
    """A predictor with latent normalisation, the same weights without it, and its training latents."""
    torch.manual_seed(0)
    cfg = PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, action_emb_dim=4, predict_delta=predict_delta)
    plain = TransitionModel((9, 12), step_action_dim=4, history=1, cfg=cfg).eval()
    for p in plain.norm.parameters():  # a trained-looking output layer (predict_delta zeroes it)
        torch.nn.init.normal_(p)
    normalised = TransitionModel((9, 12), step_action_dim=4, history=1, cfg=PredictorConfig(**{**cfg.__dict__, "normalize_latents": True}))
    normalised.load_state_dict(plain.state_dict(), strict=False)
    # Latents that are mostly a fixed frame, as a thin object on a plain floor gives.
    latents = 3.0 + torch.randn(9, 12) + 0.1 * torch.randn(50, 9, 12)
    normalised.set_latent_stats(latents)
    return normalised.eval(), plain, latents


def test_latent_stats_are_the_mean_latent_and_the_spread_about_it():
    model, _, latents = _normalised_pair(predict_delta=True)
    torch.testing.assert_close(model.latent_center, latents.mean(0))
    expected = (latents - latents.mean(0)).pow(2).mean().sqrt()
    torch.testing.assert_close(model.latent_scale, expected)
    # The statistics travel with the weights (they are what the weights were trained on).
    assert {"latent_center", "latent_scale"} <= set(model.state_dict())
    with pytest.raises(ValueError, match="normalize_latents=False"):
        TransitionModel((9, 12), step_action_dim=4, history=1, cfg=CFG).set_latent_stats(latents)


@pytest.mark.parametrize("predict_delta", [True, False])
def test_normalised_predictor_reads_standardised_latents_and_answers_in_latent_units(predict_delta):
    model, plain, latents = _normalised_pair(predict_delta)
    center, scale = model.latent_center, model.latent_scale
    z, a = latents[:4, None], torch.randn(4, 1, 4)
    with torch.no_grad():
        out = plain((z - center) / scale, a)  # the same network on the standardised input
        expected = z + (out - (z - center) / scale) * scale if predict_delta else center + out * scale
        torch.testing.assert_close(model(z, a), expected, rtol=1e-5, atol=1e-5)
