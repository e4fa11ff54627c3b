"""The request's scene cloud as the network sees it: a fixed number of its points, drawn from the
request's seed, in network units and centred on their centroid.

The generator that draws them goes on to draw the request's particles and Langevin noise
(:mod:`model.inference.sampler`), so that a result depends on its request alone, whichever
other requests share its batch; and the fit a track compares (``EstimationResult.whole_cloud_fit``)
is measured on the same points the estimate saw.
"""
from __future__ import annotations

import numpy as np
import torch


def sample_cloud(points: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` points drawn without replacement, padded by random repeats when fewer.
    ``(P, 3) -> (n, 3)``."""
    count = len(points)
    if count == 0:
        raise ValueError("scene points: the cloud is empty")
    order = torch.randperm(count, generator=generator)[:n]
    if count < n:
        order = torch.cat([order, torch.randint(count, (n - count,), generator=generator)])
    return points[order]


def scene_sample(points: np.ndarray, seed: int, n: int, unit_m: float) -> tuple[torch.Generator, torch.Tensor, torch.Tensor]:
    """The scene cloud ``points (P, 3)`` (metres, camera frame) as its estimate sees it: ``n`` of
    its points drawn from ``seed``, network units, centred ``(n, 3)``, their centroid ``(3,)``
    (CPU), and the generator, which goes on to draw the request's particles."""
    gen = torch.Generator().manual_seed(seed)
    scene = sample_cloud(torch.as_tensor(np.asarray(points), dtype=torch.float32), n, gen) / unit_m
    centroid = scene.mean(0)
    return gen, scene - centroid, centroid
