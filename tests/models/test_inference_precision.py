"""The reduced-precision inference path: agreement with float32, fallback, fused novelty."""

import pytest
import torch

import wmvae.world_model as wm
from wmvae.config import PredictorConfig
from wmvae.models.inference import InferencePredictor, fused_linear_available
from wmvae.models.predictor import TransitionModel

pytestmark = pytest.mark.unit
CFG = PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, action_emb_dim=4)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).norm() / b.float().norm())


@pytest.mark.parametrize("history", [1, 3])
@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("pad", [False, True])
def test_float32_copy_matches_the_module(history, fused, pad):
    # Token dim 12 + 4 = 16, padded to 32: the padded residual stream is the same model.
    torch.manual_seed(0)
    model = TransitionModel((9, 12), step_action_dim=4, history=history, cfg=CFG).eval()
    copy = InferencePredictor(model, torch.float32, fused=fused, pad=pad)
    assert copy.width == (32 if pad else 16)
    z, a = torch.randn(5, history, 9, 12), torch.randn(5, 4, 4)
    with torch.no_grad():
        torch.testing.assert_close(copy.rollout(z, a), model.rollout(z, a), rtol=1e-5, atol=1e-5)


def test_padded_stream_keeps_the_token_mean_in_the_extra_channels():
    # The invariant the padding relies on (see InferencePredictor): after every block the
    # extra channels equal the mean of the real ones, so LayerNorm over all of them is exact.
    torch.manual_seed(0)
    model = TransitionModel((9, 12), step_action_dim=4, history=1, cfg=CFG).eval()
    copy = InferencePredictor(model, torch.float32, fused=False, pad=True)
    with torch.no_grad():
        x = copy._embed(torch.randn(3, 1, 9, 12), torch.randn(3, 1, 4))
        torch.testing.assert_close(x[:, 16:], x[:, :16].mean(-1, keepdim=True).expand(-1, 16))
        attention_output = torch.randn(x.shape[0], CFG.heads * CFG.dim_head)
        x = copy._linear_add(attention_output, x, *copy.blocks[0]["out"])
    real, extra = x[:, :16], x[:, 16:]
    torch.testing.assert_close(extra, real.mean(-1, keepdim=True).expand_as(extra), rtol=1e-5, atol=1e-5)


def test_padding_is_skipped_when_the_width_is_aligned():
    model = TransitionModel((9, 28), step_action_dim=4, history=1, cfg=CFG).eval()  # 28 + 4 = 32
    assert InferencePredictor(model, torch.float32, fused=False, pad=True).width == 32


@pytest.mark.parametrize("fused", [False, True])
def test_bfloat16_copy_agrees_with_float32(fused):
    # bf16 keeps 8 mantissa bits (relative rounding 2^-9 = 0.2 percent per op); through 2 blocks
    # and a 4-step rollout the error stays at the percent level.
    torch.manual_seed(0)
    model = TransitionModel((9, 12), step_action_dim=4, history=1, cfg=CFG).eval()
    copy = InferencePredictor(model, torch.bfloat16, fused=fused)
    z, a = torch.randn(6, 1, 9, 12), torch.randn(6, 4, 4)
    with torch.no_grad():
        out = copy.rollout(z, a)
        assert out.dtype == torch.bfloat16
        assert _rel(out, model.rollout(z, a)) < 3e-2


def test_fused_is_off_where_unavailable():
    assert not fused_linear_available("meta")


def test_world_model_bfloat16_rollout_and_novelty_agree(tiny_model):
    n, d = tiny_model.latent_shape
    z = torch.randn(8, tiny_model.history, n, d)
    a = torch.randn(8, 3, tiny_model.step_action_dim)
    with torch.no_grad():
        ref_z, ref_nov = tiny_model.rollout(z, a), tiny_model.novelty(tiny_model.rollout(z, a))
        assert tiny_model.set_inference_dtype("bfloat16") == torch.bfloat16
        fast_z, fast_nov = tiny_model.rollout_with_novelty(z, a)
    assert fast_z.dtype == torch.float32 and fast_nov.dtype == torch.float32
    assert _rel(fast_z, ref_z) < 3e-2
    assert _rel(fast_nov, ref_nov) < 5e-2
    # Training and autograd always see the float32 modules.
    tiny_model.train()
    assert tiny_model._use_fast() is False
    tiny_model.eval()
    tiny_model.set_inference_dtype("float32")
    with torch.no_grad():
        torch.testing.assert_close(tiny_model.rollout(z, a), ref_z)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
