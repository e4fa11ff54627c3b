"""How much memory one batch of P pose particles needs: measured, on CPU, for the served model.

For each particle count P this runs one request of P particles through the real estimation path
(``PoseEstimator.estimate_batch``: scene encode, then a Langevin step = render P object views,
encode them in the estimator's encoder chunks, score head on P, and the final render + score)
with ``steps=1``, and records every tensor allocation and free with
``torch.profiler.profile(profile_memory=True)``. Replaying those events in time order gives the
peak of live tensor bytes above what was allocated before (weights, object clouds), i.e. the
activation memory the batch adds. More steps do not raise it: estimation runs under
``torch.inference_mode``, so no step keeps activations for a backward pass, and the per-step
Langevin noise stays on the host. Nothing here needs CUDA; on a GPU add the CUDA context
(~300-500 MB) and the caching allocator's rounding and fragmentation on top.

Usage:
    python tools/memory_estimate.py                      # P = 20 256 1024 4096, Markdown table
    python tools/memory_estimate.py --particles 20 256 --encoder-batch 64
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # runnable as a script from a source tree

from model.network.checkpoint import load_checkpoint  # noqa: E402
from model.inference.estimator import PoseEstimator  # noqa: E402
from model.inference.types import EstimationRequest, InferenceParams, ObjectCloud  # noqa: E402

MIB = 1024 * 1024


def peak_allocated_bytes(fn: Callable[[], object]) -> int:
    """Peak of live CPU tensor bytes that ``fn`` adds over what was live when it started."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    # Each "[memory]" event is one allocation (+bytes) or free (-bytes); their running sum, in
    # time order, is the live memory the call added.
    events = sorted(
        (e for e in prof.profiler.kineto_results.events()
         if e.name() == "[memory]" and e.device_type() == torch.autograd.DeviceType.CPU),
        key=lambda e: e.start_ns(),
    )
    live = peak = 0
    for e in events:
        live += e.nbytes()
        peak = max(peak, live)
    return peak


def sphere_object(points: int = 4096, radius_m: float = 0.05) -> ObjectCloud:
    """A sphere's surface samples. The engine subsamples every object to ``cloud.object_points``
    and renders to ``cloud.points``, so any object with at least that many samples gives the
    same tensor shapes, and thus the same memory, as this one."""
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(points, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return ObjectCloud(points=normals * radius_m, normals=normals)


def batch_peak(estimator: PoseEstimator, particles: int, obj: ObjectCloud) -> int:
    """Peak activation bytes of one request of ``particles`` particles (one Langevin step)."""
    scene = obj.points + np.array([0.0, 0.0, 0.5])  # the object 0.5 m ahead, its whole cloud seen
    request = EstimationRequest(scene, obj, InferenceParams(particles=particles, steps=1, render_interval=1))
    return peak_allocated_bytes(lambda: estimator.estimate_batch([request]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(REPO / "assets" / "model" / "default.safetensors"))
    parser.add_argument("--particles", type=int, nargs="+", default=[20, 256, 1024, 4096])
    parser.add_argument("--encoder-batch", type=int, default=None,
                        help="clouds per encoder call (default: the estimator's, as the server runs it)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (memory does not depend on it)")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.checkpoint)
    kwargs = {} if args.encoder_batch is None else {"encoder_batch": args.encoder_batch}
    estimator = PoseEstimator(model, device="cpu", **kwargs)
    weights = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    obj = sphere_object()
    batch_peak(estimator, 2, obj)  # first call: one-off lazy initialisation stays out of the table

    c = model.config
    print(f"model {c.name!r}: weights {weights / MIB:.1f} MiB; scene/render clouds {c.cloud.points} points, "
          f"object cloud {c.cloud.object_points} points, encoder chunks of {estimator.encoder_batch} clouds; "
          f"torch {torch.__version__}, fp32, CPU")
    print()
    print("| particles per batch | peak activations (MiB) | + weights (MiB) |")
    print("|---:|---:|---:|")
    for p in args.particles:
        start = time.perf_counter()
        peak = batch_peak(estimator, p, obj)
        print(f"| {p} | {peak / MIB:.1f} | {(peak + weights) / MIB:.1f} |", flush=True)
        print(f"  (P={p} measured in {time.perf_counter() - start:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
