"""``particlepose bench-tracking``: streaming as tracking against per-frame estimation.

Renders a sequence of a bundled object moving and turning in front of the camera, streams it
through a server twice, once with a full search per frame and once warm-starting each frame
from the previous pose, and prints speed and accuracy side by side.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass

import numpy as np

from client import FrameResult, InferenceParams, TrackingOptions
from model.data.objects import ObjectModel
from model.data.pointcloud import CameraIntrinsics
from model.pipeline import PRESETS

from . import logs
from .app import PoseServer, serving
from .config import DEFAULT_CHECKPOINT, DEFAULT_OBJECTS, ConfigError, ServerConfig
from .synthetic import View, moving_sequence, pose_errors, view_frame


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="model (default: the bundled one)")
    parser.add_argument("--objects", default=str(DEFAULT_OBJECTS), help="BOP models folder (default: bundled)")
    parser.add_argument("--object", type=int, help="object id (default: the first)")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--speed-mm", type=float, default=5.0, help="translation per frame")
    parser.add_argument("--spin-deg", type=float, default=3.0, help="rotation per frame")
    parser.add_argument("--particles", type=int, default=20)
    parser.add_argument("--steps", type=int, default=PRESETS["default"].steps, help="steps of a full search")
    parser.add_argument("--render-interval", type=int, default=1)
    parser.add_argument("--start-time", type=float, default=0.15, help="warm start's diffusion time")
    parser.add_argument("--tracking-steps", type=int, default=0, help="warm start's steps (0: start time × steps)")
    parser.add_argument("--lost-score-ratio", type=float, default=3.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=1,
                        help="run both modes this often, in alternating order, so that a machine whose load "
                             "drifts slows both alike")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")


@dataclass(frozen=True)
class Summary:
    mode: str
    frames: int
    total_ms: float  # mean server time per frame
    inference_ms: float
    add_mm: float  # mean ADD(-S)
    median_add_mm: float
    accuracy: float  # fraction with ADD(-S) < 0.1 diameter
    states: Counter


def summarise(mode: str, obj: ObjectModel, views: list[View], results: list[FrameResult]) -> Summary:
    errors, total, inference, states = [], [], [], Counter()
    for view, result in zip(views, results):
        out = result.objects[0]
        total.append(result.timing.total_ms)
        inference.append(result.timing.inference_ms)
        states[out.tracking or "full"] += 1
        if out.best is None:
            errors.append((np.inf, False))
            continue
        e = pose_errors(obj, out.best.R, out.best.t, view.R, view.t)
        errors.append((e.add_m * 1000, e.correct))
    adds = np.array([a for a, _ in errors])
    return Summary(mode, len(results), float(np.mean(total)), float(np.mean(inference)), float(np.mean(adds)),
                   float(np.median(adds)), float(np.mean([c for _, c in errors])), states)


def format_table(rows: list[Summary]) -> str:
    head = (f"{'mode':<10} {'frames':>6} {'ms/frame':>9} {'infer ms':>9} {'ADD mm':>8} {'median':>8} "
            f"{'ACC-0.1':>8}  states")
    lines = [head, "-" * len(head)]
    for r in rows:
        states = ", ".join(f"{k} {v}" for k, v in sorted(r.states.items()))
        lines.append(f"{r.mode:<10} {r.frames:>6} {r.total_ms:>9.1f} {r.inference_ms:>9.1f} {r.add_mm:>8.1f} "
                     f"{r.median_add_mm:>8.1f} {r.accuracy * 100:>7.1f}%  {states}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    logs.configure("WARNING")
    config = ServerConfig(port=0, metrics_port=-1, checkpoint=args.checkpoint, objects=args.objects,
                          device=args.device, torch_threads=args.torch_threads,
                          max_steps=max(args.steps, ServerConfig.max_steps))
    try:
        server = PoseServer(config)
    except ConfigError as e:
        print(f"bench-tracking: cannot start the server: {e}", file=sys.stderr)
        return 2
    obj_id = args.object if args.object is not None else min(server.objects)
    obj = server.objects[obj_id].model
    camera = CameraIntrinsics.linemod()
    views = moving_sequence(obj, args.frames, camera, np.random.default_rng(args.seed),
                            args.speed_mm / 1000.0, args.spin_deg)
    frames = [
        view_frame(v, obj_id, camera, InferenceParams(particles=args.particles, steps=args.steps,
                                                      render_interval=args.render_interval, seed=args.seed + k), str(k))
        for k, v in enumerate(views)
    ]
    tracking = TrackingOptions(start_time=args.start_time, steps=args.tracking_steps,
                               lost_score_ratio=args.lost_score_ratio)
    runs: dict[str, list[FrameResult]] = {"per-frame": [], "tracking": []}
    options = {"per-frame": None, "tracking": tracking}
    with serving(server) as client:
        for r in range(args.rounds):
            for mode in (("per-frame", "tracking") if r % 2 == 0 else ("tracking", "per-frame")):
                runs[mode] += client.stream(frames, options[mode])
    warm_steps = args.tracking_steps or int(np.ceil(args.start_time * args.steps))
    print(f"{obj.name} (id {obj_id}, diameter {obj.diameter * 1000:.0f} mm), {args.frames} frames × {args.rounds} rounds, "
          f"{args.speed_mm} mm and {args.spin_deg}° per frame; {args.particles} particles, full search "
          f"{args.steps} steps from t = 1, warm start {warm_steps} steps from t = {args.start_time}, k = {args.render_interval}")
    print(format_table([summarise(mode, obj, views * args.rounds, results) for mode, results in runs.items()]))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m server.bench_tracking", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
