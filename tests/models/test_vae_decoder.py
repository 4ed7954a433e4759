import pytest
import torch

from wmvae.config import DecoderConfig, VAEConfig
from wmvae.models.decoder import ImageDecoder, to_uint8_images
from wmvae.models.vae import NoveltyVAE

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("side", [4, 7, 8, 14])
def test_vae_shapes_on_odd_and_even_grids(side):
    vae = NoveltyVAE((side * side, 6), VAEConfig(hidden_channels=[8, 8, 4], latent_channels=3)).eval()
    z = torch.randn(2, side * side, 6)
    recon, mu, logvar = vae(z)
    assert recon.shape == z.shape and mu.shape == logvar.shape
    assert vae.score(z).shape == (2,)
    assert vae.score(torch.randn(2, 3, side * side, 6)).shape == (2, 3)


def test_score_is_deterministic():
    vae = NoveltyVAE((16, 4), VAEConfig(hidden_channels=[8, 4], latent_channels=2))
    vae.train()  # even in train mode the score uses the posterior mean
    z = torch.randn(3, 16, 4)
    torch.testing.assert_close(vae.score(z), vae.score(z))


def test_fitted_vae_scores_far_latents_higher():
    torch.manual_seed(0)
    # In-distribution latents: a low-dimensional family (2 factors) plus small noise.
    basis = torch.randn(2, 16 * 4)

    def sample(n):
        return (torch.randn(n, 2) @ basis).reshape(n, 16, 4) + 0.05 * torch.randn(n, 16, 4)

    train = sample(512)
    vae = NoveltyVAE((16, 4), VAEConfig(hidden_channels=[32, 16], latent_channels=4, beta=1e-4))
    vae.set_input_stats(train)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    first = None
    for step in range(300):
        batch = train[torch.randint(0, 512, (64,))]
        loss = vae.loss(batch)["loss"]
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first
    vae.eval()
    in_dist = vae.score(sample(128))
    far = vae.score(torch.randn(128, 16, 4) * train.std())
    assert far.median() > 3 * in_dist.median()


def test_decoder_output_size_and_uint8():
    dec = ImageDecoder(latent_dim=6, output_size=56, cfg=DecoderConfig(channels=8, residual_blocks=1, residual_channels=4, upsamples=2))
    out = dec(torch.randn(2, 16, 6))
    assert out.shape == (2, 3, 56, 56)
    images = to_uint8_images(out)
    assert images.shape == (2, 56, 56, 3) and images.dtype == torch.uint8
