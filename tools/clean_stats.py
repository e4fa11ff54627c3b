"""What the mask cleaning keeps and drops on a BOP split: per target, the share of the true mask's
pixels it drops, and the share of the pixels a dilation adds that it drops.

    python tools/clean_stats.py --data DATA [--split test] [--dilate 4] [--every 3]
"""
import argparse
from pathlib import Path

import numpy as np

from model.data.bop import iter_targets
from model.data.clean import RULES, clean_mask
from model.data.masks import grow
from model.data.objects import load_models


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--dilate", type=int, default=4)
    p.add_argument("--every", type=int, default=1, help="every N-th target (targets of a video repeat)")
    args = p.parse_args()
    models = load_models(args.data / "models")
    lost_true, lost_grown, removed, dropped = [], [], [], {r: [] for r in RULES}
    for n, g in enumerate(iter_targets(args.data / args.split, min_visib_fract=0.1)):
        if n % args.every:
            continue
        diameter = models[g.obj_id].diameter
        truth = g.mask & (g.depth > 0)
        kept = clean_mask(g.depth, g.mask, g.intrinsics, diameter)
        grown_mask = grow(g.mask, args.dilate)
        grown = clean_mask(g.depth, grown_mask, g.intrinsics, diameter)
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


if __name__ == "__main__":
    main()
