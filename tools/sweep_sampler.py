"""Sampler settings on a validation split (never the reported test split): ACC-0.1 and AUC per rule.

Each variant is a comma-separated list of SamplerConfig fields, e.g.

    python tools/sweep_sampler.py --checkpoint runs/x/best --data DATA/eval_hemi --limit 160 \
        --latent-cache --cache-dir runs/latent_cache  step_scale=0.3  step_scale=0.6,noise_free_steps=10

``--refine SETTINGS`` ICPs the final particles (the default of evaluate and serve), with
RefineConfig settings in the same form (``--refine ''`` for its defaults,
``--refine model_points=512,iterations=6``). ``--verify SETTINGS`` weighs the ranking by the depth
check, as evaluate and serve do (``--verify ''`` for VerifyConfig's defaults); without it the model
ranks alone.
"""
import argparse
import time
from pathlib import Path

import torch

from model.network.config import from_settings
from model.inference.estimator import PoseEstimator
from model.inference.types import InferenceParams
from model.evaluation.report import summarise
from model.evaluation.run import run_evaluation
from model.inference.latent_cache import LatentCacheConfig
from model.inference.refine import RefineConfig
from model.inference.sampler import SamplerConfig
from model.inference.verify import VerifyConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--limit", type=int, default=160)
    p.add_argument("--k", type=int, default=1, help="render interval (ignored with --latent-cache)")
    p.add_argument("--latent-cache", action="store_true")
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--refine", default=None, metavar="FIELD=VALUE,...",
                   help="ICP the final particles onto the depth, with these RefineConfig settings ('' for its defaults)")
    p.add_argument("--verify", default=None, metavar="FIELD=VALUE,...",
                   help="weigh the ranking by the depth check, with these VerifyConfig settings ('' for its defaults)")
    p.add_argument("variants", nargs="*", default=[""], help="field=value[,field=value]; none: the defaults")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    cache = LatentCacheConfig(cache_dir=a.cache_dir) if a.latent_cache else None
    est = PoseEstimator.from_checkpoint(a.checkpoint, bf16=True, compile=True, latent_cache=cache,
                                        refine=None if a.refine is None else from_settings(RefineConfig, a.refine),
                                        verify=None if a.verify is None else from_settings(VerifyConfig, a.verify))
    for text in a.variants:
        est.sampler = from_settings(SamplerConfig, text)  # tables and compiled encoder kept
        params = InferenceParams(steps=est.sampler.steps, render_interval=a.k)
        start = time.time()
        results = run_evaluation(est, a.data, "test", params, limit=a.limit, progress=False)
        rules = summarise(results)["rules"]
        print(f"{text or 'defaults':40s} " + " ".join(
            f"{r} {100 * v['mean']['acc']:.1f}%/{v['mean']['auc']:.3f}" for r, v in rules.items())
            + f"  {(time.time() - start) / len(results):.2f} s/target", flush=True)


if __name__ == "__main__":
    main()
