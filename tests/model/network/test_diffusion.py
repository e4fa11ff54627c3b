import math

import pytest
import torch

from model.network.config import DiffusionConfig
from model.network.diffusion import dsm_loss, marginal_std, noise_scales, perturb, sample_times
from model.se3 import random_rotation, so3_log


def test_marginal_std_values():
    assert float(marginal_std(torch.tensor(1.0))) == pytest.approx(0.73553, abs=1e-5)
    assert float(marginal_std(torch.tensor(1e-5))) == pytest.approx(0.003162, abs=1e-5)
    assert float(marginal_std(torch.tensor(0.5))) == pytest.approx(0.6006, abs=1e-4)


@pytest.mark.parametrize("config", [DiffusionConfig(), DiffusionConfig(rotation_scale=2.0, translation_scale=0.15)])
def test_dsm_loss_vanishes_for_the_exact_gaussian_score(config):
    """The exact score of the perturbation kernel, computed from the poses alone, gives ~0 loss."""
    gen = torch.Generator().manual_seed(0)
    n = 4096
    R = random_rotation(n, gen, dtype=torch.float64)
    t = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    time = sample_times(n, config, gen).double()
    R_noisy, t_noisy, z = perturb(R, t, time, config, gen)
    std = noise_scales(time, config)
    # Gaussian on the tangent space: score = −ε / std², with ε read back from the poses.
    eps = torch.cat([t_noisy - t, so3_log(R.transpose(1, 2) @ R_noisy)], dim=1)
    score = -eps / std**2
    # Rotations past π wrap around; the kernel's log is ambiguous there, so leave them out.
    unwrapped = (std[:, 3] * z[:, 3:].norm(dim=1)) < math.pi - 1e-3
    loss = dsm_loss((std * score)[unwrapped], z[unwrapped])
    assert float(loss.total) < 1e-12
    # ...and predicting zero costs 1 per dimension.
    zero = dsm_loss(torch.zeros_like(z), z)
    assert float(zero.translation) == pytest.approx(1.0, abs=0.05)
    assert float(zero.rotation) == pytest.approx(1.0, abs=0.05)
    assert float(zero.total) == pytest.approx(6.0, abs=0.3)


def test_perturbation_std_matches_schedule():
    config = DiffusionConfig(translation_scale=0.5)
    gen = torch.Generator().manual_seed(1)
    n = 20000
    time = torch.full((n,), 0.3)
    _, t_noisy, _ = perturb(torch.eye(3).expand(n, 3, 3), torch.zeros(n, 3), time, config, gen)
    assert float(t_noisy.std()) == pytest.approx(0.5 * float(marginal_std(torch.tensor(0.3))), rel=0.03)


def test_rotation_weight_scales_only_the_rotation_terms():
    z = torch.randn(64, 6)
    base, heavy = dsm_loss(torch.zeros(64, 6), z), dsm_loss(torch.zeros(64, 6), z, rotation_weight=3.0)
    assert float(heavy.total) == pytest.approx(3 * float(base.translation) + 9 * float(base.rotation), rel=1e-6)
