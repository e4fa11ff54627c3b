"""Seconds per target of several steps × particles × ICP settings, timed one after another on the
same targets, each image's targets in one batch, as ``evaluate`` runs them (so that the
accuracy of a sweep's runs, made side by side under other load, can be set against times taken
alike).

    python tools/time_configs.py --data DATA/eval_hemi --images 12 --config 100,20, --config 50,20,iterations=5 ...
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from model.engine import InferenceParams, PoseEstimator
from model.evaluate import DEFAULT_CHECKPOINT, run_evaluation
from model.latent_cache import LatentCacheConfig, default_cache_dir
from model.pipeline import pipeline


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--targets", type=int, default=48)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--config", action="append", required=True, metavar="STEPS,PARTICLES,ICP_SETTINGS")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    base = PoseEstimator.from_checkpoint(DEFAULT_CHECKPOINT, latent_cache=LatentCacheConfig(cache_dir=default_cache_dir()))
    run_evaluation(base, args.data, "test", InferenceParams(steps=2), limit=4, progress=False)  # tables, warm-up
    for text in args.config:
        steps, particles, icp = text.split(",", 2)
        estimator = base.with_pipeline(pipeline(icp=icp.replace(";", ",")))
        start = time.perf_counter()
        results = run_evaluation(estimator, args.data, "test", InferenceParams(steps=int(steps), particles=int(particles)),
                                 limit=args.targets, progress=False)
        seconds = (time.perf_counter() - start) / len(results)
        print(f"{steps:>5} × {particles:<3} icp '{icp}': {seconds:.3f} s/target ({len(results)} targets)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
