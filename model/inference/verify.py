"""Depth verification of pose hypotheses: the free-space violation.

The score model sees only the masked cloud, the part of the object that is visible. Under
occlusion, a wrong pose can explain that part as well as the right one: a duck whose hidden half
is turned towards the camera fits the visible half just as closely. The full depth image rules
such a pose out, because it shows what lies in front of and behind the object: where the posed
object's camera-facing surface projects onto a pixel whose depth is clearly *behind* it, the
camera would have seen the object there, and did not. Seen depth in front of the surface is an
occluder (or the object's own nearer side) and is no evidence against the pose.

Not part of the paper's method. It needs the request's depth image, and it weighs the ranking
(``PoseEstimator(verify=...)``); ``verify=None`` ranks by the model alone.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import torch

from model.data.pointcloud import CameraIntrinsics
from model.inference.refine import run_starts
from model.inference.render import facing_cosine


@dataclass(frozen=True)
class VerifyConfig:
    """``margin_m``: how far behind the posed surface the seen depth must lie to count (above the
    sensor's noise). ``weight``: the ranking key becomes ``key × (1 + weight × violation)``, so a
    pose contradicted on a fraction ``f`` of its surface needs a ``1 + weight f`` times better
    score to win."""

    margin_m: float = 0.01
    weight: float = 20.0

    def __post_init__(self):
        if not self.margin_m > 0:
            raise ValueError(f"verify margin_m must be > 0, got {self.margin_m}")
        if not self.weight >= 0:
            raise ValueError(f"verify weight must be ≥ 0, got {self.weight}")


@dataclass(frozen=True)
class DepthView:
    """The whole depth image a request's scene cloud was cut from: ``depth (H, W)`` metres,
    0 where the sensor has no reading, and its camera."""

    depth: np.ndarray
    intrinsics: CameraIntrinsics

    def __post_init__(self):
        d = np.asarray(self.depth)
        k = self.intrinsics
        if d.shape != (k.height, k.width):
            raise ValueError(f"depth view: image is {d.shape}, the intrinsics say {(k.height, k.width)}")


def free_space_violation(
    points: torch.Tensor, normals: torch.Tensor, R: torch.Tensor, t: torch.Tensor, depth: torch.Tensor,
    intrinsics: CameraIntrinsics, margin_m: float, valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fraction of each pose's camera-facing surface points that project onto seen depth more
    than ``margin_m`` behind them.

    ``points, normals (M, 3)`` object frame, metres, or ``(P, M, 3)`` per pose, so that the
    particles of several objects seen in one image are checked in one batch, with ``valid (P, M)``
    marking each pose's own points among a padded cloud; ``R (P, 3, 3), t (P, 3)`` object to
    camera, metres; ``depth (H, W)`` metres, 0 = no reading. Returns ``(P,)`` in [0, 1]; points off
    the image or on pixels without a reading count in the denominator only.

    >>> K = CameraIntrinsics(fx=500.0, fy=500.0, cx=32.0, cy=32.0, width=64, height=64)
    >>> plate = torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, -1.0]])
    >>> R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 1.0]])
    >>> free_space_violation(*plate, R, t, torch.full((64, 64), 1.5), K, 0.01)  # wall behind it
    tensor([1.])
    >>> free_space_violation(*plate, R, t, torch.full((64, 64), 0.8), K, 0.01)  # something in front
    tensor([0.])
    """
    posed, cos = facing_cosine(points, normals, R, t)
    z = posed[..., 2]
    front = (cos < 0) & (z > 1e-3)
    if valid is not None:
        front = front & valid
    z_safe = torch.where(front, z, torch.ones_like(z))
    u = torch.round(intrinsics.fx * posed[..., 0] / z_safe + intrinsics.cx).long()
    v = torch.round(intrinsics.fy * posed[..., 1] / z_safe + intrinsics.cy).long()
    on_image = front & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    seen = depth[v.clamp(0, intrinsics.height - 1), u.clamp(0, intrinsics.width - 1)]
    behind = on_image & (seen > 0) & (seen > z + margin_m)
    return behind.sum(-1).to(posed.dtype) / front.sum(-1).clamp_min(1).to(posed.dtype)


def violations_by_image(
    views: list[DepthView | None], points: torch.Tensor, normals: torch.Tensor, valid: torch.Tensor,
    groups: torch.Tensor, counts: list[int], R: torch.Tensor, t: torch.Tensor, margin_m: float,
) -> list[torch.Tensor | None]:
    """Each request's :func:`free_space_violation` ``(P_g,)`` at the poses ``R (P, 3, 3), t (P, 3)``
    (camera frame, metres), the requests' particles lying one after another in runs of ``counts``
    (``groups (P,)`` each one's request); ``None`` for a request whose ``views`` entry is ``None``.
    ``points (G, M, 3)`` metres, ``normals (G, M, 3)`` and ``valid (G, M)``: the requests' object
    clouds padded to one size (:func:`~model.inference.objects.padded_clouds`). The requests that
    share a depth image (the objects of one frame) are checked in one call."""
    out: list[torch.Tensor | None] = [None] * len(views)
    starts = run_starts(counts)
    by_image: dict[tuple[int, object], list[int]] = defaultdict(list)
    for g, view in enumerate(views):
        if view is not None:
            by_image[(id(view.depth), view.intrinsics)].append(g)
    for members in by_image.values():
        rows = torch.cat([torch.arange(starts[g], starts[g] + counts[g], device=R.device) for g in members])
        view = views[members[0]]
        depth = torch.as_tensor(view.depth, dtype=torch.float32, device=R.device)
        g_rows = groups[rows]
        f = free_space_violation(points[g_rows], normals[g_rows], R[rows], t[rows], depth, view.intrinsics, margin_m,
                                 valid=valid[g_rows])
        for g, part in zip(members, f.split([counts[g] for g in members])):
            out[g] = part
    return out
