"""The fused VN-ReLU of model/vn.py against the definition of Deng et al. 2021 (Vector Neurons),
written here on its own, and the rotation equivariance of the layers built on it."""
import torch

from model.se3 import random_rotation
from model.vn import VNLinearReLU, VNReLU, vn_relu


def vn_relu_by_definition(q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Per channel, the feature vector ``q`` where ``<q, k> ≥ 0``, else ``q`` less its component along
    the direction ``k``: ``q − <q, k/|k|> k/|k|``. ``q, k (..., 3, C) -> (..., 3, C)``, xyz second to
    last. No negative slope: the network's VN-ReLU has none."""
    unit = k / torch.linalg.vector_norm(k, dim=-2, keepdim=True)
    along = (q * unit).sum(-2, keepdim=True)  # <q, k/|k|>, (..., 1, C)
    return torch.where(along >= 0, q, q - along * unit)


def assert_is_the_definition(out: torch.Tensor, q: torch.Tensor, k: torch.Tensor) -> None:
    """``out`` the definition's up to the fused form's guard: it divides by ``|k|² + 1e-6`` where the
    definition divides by ``|k|²``, which moves a vector by at most ``|q|·1e-6/|k|²``."""
    expected = vn_relu_by_definition(q, k)
    guard = torch.linalg.vector_norm(q, dim=-2, keepdim=True) * 1e-6 / (k * k).sum(-2, keepdim=True)
    assert ((out - expected).abs() <= guard + 1e-12).all(), (out - expected).abs().max()


def feature_and_direction(*lead: int, channels: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A random ``q`` and ``k``, ``(*lead, 3, C)`` float64, the directions 0.5-2 long."""
    gen = torch.Generator().manual_seed(seed)
    q = torch.randn(*lead, 3, channels, generator=gen, dtype=torch.float64)
    k = torch.nn.functional.normalize(torch.randn(*lead, 3, channels, generator=gen, dtype=torch.float64), dim=-2)
    k = k * (0.5 + 1.5 * torch.rand(*lead, 1, channels, generator=gen, dtype=torch.float64))
    return q, k


def test_the_fused_vn_relu_is_the_definition():
    q, k = feature_and_direction(4, 50)
    out = vn_relu(q, k)
    assert out.shape == q.shape
    kept = (q * k).sum(-2) >= 0  # (4, 50, C)
    assert 0.3 < kept.double().mean() < 0.7  # both branches taken
    assert_is_the_definition(out, q, k)
    # Where it keeps a vector it keeps it to the last bit.
    kept_vectors = kept[..., None, :].expand_as(q)
    assert torch.equal(out[kept_vectors], q[kept_vectors])


def test_the_layers_are_the_definition_after_their_linear_maps():
    torch.manual_seed(0)
    x = torch.randn(3, 20, 3, 6, dtype=torch.float64)
    relu = VNReLU(6).double()
    # nn.Linear over the channel axis: k = U x for each xyz row.
    assert_is_the_definition(relu(x), x, x @ relu.direction.weight.T)
    linear_relu = VNLinearReLU(6, 8).double()
    q, k = x @ linear_relu.map.weight.T, x @ linear_relu.direction.weight.T
    assert 0.2 < ((q * k).sum(-2) >= 0).double().mean() < 0.8
    assert_is_the_definition(linear_relu(x), q, k)


def test_vn_relu_and_its_layers_commute_with_rotations():
    """``f(R q, R k) = R f(q, k)``, and ``f(R x) = R f(x)`` for the layers: only the channels mix."""
    q, k = feature_and_direction(2, 30, channels=8, seed=1)
    R = random_rotation(2, torch.Generator().manual_seed(2), dtype=torch.float64)[:, None]  # one a cloud
    torch.testing.assert_close(vn_relu(R @ q, R @ k), R @ vn_relu(q, k), rtol=1e-9, atol=1e-9)
    torch.manual_seed(3)
    for layer in (VNReLU(8).double(), VNLinearReLU(8, 5).double()):
        torch.testing.assert_close(layer(R @ q), R @ layer(q), rtol=1e-9, atol=1e-9)
