"""SO(3) and SE(3) maths in the ``[t, ω]`` convention, as pure torch functions.

A pose is a pair ``(R, t)``: ``R`` of shape ``(..., 3, 3)`` and ``t`` of shape ``(..., 3)``. It maps
object coordinates to camera coordinates, ``x_cam = R @ x_obj + t``. Its 6-vector is
``[t, ω]``, translation first, where ``ω`` is the axis-angle of ``R`` with ``|ω| ≤ π``. As in the
paper, the group is treated as SO(3) × R³: rotation and translation exponentiate independently.

Example:
    >>> omega = torch.tensor([0.0, 0.0, torch.pi / 2])
    >>> R = so3_exp(omega)
    >>> torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    True
    >>> torch.allclose(so3_log(R), omega, atol=1e-6)
    True
"""
from __future__ import annotations

import torch

# Below this angle the closed forms lose precision; their Taylor series take over.
SMALL_ANGLE = 1e-4


def hat(v: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix of ``v``: ``hat(v) @ x == cross(v, x)``. ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [zero, -z, y, z, zero, -x, -y, x, zero], dim=-1
    ).reshape(*v.shape[:-1], 3, 3)


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. ``omega (..., 3)`` axis-angle -> ``R (..., 3, 3)``."""
    theta2 = (omega * omega).sum(-1, keepdim=True)
    theta = theta2.clamp_min(1e-24).sqrt()
    small = theta < SMALL_ANGLE
    # a = sin θ / θ, b = (1 − cos θ) / θ², with series near 0 to avoid 0/0.
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    K = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(K.shape)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`so3_exp`. ``R (..., 3, 3) -> omega (..., 3)`` with ``|omega| ≤ π``.

    Near ``θ = π`` the antisymmetric part vanishes, so the axis is read from the symmetric part
    ``(R + I) / 2 = n nᵀ`` instead; its sign is fixed by the (small) antisymmetric part.
    """
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    vee = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1
    )
    sin = torch.sin(theta)
    small = theta < SMALL_ANGLE
    # θ / (2 sin θ), with its series near 0.
    scale = torch.where(small, 0.5 + theta * theta / 12.0, theta / (2.0 * sin.clamp_min(1e-12)))
    omega = scale[..., None] * vee

    near_pi = theta > torch.pi - 1e-3
    if near_pi.any():
        sym = (R + R.transpose(-1, -2)) / 2.0
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        nn_t = (sym + eye) / 2.0  # = n nᵀ at θ = π
        diag = torch.diagonal(nn_t, dim1=-2, dim2=-1)
        col = diag.argmax(-1)
        n = torch.gather(nn_t, -1, col[..., None, None].expand(*col.shape, 3, 1)).squeeze(-1)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.where((n * vee).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
        omega = torch.where(near_pi[..., None], sign * n * theta[..., None], omega)
    return omega


def se3_exp(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``x = [t, ω] (..., 6) -> (R (..., 3, 3), t (..., 3))``."""
    return so3_exp(x[..., 3:]), x[..., :3]


def se3_log(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``(R (..., 3, 3), t (..., 3)) -> [t, ω] (..., 6)``."""
    return torch.cat([t, so3_log(R)], dim=-1)


def compose(
    R1: torch.Tensor, t1: torch.Tensor, R2: torch.Tensor, t2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``H1 ∘ H2``: apply ``H2`` first. Shapes broadcast: ``R (..., 3, 3)``, ``t (..., 3)``."""
    return R1 @ R2, (R1 @ t2[..., None]).squeeze(-1) + t1


def inverse(R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``H⁻¹ = (Rᵀ, −Rᵀ t)``. ``R (..., 3, 3)``, ``t (..., 3)``."""
    Rt = R.transpose(-1, -2)
    return Rt, -(Rt @ t[..., None]).squeeze(-1)


def transform_points(R: torch.Tensor, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``R @ p + t`` for a set of points. ``R (..., 3, 3)``, ``t (..., 3)``, ``points (..., N, 3)``."""
    return points @ R.transpose(-1, -2) + t[..., None, :]


def random_rotation(n: int, generator: torch.Generator | None = None, dtype=torch.float32) -> torch.Tensor:
    """``n`` rotations drawn uniformly (Haar) on SO(3), from normalised Gaussian quaternions. ``-> (n, 3, 3)``."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    return quaternion_to_matrix(q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``(..., 4)`` in ``(w, x, y, z)`` order -> rotation ``(..., 3, 3)``."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def rotation_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle in radians between two rotations. ``(..., 3, 3) -> (...)``."""
    rel = R1.transpose(-1, -2) @ R2
    trace = rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2]
    return torch.acos(((trace - 1.0) / 2.0).clamp(-1.0, 1.0))
