"""ICP's lookup iterations (:func:`~model.inference.refine.icp`, ``match='lookup'``) as one compiled
loop on the CPU.

On two CPU cores an ICP iteration of one request's 20 particles costs more in calls than in
arithmetic: some fifty small tensor operations (the field lookup, the trim's median, the 6 × 6
normal equations, the exponential map), each a few thousand numbers. Compiled by numba into one
loop over the poses, their iterations and their points, the same iterations cost a fraction of
that (docs/evaluation.md, "Speed on 2 CPU cores"). The arithmetic is that of
:func:`~model.inference.refine.matches_by_lookup` and :func:`~model.inference.refine.icp_step`, in
float64 where those run in float32, so the two agree to float rounding; the trim's threshold can
then keep or drop a pair on its border, which moves a pose by far less than any metric sees. A
pose stops iterating once its step is below the settled bounds, as there.

The loop runs on one thread: a lone request's particles are too few to share, and it leaves the
second core to whatever else the process runs. The first call of a process compiles the loop
(some 15 s on two cores) or loads it from numba's cache (``cache=True``: beside this module, or in
the user's cache folder where this one is read-only, as in the container) in under half a
second; the server pays that in its warm-up estimate, before health says SERVING.

Example:
    >>> import torch
    >>> from model.inference.nearest import FieldPack, nearest_field
    >>> from model.inference.refine import RefineConfig
    >>> g = torch.linspace(-1, 1, 9)
    >>> plate = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    >>> points = torch.cat([plate, torch.zeros(81, 1)], -1)   # a square plate in z = 0, facing -z
    >>> normals = torch.tensor([0.0, 0, -1]).expand(81, 3)
    >>> pack = FieldPack.of([nearest_field(points, normals)])
    >>> scene = points[None] + torch.tensor([0.0, 0, 2])       # seen at z = 2 by a camera at the origin
    >>> R, t = icp_lookup(scene, points, normals, torch.eye(3)[None], torch.tensor([[0.0, 0, 2.05]]),
    ...                   torch.zeros(1, 3), RefineConfig(), pack, torch.zeros(1, dtype=torch.long))
    >>> round(float(t[0, 2]), 4)
    2.0
"""
from __future__ import annotations

import numba
import numpy as np
import torch

from model.inference.nearest import VIEWS, FieldPack
from model.se3 import SMALL_ANGLE

_VIEWS = VIEWS.double().numpy()


