"""``make demo``: the whole service end to end on one rendered frame.

Starts the server with its defaults (bundled objects, bundled trained model) on a free port,
renders one view of a bundled object, sends it through the client library over a real socket,
prints the ranked hypotheses beside the true pose with their ADD errors, then the modes they
group into and the set a robot would act on, and stops the server.
"""
from __future__ import annotations

import argparse
import logging
import sys

import numpy as np
from scipy.spatial.transform import Rotation

from client import Axis, InferenceParams
from model.data.pointcloud import CameraIntrinsics
from model.inference.pipeline import PRESETS
from model.inference.selection import RULES

from server import logs
from server.app import PoseServer, serving
from server.settings import DEFAULT_CHECKPOINT, DEFAULT_OBJECTS, ConfigError, ServerConfig
from particlepose.bench.frames import pose_errors, random_pose, render_view, view_frame


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="model (default: the bundled one)")
    parser.add_argument("--model", default="", metavar="NAME|DIR",
                        help="a model bundle (particlepose models); sets --checkpoint and --objects")
    parser.add_argument("--objects", default=str(DEFAULT_OBJECTS), help="BOP models folder (default: bundled)")
    parser.add_argument("--object", type=int, help="object id to render (default: the first)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the pose and the inference")
    parser.add_argument("--particles", type=int, default=0, help="0: the server's default")
    parser.add_argument("--steps", type=int, default=0, help="0: the server's default")
    parser.add_argument("--render-interval", type=int, default=0, help="0: the server's default")
    parser.add_argument("--selection", choices=RULES)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="default",
                        help="the pipeline: default, or paper (the paper's sampler and ranking, no ICP, no depth check)")
    parser.add_argument("--latent-cache", action=argparse.BooleanOptionalAction, default=True,
                        help="look object latents up in tables (the default) instead of rendering every k-th step")


def _axis_angle(R: np.ndarray) -> str:
    rotvec = Rotation.from_matrix(R).as_rotvec()
    angle = np.linalg.norm(rotvec)
    axis = rotvec / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
    return f"{np.degrees(angle):.1f}° about [{axis[0]:+.2f} {axis[1]:+.2f} {axis[2]:+.2f}]"


def _mm(t: np.ndarray) -> str:
    return "[" + " ".join(f"{v * 1000:7.1f}" for v in t) + "]"


def _axis(axis: Axis) -> str:
    # Rounded first, and + 0.0, so that a component a hair below zero prints as 0 rather than -0.
    direction = " ".join(f"{v:+.2f}" for v in np.round(axis.direction, 2) + 0.0)
    point = " ".join(f"{v:.1f}" for v in np.round(axis.point * 1000, 1) + 0.0)
    return f"along [{direction}] through [{point}] mm"


