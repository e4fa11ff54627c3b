import dataclasses

import pytest
import torch

from model.network.config import cpu, paper, tiny
from model.network.encoder import VNEncoder, equivariant_latent
from model.se3 import random_rotation
from model.vn import VNLinearReLU


@pytest.mark.parametrize("config", [paper(), cpu(), tiny()], ids=lambda c: c.name)
def test_latent_is_se3_equivariant_in_fp32(config):
    torch.manual_seed(0)
    encoder = VNEncoder(config.encoder).eval()
    # Train-like weights: randomise the zero-initialised residual branches too, otherwise the
    # blocks are identities and the test would not cover them.
    with torch.no_grad():
        for p in encoder.parameters():
            p.copy_(torch.randn_like(p) / p.shape[-1] ** 0.5)
    # A flattened, uneven cloud, like a partial view, in the network's units.
    points = torch.randn(2, config.cloud.points, 3) * torch.tensor([0.2, 0.1, 0.03]) + torch.tensor([0.1, -0.2, 1.4])
    R = random_rotation(2, torch.Generator().manual_seed(1))
    t = torch.tensor([[0.3, -0.1, 0.5], [-1.0, 0.2, 0.1]])
    with torch.no_grad():
        z = equivariant_latent(encoder, points)
        z_moved = equivariant_latent(encoder, points @ R.transpose(1, 2) + t[:, None])
    expected = z @ R.transpose(1, 2) + t[:, None]
    rel = (z_moved - expected).norm() / expected.norm()
    assert rel < 1e-4
    assert z.shape == (2, config.encoder.latent_vectors, 3)


def test_encoder_without_centring_is_not_translation_equivariant():
    """Guards the test above: the centring trick is what makes translations work."""
    torch.manual_seed(0)
    encoder = VNEncoder(tiny().encoder)
    with torch.no_grad():
        for p in encoder.parameters():
            p.copy_(torch.randn_like(p) / p.shape[-1] ** 0.5)
        points = torch.randn(1, 64, 3)
        shift = torch.tensor([0.5, 0.0, 0.0])
        z, z_moved = encoder(points), encoder(points + shift)
    assert (z_moved - (z + shift)).norm() / z.norm() > 1e-2


def test_max_and_mean_pooling_differ_and_both_are_equivariant():
    torch.manual_seed(0)
    points = torch.randn(1, 64, 3)
    R = random_rotation(1, torch.Generator().manual_seed(2))
    latents = {}
    mean = VNEncoder(dataclasses.replace(tiny().encoder, pooling="mean"))
    top = VNEncoder(dataclasses.replace(tiny().encoder, pooling="max"))
    # The same weights but for the max pool's own direction layer: what differs is the pooling.
    missing, unexpected = top.load_state_dict(mean.state_dict(), strict=False)
    assert missing and all(k.startswith("pool.") for k in missing) and not unexpected
    for pooling, enc in (("mean", mean), ("max", top)):
        with torch.no_grad():
            z = equivariant_latent(enc, points)
            z_rot = equivariant_latent(enc, points @ R[0].T)
        assert (z_rot - z @ R[0].T).norm() / z.norm() < 1e-5
        latents[pooling] = z
    # An ignored pooling setting gives exactly 0; measured 6% (the untrained latents share a large
    # common vector), and the max pool spreads its vectors the more.
    assert (latents["max"] - latents["mean"]).norm() > 0.02 * latents["mean"].norm()
    spread = {k: (z - z.mean(1, keepdim=True)).norm() for k, z in latents.items()}
    assert spread["max"] > 2 * spread["mean"]

@pytest.mark.parametrize("c_in, c_out", [(3, 32), (5, 7)])
def test_stem_mean_over_neighbours_equals_the_layer_then_the_mean(c_in, c_out):
    """The stem's Gram-matrix form against the layer it stands for, with both VN-ReLU branches
    taken (random signs), values and gradients (the encoder trains through it)."""
    torch.manual_seed(0)
    layer = VNLinearReLU(c_in, c_out)
    x = torch.randn(2, 40, 16, 3, c_in)
    expected = layer(x).mean(-3)
    got = layer.mean_over_neighbours(x)
    assert got.shape == (2, 40, 3, c_out)
    assert torch.allclose(got, expected, atol=2e-6, rtol=1e-5)
    clamped = (layer.map(x) * layer.direction(x)).sum(-2) < 0
    assert 0.2 < clamped.float().mean() < 0.8
    layer = layer.double()
    small = torch.randn(2, 5, 4, 3, c_in, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(layer.mean_over_neighbours, (small,))