@pytest.mark.parametrize("chunk", [None, 3])
def test_rollout_with_novelty_equals_rollout_then_novelty(tiny_model, precision, chunk):
    n, d = tiny_model.latent_shape
    z = torch.randn(7, tiny_model.history, n, d)
    a = torch.randn(7, 4, tiny_model.step_action_dim)
    tiny_model.set_inference_dtype(precision, chunk=chunk)
    with torch.no_grad():
        z_pred, nov = tiny_model.rollout_with_novelty(z, a)
        z_sep = tiny_model.rollout(z, a)
        nov_sep = tiny_model.novelty(z_sep)
    assert z_pred.shape == (7, 4, n, d) and nov.shape == (7, 4)
    torch.testing.assert_close(z_pred, z_sep, rtol=1e-6, atol=1e-6)
    # The fused pass scores the bf16 latents directly; the separate call gets them via float32,
    # which represents every bf16 value exactly, so both score the same numbers.
    torch.testing.assert_close(nov, nov_sep, rtol=1e-5, atol=1e-6)


def test_chunking_does_not_change_float32_results(tiny_model):
    n, d = tiny_model.latent_shape
    z = torch.randn(10, tiny_model.history, n, d)
    a = torch.randn(10, 3, tiny_model.step_action_dim)
    with torch.no_grad():
        whole = tiny_model.rollout_with_novelty(z, a)
        tiny_model.set_inference_dtype("float32", chunk=4)
        parts = tiny_model.rollout_with_novelty(z, a)
    torch.testing.assert_close(parts[0], whole[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(parts[1], whole[1], rtol=1e-5, atol=1e-6)


def test_auto_falls_back_to_float32_without_fast_bf16(tiny_model, monkeypatch):
    monkeypatch.setattr(wm, "fast_bf16_available", lambda device: False)
    assert tiny_model.set_inference_dtype("auto") == torch.float32
    monkeypatch.setattr(wm, "fast_bf16_available", lambda device: True)
    assert tiny_model.set_inference_dtype("auto") == torch.bfloat16


def test_cpu_detection_reads_the_flags(monkeypatch):
    monkeypatch.setattr(wm, "_cpu_flags", lambda: {"avx2", "fma"})
    assert wm.fast_bf16_available("cpu") is False
    monkeypatch.setattr(wm, "_cpu_flags", lambda: {"avx512f", "amx_bf16"})
    assert wm.fast_bf16_available("cpu") is True
    monkeypatch.setattr(wm, "_cpu_flags", lambda: {"avx512_bf16"})
    assert wm.fast_bf16_available("cpu") is True
    assert wm.fast_bf16_available("meta") is False


def test_bad_precision_is_rejected(tiny_model):
    with pytest.raises(ValueError, match="precision"):
        tiny_model.set_inference_dtype("float16x")
    with pytest.raises(ValueError, match="chunk"):
        tiny_model.set_inference_dtype("float32", chunk=0)


def test_copies_are_rebuilt_after_new_weights(tiny_model):
    n, d = tiny_model.latent_shape
    z, a = torch.randn(2, tiny_model.history, n, d), torch.randn(2, 2, tiny_model.step_action_dim)
    tiny_model.set_inference_dtype("bfloat16")
    with torch.no_grad():
        before = tiny_model.rollout(z, a)
        state = {k: v + 0.1 if v.is_floating_point() else v for k, v in tiny_model.state_dict().items()}
        tiny_model.load_state_dict(state)
        after = tiny_model.rollout(z, a)
    assert not torch.allclose(before, after)


@pytest.mark.parametrize("predict_delta", [True, False])
@pytest.mark.parametrize("fused", [False, True])
def test_copy_of_a_normalised_predictor_matches_the_module(predict_delta, fused):
    torch.manual_seed(0)
    cfg = PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, action_emb_dim=4, predict_delta=predict_delta,
                          normalize_latents=True)
    model = TransitionModel((9, 12), step_action_dim=4, history=1, cfg=cfg).eval()
    for p in model.norm.parameters():
        torch.nn.init.normal_(p)
    model.set_latent_stats(2.0 + 0.2 * torch.randn(40, 9, 12))
    z, a = 2.0 + 0.2 * torch.randn(5, 1, 9, 12), torch.randn(5, 3, 4)
    with torch.no_grad():
        torch.testing.assert_close(InferencePredictor(model, torch.float32, fused=fused).rollout(z, a), model.rollout(z, a),
                                   rtol=1e-5, atol=1e-5)
