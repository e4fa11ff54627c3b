"""How far the latent cache's object latents are from rendered ones, off the table's grid.

For random poses (a random rotation, a camera 0.3-1.5 m away, the object anywhere in a 60° field
of view), compares the table's latent ``R·L(d) + t`` with the latent of the object rendered and
encoded at that pose, and sets it against two yardsticks: the gap between two renders of the
same pose that keep different subsets of the visible points (the render's own sampling noise),
and the change of the rendered latent under a 5° turn. Gaps are the mean over latent vectors of
``‖Δz‖``, in mm.

    python -m model.evaluation.cache_fidelity [--model NAME|DIR] [--poses 64] [--seed 0]
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from model.network.bundle import resolve_bundle
from model.data.objects import load_models
from model.inference.estimator import PoseEstimator
from model.inference.types import ObjectCloud
from model.inference.latent_cache import LatentCacheConfig, posed_latents
from model.inference.render import partial_render
from model.se3 import random_rotation, so3_exp


def random_poses(n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Object poses in the camera frame (metres): any rotation, 0.3-1.5 m, within ±30° of the axis."""
    R = random_rotation(n, generator)
    distance = 0.3 + 1.2 * torch.rand(n, generator=generator)
    angle = math.radians(30) * torch.rand(n, generator=generator).sqrt()
    azimuth = 2 * math.pi * torch.rand(n, generator=generator)
    ray = torch.stack([angle.sin() * azimuth.cos(), angle.sin() * azimuth.sin(), angle.cos()], dim=1)
    return R, ray * distance[:, None]


def latent_gaps(estimator: PoseEstimator, obj: ObjectCloud, R: torch.Tensor, t_m: torch.Tensor,
                generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Per pose ``(n,)`` gaps in mm: cache against render, render against a resampled render, and
    render against a render 5° turned."""
    unit = estimator.config.cloud.unit_m
    samples = estimator.objects.samples(obj)
    points, normals = samples.points, samples.normals
    table = estimator.prepare(obj)
    t = t_m / unit
    camera = torch.zeros_like(t)
    n_out = estimator.config.cloud.points

    def render(R_, keys=None):
        return estimator.encode(partial_render(points, normals, R_, t, n_out, camera=camera, keys=keys))

    rendered = render(R)
    cached = posed_latents([table], R, t, camera, [len(t)])
    keys = torch.rand(len(t), len(points), generator=generator)
    resampled = render(R, keys)
    axis = torch.nn.functional.normalize(torch.randn(len(t), 3, generator=generator), dim=1)
    turned = render(R @ so3_exp(axis * math.radians(5)))

    def gap(a, b):
        return (a - b).norm(dim=-1).mean(-1) * unit * 1000

    return {"cache": gap(cached, rendered), "resample": gap(resampled, rendered), "turn_5deg": gap(turned, rendered)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="default", metavar="NAME|DIR")
    p.add_argument("--poses", type=int, default=64, help="random poses per object")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    bundle = resolve_bundle(args.model)
    estimator = PoseEstimator.from_checkpoint(bundle.checkpoint, latent_cache=LatentCacheConfig())
    generator = torch.Generator().manual_seed(args.seed)
    rows = []
    with torch.inference_mode():
        for obj_id, model in load_models(bundle.objects).items():
            obj = ObjectCloud.of(model, estimator.config.cloud.object_points)
            gaps = latent_gaps(estimator, obj, *random_poses(args.poses, generator), generator)
            rows.append((obj_id, {k: v.numpy() for k, v in gaps.items()}))
    print(f"{'object':>6}  {'cache mean':>10}  {'cache max':>9}  {'resample mean':>13}  {'5° turn mean':>12}   (mm)")
    for obj_id, g in rows:
        print(f"{obj_id:>6}  {g['cache'].mean():>10.2f}  {g['cache'].max():>9.2f}  {g['resample'].mean():>13.2f}  "
              f"{g['turn_5deg'].mean():>12.2f}")
    every = {k: np.concatenate([g[k] for _, g in rows]) for k in rows[0][1]}
    print(f"{'all':>6}  {every['cache'].mean():>10.2f}  {every['cache'].max():>9.2f}  {every['resample'].mean():>13.2f}  "
          f"{every['turn_5deg'].mean():>12.2f}   ({len(every['cache'])} poses, {args.model})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
