"""``particlepose bench-tracking``: streaming as tracking against per-frame estimation.

Renders a sequence of a bundled object moving and turning in front of the camera, streams it
through a server twice, once with a full search per frame and once warm-starting each frame
from the previous pose, and prints speed and accuracy side by side.

With ``--data``, streams the videos of a BOP split instead (each scene's images in id order,
every object with a visible mask, as ``particlepose-client stream --bop-scene`` sends them),
each scene once per mode, the order of the two modes alternating from scene to scene, and scores
every object of every frame against ``scene_gt.json``: ADD(-S) < 0.1 diameter (ADD-S for the
objects models_info declares symmetric), the same up to the symmetries of the object's shape
(:mod:`model.data.shape_symmetry`), and whether a pose of the first set is right (the first mode
and the modes flagged indistinguishable from it: what a caller acting on the set gets).
``--out OUT`` writes the rows to ``OUT/bench_tracking.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from client import FrameResult, InferenceParams, PoseClient, TrackingOptions
from client.bop import SceneFrame, read_scene
from model.data.objects import ObjectModel
from model.data.pointcloud import CameraIntrinsics
from model.inference.estimator import RUNTIMES
from model.inference.pipeline import PRESETS

from server import logs
from server.app import PoseServer, serving
from server.settings import DEFAULT_CHECKPOINT, DEFAULT_OBJECTS, ConfigError, ServerConfig
from particlepose.bench.frames import View, moving_sequence, pose_errors, view_frame


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="model (default: the bundled one)")
    parser.add_argument("--model", default=None, metavar="NAME|DIR",
                        help="a model bundle (particlepose models lists the bundled ones); sets --checkpoint, "
                             "and --objects unless given")
    parser.add_argument("--objects", default=None,
                        help="BOP models folder (default: the --model bundle's, else DATA/models with --data, "
                             "else the bundled objects)")
    parser.add_argument("--data", type=Path, default=None,
                        help="a BOP dataset root: stream the videos (scenes) of its --split instead of a "
                             "rendered sequence")
    parser.add_argument("--split", default="test")
    parser.add_argument("--scenes", type=int, nargs="*", default=None, help="scene ids (default: every scene)")
    parser.add_argument("--max-frames", type=int, default=None, help="first images of each scene (default: all)")
    parser.add_argument("--out", type=Path, default=None, help="write the rows to OUT/bench_tracking.json")
    parser.add_argument("--object", type=int, help="object id (default: the first; rendered sequence)")
    parser.add_argument("--frames", type=int, default=30, help="frames of the rendered sequence")
    parser.add_argument("--speed-mm", type=float, default=5.0, help="translation per frame")
    parser.add_argument("--spin-deg", type=float, default=3.0, help="rotation per frame")
    parser.add_argument("--jump-every", type=int, default=0,
                        help="rendered sequence: put the object down elsewhere, at random, every this many frames "
                             "(0: never)")
    parser.add_argument("--particles", type=int, default=20)
    parser.add_argument("--steps", type=int, default=PRESETS["default"].steps, help="steps of a full search")
    parser.add_argument("--render-interval", type=int, default=1)
    parser.add_argument("--start-time", type=float, default=0.15, help="warm start's diffusion time")
    parser.add_argument("--tracking-steps", type=int, default=0, help="warm start's steps (0: start time × steps)")
    parser.add_argument("--lost-score-ratio", type=float, default=0.0, help="0: the server's")
    parser.add_argument("--lost-fit-ratio", type=float, default=0.0, help="0: the server's")
    parser.add_argument("--tracking-scene-sample", type=int, default=ServerConfig.tracking_scene_sample,
                        help="points of the scene cloud a warm start draws (the server's tracking_scene_sample; "
                             "0: the model's own)")
    parser.add_argument("--tracking-light", action=argparse.BooleanOptionalAction, default=True,
                        help="a warm start leaves out the polish and the second look (the server's tracking_light)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=1,
                        help="run both modes this often, in alternating order, so that a machine whose load "
                             "drifts slows both alike")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the encoders (the server's compile; minutes of warm-up on a CPU)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    parser.add_argument("--runtime", choices=RUNTIMES, default="auto",
                        help="what takes the server's Langevin steps: onnxruntime (one graph a step, CPU only), "
                             "torch (eager), or auto")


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


def server_config(args: argparse.Namespace) -> ServerConfig:
    """One in-process server: the ``--model`` bundle's checkpoint and objects (``--objects``
    overrides them), else ``--checkpoint`` with ``--objects``, DATA/models or the bundled objects."""
    from model.network.bundle import checkpoint_of, resolve_bundle

    checkpoint = checkpoint_of(args.model, Path(args.checkpoint))
    if args.objects:
        objects = args.objects
    elif args.model:
        objects = str(resolve_bundle(args.model).objects)
    elif args.data is not None:
        objects = str(args.data / "models")
    else:
        objects = str(DEFAULT_OBJECTS)
    return ServerConfig(port=0, metrics_port=-1, checkpoint=str(checkpoint), objects=objects, device=args.device,
                        torch_threads=args.torch_threads, max_steps=max(args.steps, ServerConfig.max_steps),
                        compile=args.compile, runtime=args.runtime,
                        tracking_light=args.tracking_light, tracking_scene_sample=args.tracking_scene_sample,
                        log_level="WARNING")


def tracking_options(args: argparse.Namespace) -> TrackingOptions:
    return TrackingOptions(start_time=args.start_time, steps=args.tracking_steps, lost_score_ratio=args.lost_score_ratio,
                           lost_fit_ratio=args.lost_fit_ratio)


def run(args: argparse.Namespace) -> int:
    logs.configure("WARNING")
    from model.network.bundle import BundleError

    if args.jump_every < 0:
        print(f"bench-tracking: --jump-every must be ≥ 0 frames (0: never), got {args.jump_every}", file=sys.stderr)
        return 2
    try:
        server = PoseServer(server_config(args))
    except (ConfigError, BundleError) as e:
        print(f"bench-tracking: cannot start the server: {e}", file=sys.stderr)
        return 2
    if args.data is not None:
        return run_videos(args, server)
    obj_id = args.object if args.object is not None else min(server.objects)
    obj = server.objects[obj_id].model
    camera = CameraIntrinsics.linemod()
    views = moving_sequence(obj, args.frames, camera, np.random.default_rng(args.seed),
                            args.speed_mm / 1000.0, args.spin_deg, args.jump_every)
    frames = [
        view_frame(v, obj_id, camera, InferenceParams(particles=args.particles, steps=args.steps,
                                                      render_interval=args.render_interval, seed=args.seed + k), str(k))
        for k, v in enumerate(views)
    ]
    runs: dict[str, list[FrameResult]] = {"per-frame": [], "tracking": []}
    options = {"per-frame": None, "tracking": tracking_options(args)}
    with serving(server) as client:
        for r in range(args.rounds):
            for mode in (("per-frame", "tracking") if r % 2 == 0 else ("tracking", "per-frame")):
                runs[mode] += client.stream(frames, options[mode])
    warm_steps = args.tracking_steps or int(np.ceil(args.start_time * args.steps))
    print(f"{obj.name} (id {obj_id}, diameter {obj.diameter * 1000:.0f} mm), {args.frames} frames × {args.rounds} rounds, "
          f"{args.speed_mm} mm and {args.spin_deg}° per frame"
          f"{f', put down elsewhere every {args.jump_every} frames' if args.jump_every else ''}; "
          f"{args.particles} particles, full search "
          f"{args.steps} steps from t = 1, warm start {warm_steps} steps from t = {args.start_time}, k = {args.render_interval}")
    rows = [summarise(mode, obj, views * args.rounds, results) for mode, results in runs.items()]
    print(format_table(rows))
    if args.out is not None:
        write_report(args, [{**dataclasses.asdict(r), "states": dict(r.states)} for r in rows])
    return 0


# ------------------------------------------------------------------------------ real videos (--data)


@dataclass(frozen=True)
class VideoFrame:
    """One image of a scene as streamed (only the objects with a visible mask) and the true pose
    of each of its objects, in query order."""

    scene: SceneFrame
    truths: list[tuple[np.ndarray, np.ndarray]]  # (R (3, 3), t (3,) metres) per query


def read_videos(data: Path, split: str, scenes: list[int] | None, max_frames: int | None,
                params: InferenceParams) -> dict[int, list[VideoFrame]]:
    """Each scene's images in id order (client.bop.read_scene), scene id -> frames. An image
    whose objects all lack a visible mask is left out."""
    from model.data.bop import read_scene_gt

    split_dir = data / split
    if not split_dir.is_dir():
        raise ValueError(f"{split_dir} is not a folder")
    ids = scenes or sorted(int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
    videos: dict[int, list[VideoFrame]] = {}
    for scene_id in ids:
        folder = split_dir / f"{scene_id:06d}"
        if not folder.is_dir():
            raise ValueError(f"scene {scene_id}: no folder {folder}")
        gts = read_scene_gt(folder / "scene_gt.json")
        frames = []
        for scene in read_scene(folder, params, max_frames):
            kept = [(q, g) for q, g in zip(scene.frame.objects, gts.get(scene.im_id, [])) if q.mask.any()]
            if any(q.object_id != g.obj_id for q, g in kept):
                raise ValueError(f"scene {scene_id} image {scene.im_id}: queries and scene_gt.json disagree")
            if not kept:
                continue
            frame = dataclasses.replace(scene.frame, objects=[q for q, _ in kept])
            frames.append(VideoFrame(dataclasses.replace(scene, frame=frame), [(g.R, g.t) for _, g in kept]))
        if not frames:
            raise ValueError(f"scene {scene_id}: no image with a visible object")
        videos[scene_id] = frames
    if not videos:
        raise ValueError(f"{split_dir}: no scene")
    return videos


@dataclass(frozen=True)
class Scored:
    """One object of one streamed frame."""

    scene_id: int
    im_id: int
    obj_id: int
    instance: int
    state: str  # the result's tracking field, "full" for a per-frame search, "failed" for no pose
    add_mm: float  # ADD(-S) of the first-ranked pose; inf when the object failed
    correct: bool  # ADD(-S) < 0.1 diameter
    shape_correct: bool  # the same, up to the symmetries of the shape (model.data.shape_symmetry)
    # ADD(-S) < 0.1 diameter for a pose of the first set (the first mode and those flagged
    # indistinguishable from it, ObjectResult.first_set): what a caller that acts on the set gets
    set_correct: bool


class Scorer:
    """ADD(-S) of first-ranked poses against the truth, as model.evaluation.run measures them (the same
    metric points, ADD-S for declared-symmetric objects, the shape's symmetries for the others)."""

    def __init__(self, models: dict):
        from model.evaluation.pose_errors import metric_points

        self.models = models
        self.points = {k: metric_points(m.vertices) for k, m in models.items()}
        self.turns: dict[int, np.ndarray] = {}

    def score(self, frame: VideoFrame, result: FrameResult) -> list[Scored]:
        from model.evaluation.pose_errors import ACC_THRESHOLD, pose_error
        from model.data.shape_symmetry import errors_up_to, shape_symmetries

        answers = {(o.object_id, o.instance): o for o in result.objects} if result.ok else {}
        scored = []
        for q, (R_g, t_g) in zip(frame.scene.frame.objects, frame.truths):
            model = self.models[q.object_id]
            out = answers.get((q.object_id, q.instance))
            best = out.best if out is not None and out.ok else None
            state = (out.tracking or "full") if best is not None else "failed"
            if best is None:
                scored.append(Scored(frame.scene.scene_id, frame.scene.im_id, q.object_id, q.instance, state,
                                     float("inf"), False, False, False))
                continue
            points = self.points[q.object_id]
            error = pose_error(best.R, best.t, R_g, t_g, points, model.symmetric)
            shape_error = error
            if not model.symmetric:
                if q.object_id not in self.turns:
                    self.turns[q.object_id] = shape_symmetries(model)
                if len(self.turns[q.object_id]):
                    shape_error = float(errors_up_to(best.R[None], best.t[None], R_g, t_g, points,
                                                     self.turns[q.object_id])[0])
            limit = ACC_THRESHOLD * model.diameter
            in_set = error < limit or any(pose_error(m.R, m.t, R_g, t_g, points, model.symmetric) < limit
                                          for m in out.first_set[1:])
            scored.append(Scored(frame.scene.scene_id, frame.scene.im_id, q.object_id, q.instance, state,
                                 error * 1000.0, error < limit, shape_error < limit, in_set))
        return scored


def recoveries(scored: list[Scored]) -> tuple[int, int, list[int]]:
    """Lost tracks and whether they recover: each object's frames in stream order; at every
    ``recovered`` state (the warm start judged lost, the frame searched in full again), the frames
    until the object is right again (0: right in that frame). -> (lost, right again, frames)."""
    tracks: dict[tuple[int, int, int], list[Scored]] = {}
    for s in scored:
        tracks.setdefault((s.scene_id, s.obj_id, s.instance), []).append(s)
    lost, frames = 0, []
    for seq in tracks.values():
        for k, s in enumerate(seq):
            if s.state != "recovered":
                continue
            lost += 1
            after = next((j - k for j in range(k, len(seq)) if seq[j].correct), None)
            if after is not None:
                frames.append(after)
    return lost, len(frames), frames


def video_row(mode: str, results: list[tuple[FrameResult, int]], walls_s: list[float], scored: list[Scored]) -> dict:
    """One row of the table: ``results`` (each frame's result and its objects), the client's wall
    time of each stream, and every object of every frame scored."""
    objects = sum(n for _, n in results)
    adds = np.array([s.add_mm for s in scored])
    lost, right_again, frames = recoveries(scored)
    return {
        "mode": mode, "frames": len(results), "objects": objects,
        # The server's account of each frame (summed over the frames) and the client's wall time of
        # the streams, per object. A frame prepared ahead (server.readahead) counts its preparation
        # and its turn, so with the two side by side the client's time (the stream's rate) can be
        # below the server's.
        "inference_ms_per_object": float(sum(r.timing.inference_ms for r, _ in results) / objects),
        "total_ms_per_object": float(sum(r.timing.total_ms for r, _ in results) / objects),
        "client_ms_per_object": float(1e3 * sum(walls_s) / objects),
        "accuracy": float(np.mean([s.correct for s in scored])),
        "accuracy_up_to_shape": float(np.mean([s.shape_correct for s in scored])),
        "set_accuracy": float(np.mean([s.set_correct for s in scored])),
        "median_add_mm": float(np.median(adds)),
        "mean_add_mm": float(np.mean(adds[np.isfinite(adds)])) if np.isfinite(adds).any() else float("inf"),
        "failed": int(np.sum(~np.isfinite(adds))),
        "states": dict(sorted(Counter(s.state for s in scored).items())),
        "tracked_wrong": sum(s.state == "tracked" and not s.correct for s in scored),
        "lost": lost, "lost_right_again": right_again,
        "frames_to_right_again": frames,
    }


def format_video_table(rows: list[dict]) -> str:
    head = (f"{'mode':<10} {'frames':>6} {'objects':>7} {'infer ms/obj':>12} {'server ms/obj':>13} "
            f"{'client ms/obj':>13} {'ACC-0.1':>8} {'shape ACC':>9} {'set ACC':>7} {'median ADD mm':>13} "
            f"{'lost→right':>10}  states")
    lines = [head, "-" * len(head)]
    for r in rows:
        states = ", ".join(f"{k} {v}" for k, v in r["states"].items())
        lines.append(f"{r['mode']:<10} {r['frames']:>6} {r['objects']:>7} {r['inference_ms_per_object']:>12.1f} "
                     f"{r['total_ms_per_object']:>13.1f} {r['client_ms_per_object']:>13.1f} "
                     f"{r['accuracy'] * 100:>7.1f}% {r['accuracy_up_to_shape'] * 100:>8.1f}% "
                     f"{r['set_accuracy'] * 100:>6.1f}% "
                     f"{r['median_add_mm']:>13.1f} {str(r['lost_right_again']) + '/' + str(r['lost']):>10}  {states}")
    return "\n".join(lines)


def run_videos(args: argparse.Namespace, server: PoseServer) -> int:
    from model.data.objects import load_models

    from particlepose.bench.service import machine

    params = InferenceParams(particles=args.particles, steps=args.steps, render_interval=args.render_interval,
                             seed=args.seed)
    try:
        videos = read_videos(args.data, args.split, args.scenes, args.max_frames, params)
        obj_ids = {q.object_id for frames in videos.values() for f in frames for q in f.scene.frame.objects}
        scorer = Scorer(load_models(args.data / "models", obj_ids))
    except ValueError as e:
        print(f"bench-tracking: {e}", file=sys.stderr)
        return 2
    missing = sorted(obj_ids - set(server.objects))
    if missing:
        print(f"bench-tracking: the server has no object {', '.join(map(str, missing))} of {args.data}",
              file=sys.stderr)
        return 2
    modes = {"per-frame": None, "tracking": tracking_options(args)}
    results: dict[str, list[tuple[FrameResult, int]]] = {m: [] for m in modes}
    walls: dict[str, list[float]] = {m: [] for m in modes}
    scored: dict[str, list[Scored]] = {m: [] for m in modes}
    per_scene: dict[tuple[str, int], tuple[list, list, list]] = {}
    warm_steps = args.tracking_steps or int(np.ceil(args.start_time * args.steps))
    print(f"{machine()}; {args.data} {args.split}, scenes {' '.join(map(str, videos))}, "
          f"{sum(len(v) for v in videos.values())} frames × {args.rounds} rounds; {args.particles} particles, full "
          f"search {args.steps} steps from t = 1, warm start {warm_steps} steps from t = {args.start_time}", flush=True)
    with serving(server) as client:
        k = 0
        for _ in range(args.rounds):
            for scene_id, frames in videos.items():
                for mode in (("per-frame", "tracking") if k % 2 == 0 else ("tracking", "per-frame")):
                    got, wall = timed_stream(client, [f.scene.frame for f in frames], modes[mode])
                    pairs = [(r, len(f.scene.frame.objects)) for r, f in zip(got, frames)]
                    marks = [s for f, r in zip(frames, got) for s in scorer.score(f, r)]
                    results[mode] += pairs
                    walls[mode].append(wall)
                    scored[mode] += marks
                    mine = per_scene.setdefault((mode, scene_id), ([], [], []))
                    mine[0].extend(pairs)
                    mine[1].append(wall)
                    mine[2].extend(marks)
                    right = np.mean([s.correct for s in marks])
                    print(f"  scene {scene_id} {mode}: {len(frames)} frames, {len(marks)} objects, "
                          f"{1e3 * wall / len(marks):.0f} ms/object, ACC-0.1 {100 * right:.1f}%", flush=True)
                k += 1
    rows = [video_row(m, results[m], walls[m], scored[m]) for m in modes]
    print(format_video_table(rows))
    if args.out is not None:
        scenes = [{"scene_id": scene_id, **video_row(mode, *per_scene[mode, scene_id])}
                  for scene_id in videos for mode in modes]
        write_report(args, rows, machine=machine(), scenes=scenes,
                     objects=[{"mode": m, **dataclasses.asdict(s)} for m in modes for s in scored[m]])
    return 0


def timed_stream(client: PoseClient, frames: list, tracking: TrackingOptions | None) -> tuple[list[FrameResult], float]:
    """One stream of ``frames``; its results and the client's wall time from the first frame sent
    to the last answer received."""
    start = time.perf_counter()
    got = list(client.stream(frames, tracking))
    return got, time.perf_counter() - start


def write_report(args: argparse.Namespace, rows: list[dict], **extra) -> None:
    """``OUT/bench_tracking.json``: the settings, the rows and ``extra``; an infinite error (an
    object that failed) is written as null."""
    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, (float, np.floating)):
            return float(value) if np.isfinite(value) else None
        if isinstance(value, np.integer):
            return int(value)
        if isinstance(value, np.bool_):
            return bool(value)
        return value

    settings = {k: v for k, v in vars(args).items() if not k.startswith("_")}
    args.out.mkdir(parents=True, exist_ok=True)
    report = plain({"settings": settings, "rows": rows, **extra})
    (args.out / "bench_tracking.json").write_text(json.dumps(report, indent=2, allow_nan=False))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m particlepose.bench.tracking", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
