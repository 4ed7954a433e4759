import os

import pytest
import torch

# Tests run on 2 shared cores: one intra-op thread keeps them predictable.
torch.set_num_threads(int(os.environ.get("WMVAE_TEST_THREADS", "1")))


@pytest.fixture
def tiny_model():
    """An untrained tiny world model (random-init dim-32 encoder, 56 px -> 16 patches)."""
    from wmvae.config import tiny_config
    from wmvae.world_model import WorldModel

    torch.manual_seed(0)
    return WorldModel.build(tiny_config()).eval()
