"""``particlepose bench``: what the latent cache buys, and what batching buys under concurrent clients.

Part 1 runs the same test targets three ways: rendering and encoding the object at every step
(k = 1), at every 10th step (k = 10), and looking its latent up in the object's table (cache).
Each target is its own request, so seconds per pose is one request's latency. Table building is a
one-off per object and model (kept on disk) and is reported apart.

Part 2 serves the model with the cache over gRPC on 127.0.0.1 and drives it with 1, 4 and 16
concurrent clients, one connection each, one request at a time: poses per second and p50/p99
latency, as the clients see them.

The table is printed and written to ``OUT/bench.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

from client import InferenceParams as WireParams
from client import PoseClient
from client.bop import read_scene
from client.types import Frame, Timing
from model.data.objects import load_models
from model.inference.estimator import PoseEstimator
from model.inference.types import InferenceParams, ObjectCloud
from model.inference.latent_cache import with_shipped_tables
from model.inference.pipeline import PRESETS, pipeline
from model.evaluation.report import summarise
from model.evaluation.run import (
    DEFAULT_CHECKPOINT, add_cache_arguments, add_pipeline_arguments, cache_config, pipeline_of, run_evaluation,
)

from server import logs
from server.app import PoseServer
from server.settings import ConfigError, ServerConfig

MODES = {"k1": 1, "k10": 10, "cache": None}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="BOP dataset root (models/ and the split)")
    p.add_argument("--split", default="test")
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--model", default=None, metavar="NAME|DIR",
                   help="a model bundle (particlepose models lists the bundled ones); sets --checkpoint")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--limit", type=int, default=40, help="test targets per mode")
    p.add_argument("--modes", nargs="*", choices=tuple(MODES), default=list(MODES), help="(none: skip part 1)")
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--steps", type=int, default=None, help="Langevin steps (default: each preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clients", type=int, nargs="*", default=[1, 4, 16], help="concurrent clients (none: skip)")
    p.add_argument("--requests", type=int, default=8, help="requests per client")
    p.add_argument("--bf16", action="store_true", help="encode under bf16 autocast")
    p.add_argument("--compile", action="store_true", help="torch.compile the encoder")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--device", default="cpu")
    add_pipeline_arguments(p)
    p.add_argument("--compare-presets", nargs="*", choices=tuple(PRESETS), default=["paper"],
                   help="further pipelines measured with the latent cache beside --preset's modes (none: skip)")
    add_cache_arguments(p)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        names = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores visible"


STAGES = ("encode", "steps", "icp", "ranking", "check")


def accuracy_rows(args: argparse.Namespace) -> list[dict]:
    """One row per mode of ``--preset``'s pipeline, then one per ``--compare-presets`` pipeline
    with the latent cache (rendering at k = 1 costs some 25× the cache: once is enough)."""
    import torch

    pipe = pipeline_of(args)
    rendering = PoseEstimator.from_checkpoint(args.checkpoint, device=args.device, bf16=args.bf16,
                                              compile=args.compile).with_pipeline(pipe)
    runs = [(args.preset, mode, rendering) for mode in args.modes]
    for name in args.compare_presets:
        other = pipeline(name)
        runs.append((name, "cache", rendering.with_pipeline(other)))
    rows = []
    for preset, mode, base in runs:
        k = MODES[mode]
        estimator = base
        build_s = 0.0
        if k is None:
            estimator = base.with_latent_cache(with_shipped_tables(cache_config(args), args.checkpoint))
            start = time.perf_counter()
            models = load_models(args.data / "models")
            for m in models.values():
                estimator.prepare(ObjectCloud.of(m, estimator.config.cloud.object_points))
            build_s = (time.perf_counter() - start) / len(models)
        pipe = pipeline(preset)
        params = InferenceParams(particles=args.particles, steps=args.steps or pipe.steps, render_interval=k or 1,
                                 selection=pipe.selection, seed=args.seed)
        encodes_before = estimator.object_encodes
        with torch.inference_mode():
            results = run_evaluation(estimator, args.data, args.split, params, limit=args.limit, per_target=True)
        s = summarise(results)
        rows.append({
            "preset": preset, "mode": mode, "render_interval": k, "targets": s["targets"],
            "seconds_per_pose": s["seconds_per_target"],
            "stage_seconds_per_pose": {name: s["stage_seconds_per_target"].get(name, 0.0) for name in STAGES},
            "acc_score": s["rules"]["score"]["mean"]["acc"], "auc_score": s["rules"]["score"]["mean"]["auc"],
            "acc_latent": s["rules"]["latent"]["mean"]["acc"], "auc_latent": s["rules"]["latent"]["mean"]["auc"],
            "acc_joint": s["rules"]["joint"]["mean"]["acc"],
            "acc_oracle": s["rules"]["oracle"]["mean"]["acc"],
            "encodes_per_pose": (estimator.object_encodes - encodes_before) / s["targets"],
            "table_build_s_per_object": build_s,
        })
        print(format_accuracy(rows[-1:], header=len(rows) == 1), flush=True)
    return rows


def single_object_frames(data: Path, split: str, count: int, params: WireParams) -> list[Frame]:
    """``count`` one-object frames of the split's images (an image with several objects gives one
    frame per object), in scene and image order."""
    frames: list[Frame] = []
    for scene_dir in sorted(p for p in (data / split).iterdir() if p.is_dir()):
        for scene in read_scene(scene_dir, params):
            for q in scene.frame.objects:
                if q.mask.any():
                    frames.append(dataclasses.replace(scene.frame, objects=[q], request_id=f"{scene.frame.request_id}/{q.object_id}"))
                if len(frames) == count:
                    return frames
    if not frames:
        raise ValueError(f"bench: no object in {data / split}")
    return frames


def server_rows(args: argparse.Namespace) -> list[dict]:
    most = max(args.clients)
    config = ServerConfig(
        port=0, metrics_port=-1, checkpoint=str(args.checkpoint), objects=str(args.data / "models"),
        device=args.device, bf16=args.bf16, compile=args.compile, torch_threads=args.threads, log_level="WARNING",
        latent_cache=True, latent_cache_directions=args.cache_directions,
        latent_cache_dir=str(cache_config(args).cache_dir), workers=most + 2, max_queue_size=2 * most,
        max_batch_particles=most * args.particles, max_particles=args.particles,
        max_steps=max(args.steps or 0, ServerConfig.max_steps),
        default_particles=args.particles, default_steps=args.steps, preset=args.preset, sampler=args.sampler, icp=args.icp,
        refine=args.refine, verify=args.verify, second_look=args.second_look,
    )
    server = PoseServer(config)
    frames = single_object_frames(args.data, args.split, most * args.requests,
                                  WireParams(particles=args.particles, steps=args.steps, seed=args.seed))
    rows = []
    server.start()
    try:
        target = f"127.0.0.1:{server.port}"
        with PoseClient(target, timeout=600) as probe:
            probe.wait_until_serving(timeout=1800)  # table building happens before SERVING
            probe.estimate(frames[0])
        for n in args.clients:
            rows.append(drive(target, frames, n, args.requests))
            print(format_server(rows[-1:], header=len(rows) == 1), flush=True)
    finally:
        server.stop()
    return rows


def drive(target: str, frames: list[Frame], clients: int, requests: int) -> dict:
    """``clients`` threads, each with its own connection, sending ``requests`` frames one after
    another. Latency is each call's wall time at the client."""
    latencies: list[float] = []
    timings: list[Timing] = []  # each response's, the server's account of the request
    errors: list[BaseException] = []
    lock = threading.Lock()
    start_line = threading.Barrier(clients + 1)

    def client_loop(c: int) -> None:
        try:
            with PoseClient(target, timeout=600) as client:
                client.estimate(frames[c % len(frames)])  # connect and warm the channel, untimed
                start_line.wait()
                for r in range(requests):
                    frame = frames[(c * requests + r) % len(frames)]
                    t0 = time.perf_counter()
                    result = client.estimate(frame)
                    elapsed = time.perf_counter() - t0
                    with lock:
                        latencies.append(elapsed)
                        timings.append(result.timing)
        except BaseException as exc:  # reported below: a bench must not hide a failed call
            with lock:
                errors.append(exc)
            start_line.abort()

    threads = [threading.Thread(target=client_loop, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    start_line.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"bench: {len(errors)} of {clients} clients failed: {errors[0]!r}") from errors[0]
    lat = np.array(latencies)
    preprocess, queue, inference, total, batch = np.mean(
        [(t.preprocess_ms, t.queue_ms, t.inference_ms, t.total_ms, t.batch_requests) for t in timings], axis=0)
    # Where a request's time goes: the server's own stages, and the rest of the client's wall time
    # (gRPC, encoding and decoding the messages, the thread hand-offs).
    return {"clients": clients, "requests": len(lat), "poses_per_s": len(lat) / wall,
            "mean_ms": float(lat.mean() * 1e3),
            "p50_ms": float(np.percentile(lat, 50) * 1e3), "p99_ms": float(np.percentile(lat, 99) * 1e3),
            "mean_batch_requests": float(batch), "preprocess_ms": float(preprocess),
            "queue_ms": float(queue), "inference_ms": float(inference),
            "outside_ms": float(lat.mean() * 1e3 - total)}


def server_overhead(rows: list[dict]) -> dict:
    """What the server adds to the engine, from the rows of :func:`drive`: with the fewest clients
    (one request in flight), the share of a call's mean latency beyond the engine's own time
    (decoding, validation, mask cleaning, the queue, the messages), and the engine's own rate,
    one pose per ``inference_ms``; with the most, the throughput against that rate."""
    alone, busiest = rows[0], rows[-1]
    engine_rate = 1e3 / alone["inference_ms"]
    return {"server_overhead": alone["mean_ms"] / alone["inference_ms"] - 1.0, "engine_poses_per_s": engine_rate,
            "throughput_vs_engine": busiest["poses_per_s"] / engine_rate, "busiest_clients": busiest["clients"]}


def format_overhead(report: dict) -> str:
    return (f"the server adds {100 * report['server_overhead']:.0f}% to the engine's time with one request in flight; "
            f"{report['busiest_clients']} clients: {report['throughput_vs_engine']:.2f}× the engine's own rate "
            f"({report['engine_poses_per_s']:.2f} poses/s)")


def format_accuracy(rows: list[dict], header: bool = True) -> str:
    stage_head = " ".join(f"{name + ' ms':>10}" for name in STAGES)
    lines = [f"{'preset':<8} {'mode':<6} {'targets':>7} {'s/pose':>7} {stage_head} {'ACC score':>9} {'AUC score':>9} "
             f"{'ACC latent':>10} {'AUC latent':>10} {'ACC joint':>9} {'oracle':>7} {'encodes':>7}"] if header else []
    for r in rows:
        stages = " ".join(f"{1000 * r['stage_seconds_per_pose'][name]:>10.1f}" for name in STAGES)
        lines.append(f"{r['preset']:<8} {r['mode']:<6} {r['targets']:>7} {r['seconds_per_pose']:>7.3f} {stages} "
                     f"{100 * r['acc_score']:>8.1f}% {r['auc_score']:>9.3f} {100 * r['acc_latent']:>9.1f}% "
                     f"{r['auc_latent']:>10.3f} {100 * r['acc_joint']:>8.1f}% {100 * r['acc_oracle']:>6.1f}% "
                     f"{r['encodes_per_pose']:>7.1f}")
    return "\n".join(lines)


def format_server(rows: list[dict], header: bool = True) -> str:
    lines = [f"{'clients':>7} {'requests':>8} {'poses/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'batch':>6} "
             f"{'preproc ms':>10} {'queue ms':>9} {'infer ms':>9} {'outside ms':>10}"] if header else []
    for r in rows:
        lines.append(f"{r['clients']:>7} {r['requests']:>8} {r['poses_per_s']:>8.2f} {r['p50_ms']:>8.0f} "
                     f"{r['p99_ms']:>8.0f} {r['mean_batch_requests']:>6.1f} {r['preprocess_ms']:>10.1f} "
                     f"{r['queue_ms']:>9.1f} {r['inference_ms']:>9.1f} {r['outside_ms']:>10.1f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    logs.configure("WARNING")
    from model.network.bundle import checkpoint_of

    args.checkpoint = checkpoint_of(args.model, args.checkpoint)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    report: dict = {"machine": machine(), "settings": {
        "data": str(args.data), "split": args.split, "checkpoint": str(args.checkpoint), "limit": args.limit,
        "particles": args.particles, "steps": args.steps, "seed": args.seed, "bf16": args.bf16,
        "compile": args.compile, "threads": args.threads, "device": args.device,
        "cache_directions": args.cache_directions, "preset": args.preset, "sampler": args.sampler,
        "refine": args.refine, "verify": args.verify, "second_look": args.second_look}}
    print(f"{report['machine']}; preset {args.preset}; {args.particles} particles × {args.steps} steps, bf16 {args.bf16}, "
          f"compile {args.compile}, threads {args.threads or 'default'}", flush=True)
    report["modes"] = accuracy_rows(args) if args.modes else []
    by_mode = {r["mode"]: r for r in report["modes"] if r["preset"] == args.preset}
    if "k1" in by_mode and "cache" in by_mode:
        report["cache_speedup_vs_k1"] = by_mode["k1"]["seconds_per_pose"] / by_mode["cache"]["seconds_per_pose"]
        report["cache_acc_minus_k1"] = by_mode["cache"]["acc_score"] - by_mode["k1"]["acc_score"]
        print(f"cache vs k=1: {report['cache_speedup_vs_k1']:.1f}× faster, ACC-0.1 by score "
              f"{100 * report['cache_acc_minus_k1']:+.1f} points")
    try:
        report["server"] = server_rows(args) if args.clients else []
    except ConfigError as e:
        print(f"bench: cannot start the server: {e}", file=sys.stderr)
        return 2
    if report["server"]:
        report.update(server_overhead(report["server"]))
        print(format_overhead(report))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps(report, indent=2))
    return 0
