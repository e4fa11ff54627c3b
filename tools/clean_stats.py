"""What the mask cleaning keeps and drops on a BOP split: per target, the share of the true mask's
pixels it drops, the share of the pixels a dilation adds that it drops, and the share of the cloud
it keeps that lies off the object: farther than 1 cm from its surface at the ground-truth pose
(background, occluders, flying pixels; what the model then has to ignore).

    python tools/clean_stats.py --data DATA [--split test] [--dilate 4] [--every 3] [--settings rim_ratio=0]
"""
import argparse
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from model.network.config import from_settings
from model.data.bop import iter_targets
from model.inference.clean import RULES, CleanConfig, clean_mask
from model.data.masks import grow
from model.data.objects import load_models, surface_samples
from model.data.pointcloud import backproject

OFF_SURFACE_M = 0.01


def off_surface(tree: cKDTree, g, mask: np.ndarray) -> float:
    """Share of the cloud under ``mask`` farther than OFF_SURFACE_M from the posed surface."""
    cloud = backproject(g.depth, mask, g.intrinsics)
    if len(cloud) == 0:
        return 0.0
    return float((tree.query((cloud - g.t) @ g.R)[0] > OFF_SURFACE_M).mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--dilate", type=int, default=4)
    p.add_argument("--every", type=int, default=1, help="every N-th target (targets of a video repeat)")
    p.add_argument("--settings", default="", help="cleaning settings over the defaults, e.g. 'flying_px=0'")
    args = p.parse_args()
    config = from_settings(CleanConfig, args.settings)
    models = load_models(args.data / "models")
    trees = {obj_id: cKDTree(surface_samples(model, 40000, np.random.default_rng(0)))
             for obj_id, model in models.items()}
    lost_true, lost_grown, removed, dropped = [], [], [], {r: [] for r in RULES}
    off_true, off_grown = [], []
    for n, g in enumerate(iter_targets(args.data / args.split, min_visib_fract=0.1)):
        if n % args.every:
            continue
        diameter = models[g.obj_id].diameter
        truth = g.mask & (g.depth > 0)
        kept = clean_mask(g.depth, g.mask, g.intrinsics, diameter, config)
        grown_mask = grow(g.mask, args.dilate)
        grown = clean_mask(g.depth, grown_mask, g.intrinsics, diameter, config)
        off_true.append(off_surface(trees[g.obj_id], g, kept.mask))
        off_grown.append(off_surface(trees[g.obj_id], g, grown.mask))
        extra = grown_mask & (g.depth > 0) & ~truth
        lost_true.append((truth & ~kept.mask).sum() / truth.sum())
        lost_grown.append((truth & ~grown.mask).sum() / truth.sum())
        removed.append((extra & ~grown.mask).sum() / max(extra.sum(), 1))
        for rule in RULES:
            dropped[rule].append(grown.dropped[rule] / max(grown.valid, 1))
    print(f"{len(lost_true)} targets of {args.data / args.split}")
    print(f"true mask: object pixels dropped {100 * np.mean(lost_true):.1f}% (90th percentile "
          f"{100 * np.quantile(lost_true, 0.9):.1f}%, max {100 * np.max(lost_true):.1f}%)")
    print(f"dilated by {args.dilate} px: object pixels dropped {100 * np.mean(lost_grown):.1f}%, added pixels "
          f"dropped {100 * np.mean(removed):.1f}%; share of the grown mask per rule: "
          + ", ".join(f"{r} {100 * np.mean(v):.1f}%" for r, v in dropped.items()))
    print(f"kept cloud off the object (> {100 * OFF_SURFACE_M:.0f} cm from its posed surface): true mask "
          f"{100 * np.mean(off_true):.1f}%, dilated {100 * np.mean(off_grown):.1f}% (targets over 10%: "
          f"{int((np.array(off_grown) > 0.1).sum())})")


if __name__ == "__main__":
    main()
