"""Seconds per target of several pipeline settings, timed on the same targets in one process, each
image's targets in one batch, as ``evaluate`` runs them (or each target alone, ``--one-at-a-time``),
with the time of each stage. The settings take turns over ``--rounds`` passes, so that load from
other jobs falls on all of them alike: compare their ratios, not their absolute times across runs.

    python tools/time_configs.py --data DATA --model ycbv --config 40,20,, --config 25,20,match=search,rank_draws=2
    python tools/time_configs.py --data DATA --config 25,20,, --runtime torch --runtime onnxruntime --one-at-a-time

A config is ``STEPS,PARTICLES,ICP_SETTINGS,SAMPLER_SETTINGS``, each list of settings
``FIELD=VALUE;FIELD=VALUE`` (as ``evaluate --icp`` and ``--sampler`` take them, ``;`` for ``,``).
Each config runs under each ``--runtime`` (``PoseEstimator(runtime=...)``; default ``auto``) and
for each ``--input``: the targets' masks, or their ``bbox_visib`` or ``bbox_obj`` boxes (``evaluate
--boxes``), so that what a box adds is timed against masks in one process:

    python tools/time_configs.py --data ../shared/data/ycbv_real_dev --model ycbv --config 25,20,, --input masks --input visib
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import torch

from model.network.bundle import checkpoint_of
from model.inference.estimator import RUNTIMES, PoseEstimator
from model.inference.types import InferenceParams
from model.evaluation.run import DEFAULT_CHECKPOINT, run_evaluation
from model.inference.latent_cache import LatentCacheConfig, default_cache_dir
from model.inference.pipeline import pipeline


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--model", default=None, help="a model bundle (default: the default model)")
    p.add_argument("--targets", type=int, default=48)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--config", action="append", required=True, metavar="STEPS,PARTICLES,ICP,SAMPLER")
    p.add_argument("--runtime", action="append", choices=RUNTIMES, help="repeat to compare (default: auto)")
    p.add_argument("--one-at-a-time", action="store_true", help="each target a request of its own, timed alone")
    p.add_argument("--input", action="append", choices=["masks", "visib", "obj"],
                   help="masks, or boxes (bbox_visib, bbox_obj); repeat to compare (default: masks)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    checkpoint = checkpoint_of(args.model, DEFAULT_CHECKPOINT)
    runs = []
    for runtime in args.runtime or ["auto"]:
        base = PoseEstimator.from_checkpoint(checkpoint, latent_cache=LatentCacheConfig(cache_dir=default_cache_dir()),
                                             runtime=runtime)
        for text in args.config:
            steps, particles, icp, sampler = (text.split(",", 3) + [""])[:4]
            estimator = base.with_pipeline(pipeline(icp=icp.replace(";", ","), sampler=sampler.replace(";", ",")))
            for given in args.input or ["masks"]:
                boxes = None if given == "masks" else given
                # warm-up: every object's tables and fields, and each path's first calls
                run_evaluation(estimator, args.data, "test", InferenceParams(steps=2), limit=args.targets,
                               progress=False, boxes=boxes)
                label = " ".join([text] + ([runtime] if args.runtime else []) + ([given] if args.input else []))
                runs.append((label, estimator, InferenceParams(steps=int(steps), particles=int(particles)), boxes))
    totals: dict[str, dict[str, float]] = {text: defaultdict(float) for text, _, _, _ in runs}
    for _ in range(args.rounds):
        for text, estimator, params, boxes in runs:
            results = run_evaluation(estimator, args.data, "test", params, limit=args.targets, progress=False,
                                     per_target=args.one_at_a_time, boxes=boxes)
            images = {(r.scene_id, r.im_id): r for r in results}
            for r in images.values():
                totals[text]["total"] += r.seconds / len(results) / args.rounds
                for stage, s in r.stages.items():
                    totals[text][stage] += s / len(results) / args.rounds
    stages = sorted({s for t in totals.values() for s in t if s != "total"})
    print(f"| config | s/target | {' | '.join(stages)} |")
    print(f"|---|---|{'---|' * len(stages)}")
    for text, t in totals.items():
        print(f"| `{text}` | {t['total']:.3f} | {' | '.join(f'{t[s]:.3f}' for s in stages)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
