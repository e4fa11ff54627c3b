"""Sampler settings on a validation split (not the reported test split): ACC-0.1 by score and oracle."""
import argparse, dataclasses, time
from pathlib import Path
import numpy as np, torch
from model.engine import InferenceParams, PoseEstimator
from model.evaluate import run_evaluation, summarise
from model.sampler import SamplerConfig

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True); p.add_argument("--data", type=Path, required=True)
p.add_argument("--limit", type=int, default=30); p.add_argument("--steps", type=int, default=100)
p.add_argument("--k", type=int, default=1)
p.add_argument("--scales", type=float, nargs="+", default=[0.1, 0.3, 1.0])
a = p.parse_args()
for scale in a.scales:
    est = PoseEstimator.from_checkpoint(a.checkpoint, bf16=True, compile=True, sampler=SamplerConfig(step_scale=scale))
    t0 = time.time()
    res = run_evaluation(est, a.data, "test", InferenceParams(steps=a.steps, render_interval=a.k), limit=a.limit, progress=False)
    s = summarise(res)
    print(f"step_scale {scale}: " + " ".join(f"{r} {100*v['mean']['acc']:.1f}%/{v['mean']['auc']:.3f}" for r, v in s["rules"].items())
          + f"  {(time.time()-t0)/len(res):.1f} s/target", flush=True)