def icp_lookup(
    scene: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
    camera: torch.Tensor, config, pack: FieldPack, which: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~model.inference.refine.icp` with ``match='lookup'``, compiled: ``scene (P, N, 3)``
    (its first ``config.scene_points`` taken), ``points, normals (M, 3)`` or ``(P, M, 3)``,
    ``R (P, 3, 3)``, ``t (P, 3)``, ``camera (P, 3)`` on the CPU, ``pack`` the objects' nearest-point
    fields and ``which (P,)`` each pose's; ``config`` a :class:`~model.inference.refine.RefineConfig`
    (not annotated: refine imports this module). ``-> R, t`` refined, in ``R``'s and ``t``'s dtypes."""
    P = len(R)
    if points.dim() == 2:
        points, normals, cloud_of = points[None], normals[None], np.zeros(P, dtype=np.int64)
    else:
        cloud_of = np.arange(P, dtype=np.int64)
    R_out, t_out = _icp(
        _f64(scene[:, : config.scene_points]), _f64(points), _f64(normals), cloud_of, _f64(R), _f64(t), _f64(camera),
        pack.index.contiguous().numpy(), pack.offset.numpy(), pack.size.numpy(), _f64(pack.lo), _f64(pack.hi),
        which.numpy().astype(np.int64), _VIEWS, config.iterations, config.trim, config.max_turn, config.max_shift,
        config.settled_turn, config.settled_shift)
    return torch.from_numpy(R_out).to(R.dtype), torch.from_numpy(t_out).to(t.dtype)


def _f64(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


@numba.njit(cache=True)
def _icp(scene, points, normals, cloud_of, R_in, t_in, camera, field, offset, size, lo, hi, which, views,
         iterations, trim, max_turn, max_shift, settled_turn, settled_shift):
    P, N = scene.shape[0], scene.shape[1]
    R_out, t_out = R_in.copy(), t_in.copy()
    q = np.empty((N, 3))
    m = np.empty((N, 3))
    gap = np.empty(N)
    facing = np.empty(N, dtype=np.bool_)
    kept = np.empty(N)
    A = np.empty((6, 6))
    b = np.empty(6)
    J = np.empty(6)
    for p in range(P):
        R, t, cam, s, c, f = R_out[p], t_out[p], camera[p], scene[p], cloud_of[p], which[p]
        centre = np.zeros(3)
        for i in range(N):
            for a in range(3):
                centre[a] += s[i, a] / N
        cells = size[f]
        scale = (cells - 1) / (hi[f] - lo[f])
        for _ in range(iterations):
            # The view: the direction of VIEWS nearest the camera seen from the object, R^T (c - t).
            view = np.argmax(views @ (R.T @ (cam - t)))
            base = offset[f] + view * cells[0] * cells[1] * cells[2]
            n_facing = 0
            for i in range(N):
                x0, x1, x2 = s[i, 0] - t[0], s[i, 1] - t[1], s[i, 2] - t[2]
                at = 0
                for axis in (2, 1, 0):  # the field's (z, y, x) order; R^T (s - t) along the axis
                    local = R[0, axis] * x0 + R[1, axis] * x1 + R[2, axis] * x2
                    cell = min(max(np.round((local - lo[f, axis]) * scale[axis]), 0.0), cells[axis] - 1)
                    at = at * cells[axis] + int(cell)
                k = field[base + at]
                for a in range(3):
                    q[i, a] = R[a, 0] * points[c, k, 0] + R[a, 1] * points[c, k, 1] + R[a, 2] * points[c, k, 2] + t[a]
                    m[i, a] = R[a, 0] * normals[c, k, 0] + R[a, 1] * normals[c, k, 1] + R[a, 2] * normals[c, k, 2]
                gap[i] = (q[i, 0] - s[i, 0]) ** 2 + (q[i, 1] - s[i, 1]) ** 2 + (q[i, 2] - s[i, 2]) ** 2
                facing[i] = ((q[i, 0] - cam[0]) * m[i, 0] + (q[i, 1] - cam[1]) * m[i, 1]
                             + (q[i, 2] - cam[2]) * m[i, 2]) <= 0.0
                n_facing += facing[i]
            # As icp_step: a pose that meets its points with its back counts every pair.
            if n_facing < 0.25 * N:
                facing[:] = True
                n_facing = N
            j = 0
            for i in range(N):
                if facing[i]:
                    kept[j] = gap[i]
                    j += 1
            middle = (n_facing - 1) // 2  # the lower median, as torch's
            typical = np.partition(kept[:n_facing], middle)[middle]
            A[:] = 0.0
            b[:] = 0.0
            for i in range(N):
                if not (facing[i] and gap[i] <= trim * trim * typical):
                    continue
                a0, a1, a2 = s[i, 0] - centre[0], s[i, 1] - centre[1], s[i, 2] - centre[2]
                J[0] = a1 * m[i, 2] - a2 * m[i, 1]
                J[1] = a2 * m[i, 0] - a0 * m[i, 2]
                J[2] = a0 * m[i, 1] - a1 * m[i, 0]
                J[3], J[4], J[5] = m[i, 0], m[i, 1], m[i, 2]
                r = (q[i, 0] - s[i, 0]) * m[i, 0] + (q[i, 1] - s[i, 1]) * m[i, 1] + (q[i, 2] - s[i, 2]) * m[i, 2]
                for u in range(6):
                    b[u] += r * J[u]
                    for v in range(u, 6):
                        A[u, v] += J[u] * J[v]
            for u in range(6):
                for v in range(u):
                    A[u, v] = A[v, u]
            mean_diag = np.trace(A) / 6.0
            for u in range(6):
                A[u, u] += 1e-4 * A[u, u] + 1e-6 * mean_diag + 1e-12
            step = -_solve_spd(A, b)
            turn = step[:3] * (max_turn / max(np.sqrt(np.sum(step[:3] ** 2)), max_turn))
            shift = step[3:] * (max_shift / max(np.sqrt(np.sum(step[3:] ** 2)), max_shift))
            rot = _so3_exp(turn)
            R[:] = rot @ R
            t[:] = centre + rot @ (t - centre) + shift
            if np.sqrt(np.sum(turn**2)) <= settled_turn and np.sqrt(np.sum(shift**2)) <= settled_shift:
                break
    return R_out, t_out


@numba.njit(cache=True)
def _solve_spd(A, b):
    """``A⁻¹ b`` of a symmetric positive definite ``A (n, n)`` by Cholesky (the damping makes the
    normal equations definite), without the call overhead of LAPACK's general solver."""
    n = len(b)
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            total = A[i, j]
            for k in range(j):
                total -= L[i, k] * L[j, k]
            L[i, j] = np.sqrt(total) if i == j else total / L[j, j]
    x = b.copy()
    for i in range(n):
        for k in range(i):
            x[i] -= L[i, k] * x[k]
        x[i] /= L[i, i]
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            x[i] -= L[k, i] * x[k]
        x[i] /= L[i, i]
    return x


@numba.njit(cache=True)
def _so3_exp(w):
    theta2 = np.sum(w**2)
    theta = np.sqrt(max(theta2, 1e-24))
    if theta < SMALL_ANGLE:  # as model.se3's so3_exp
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / max(theta2, 1e-24)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return np.eye(3) + a * K + b * (K @ K)