def run(args: argparse.Namespace) -> int:
    logs.configure("WARNING")
    config = ServerConfig(port=0, metrics_port=-1, model=args.model, checkpoint=args.checkpoint, objects=args.objects,
                          device=args.device, torch_threads=args.torch_threads, grace_s=5.0, preset=args.preset,
                          latent_cache=args.latent_cache)
    try:
        server = PoseServer(config)
    except ConfigError as e:
        print(f"demo: cannot start the server: {e}", file=sys.stderr)
        if args.checkpoint == str(DEFAULT_CHECKPOINT):
            print("demo: the default model is assets/model/default.safetensors with default.json; "
                  "train one or pass --checkpoint PATH", file=sys.stderr)
        return 2
    obj_id = args.object if args.object is not None else min(server.objects)
    if obj_id not in server.objects:
        print(f"demo: no object {obj_id}; known: {sorted(server.objects)}", file=sys.stderr)
        return 2
    obj = server.objects[obj_id].model
    camera = CameraIntrinsics.linemod()
    view = render_view(obj, *random_pose(np.random.default_rng(args.seed)), camera)
    params = InferenceParams(particles=args.particles, steps=args.steps, render_interval=args.render_interval,
                             selection=args.selection, seed=args.seed)
    with serving(server, timeout=600) as client:
        info = client.server_info()
        result = client.estimate(view_frame(view, obj_id, camera, params, request_id="demo"))

    p, t = result.params, result.timing
    out = result.objects[0]
    metric = "ADD-S" if obj.symmetric else "ADD"
    print(f"object   {obj.name} (id {obj_id}), diameter {obj.diameter * 1000:.0f} mm, "
          f"{int(view.mask.sum())} visible pixels of a {camera.width}×{camera.height} rendered depth frame")
    print(f"true     t = {_mm(view.t)} mm, R = {_axis_angle(view.R)}")
    print(f"model    {info.model_name} ({info.model_version}) on {info.device}: {p.particles} particles × "
          f"{p.steps} steps, {_mode(p.render_interval, t.object_renders)}, ranked by {p.selection}, seed {p.seed}")
    print(f"time     {t.total_ms:.0f} ms (queue {t.queue_ms:.0f}, preprocessing {t.preprocess_ms:.0f}, "
          f"inference {t.inference_ms:.0f})")
    if not out.ok:
        print(f"the server could not estimate the object: {out.code.name}: {out.message}")
        return 1
    print()
    key = KEY_COLUMNS.get(out.hypotheses[0].rank_key_kind, "rank key")
    print(f"{'rank':>4}  {key:>11}  {'score norm':>10}  {'latent mm':>9}  {'depth f':>7}  {metric + ' mm':>9}  "
          f"{'rot err °':>9}  {'trans mm':>8}  {'t (mm)':^25}  <0.1d")
    for h in out.hypotheses:
        e = pose_errors(obj, h.R, h.t, view.R, view.t)
        f = "-" if h.free_space_violation is None else f"{h.free_space_violation:.3f}"
        print(f"{h.rank:>4}  {h.rank_key:>11.4g}  {h.score_norm:>10.4g}  {h.latent_distance * 1000:>9.2f}  {f:>7}  "
              f"{e.add_m * 1000:>9.1f}  "
              f"{e.rotation_deg:>9.1f}  {e.translation_m * 1000:>8.1f}  {_mm(h.t):^25}  {'yes' if e.correct else 'no'}")
    best = pose_errors(obj, out.best.R, out.best.t, view.R, view.t)
    print()
    print(f"selected (rank 1): {metric} {best.add_m * 1000:.1f} mm = {best.add_m / obj.diameter:.3f} × diameter "
          f"({'correct' if best.correct else 'not correct'} at 0.1 × diameter)")
    print()
    print(f"{'mode':>4}  {'support':>7}  {'fit mm':>6}  {metric + ' mm':>9}  {'indistinguishable from':<22}  "
          f"free axis (object frame)")
    for m in out.modes:
        e = pose_errors(obj, m.R, m.t, view.R, view.t)
        twins = ",".join(str(r) for r in m.indistinguishable_from) or "-"
        axis = "-" if m.free_axis is None else _axis(m.free_axis)
        print(f"{m.rank:>4}  {m.support:>7}  {m.fit_residual * 1000:>6.2f}  {e.add_m * 1000:>9.1f}  {twins:<22}  "
              f"{axis}")
    chosen = out.first_set
    left_out = chosen[0].indistinguishable_left_out
    print(f"act on   mode{'s' if len(chosen) > 1 else ''} {', '.join(str(m.rank) for m in chosen)}: "
          + ("the depth cannot tell them apart" if len(chosen) > 1 else "no other returned mode fits the depth as well")
          + (f"; {left_out} more indistinguishable left out by max_modes" if left_out else ""))
    return 0


# The ranking key's column, by Hypothesis.rank_key_kind (weighed by the depth check when "depth f" is set).
KEY_COLUMNS = {"denoising_error": "denoise err", "score_norm": "score key", "noise_norm": "noise norm",
               "latent_distance": "latent key", "joint": "joint key"}


def _mode(render_interval: int, renders: int) -> str:
    """How the object latents were made: looked up, or rendered every k-th step."""
    if render_interval == 0:
        return "latent cache (no renders)"
    return f"k = {render_interval}, {renders} renders"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m particlepose.demo", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    logging.captureWarnings(True)
    sys.exit(main())
