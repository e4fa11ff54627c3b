"""The README's picture: a real depth frame with the outline of every object's estimated pose.

Estimates every target of one image of a BOP split with a model bundle (the default pipeline,
cleaned masks), renders each object's silhouette at its selected pose and draws its outline over
the depth image: green where the pose is right (ADD(-S) under 0.1 × the diameter), red where not.

    python tools/readme_image.py --data ../shared/data/ycbv_real_dev --scene 0 --image 1 \\
        --model ycbv --out docs/images/ycbv_real.png
"""
from __future__ import annotations

import argparse
from pathlib import Path

from client.overlay import depth_image, draw_outlines
from model.network.bundle import resolve_bundle
from model.data.bop import iter_targets
from model.inference.clean import CleanConfig, observed_cloud
from model.data.depth_render import PosedMesh, render
from model.data.objects import load_models
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud
from model.inference.latent_cache import LatentCacheConfig
from model.evaluation.pose_errors import metric_points, pose_error
from model.inference.verify import DepthView

RIGHT, WRONG = (60, 230, 60), (255, 60, 60)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--scene", type=int, required=True)
    p.add_argument("--image", type=int, required=True)
    p.add_argument("--model", default="default", metavar="NAME|DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    bundle = resolve_bundle(args.model)
    estimator = PoseEstimator.from_checkpoint(bundle.checkpoint, latent_cache=LatentCacheConfig())
    models = load_models(args.data / "models")
    targets = [g for g in iter_targets(args.data / args.split)
               if (g.scene_id, g.im_id) == (args.scene, args.image) and (g.mask & (g.depth > 0)).any()]
    if not targets:
        raise SystemExit(f"readme_image: no target in scene {args.scene}, image {args.image}")
    params = InferenceParams(seed=args.seed)
    requests = [EstimationRequest(observed_cloud(g.depth, g.mask, g.intrinsics, models[g.obj_id].diameter, CleanConfig()),
                                  ObjectCloud.of(models[g.obj_id], estimator.config.cloud.object_points), params,
                                  view=DepthView(g.depth, g.intrinsics))
                for g in targets]
    results = estimator.estimate_batch(requests)
    silhouettes = []
    for g, result in zip(targets, results):
        m, best = models[g.obj_id], result.best
        error = pose_error(best.R, best.t, g.R, g.t, metric_points(m.vertices), m.symmetric) / m.diameter
        mask = render([PosedMesh.from_pose(m.vertices, m.faces, best.R, best.t)], g.intrinsics).visible_mask(0)
        silhouettes.append((mask, RIGHT if error < 0.1 else WRONG))
        print(f"object {g.obj_id}: error {error:.3f} × diameter")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    draw_outlines(depth_image(targets[0].depth), silhouettes).save(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
