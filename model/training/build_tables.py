"""``particlepose build-tables``: the latent tables of a bundle's objects, built ahead of serving.

It finds or builds the table of every object that ``particlepose serve --model NAME [--objects
DIR]`` would use, under the key the server computes (weights, mesh, directions, bf16), so that a
server later started on the same cache folder encodes none: for a container build step, or
before a first start. A table takes about 40 s an object on 2 CPU cores. Each object's
near-symmetries (:func:`~model.data.shape_symmetry.near_symmetries`) are found or read too and kept
beside the tables, where the server reads them.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from model.network.bundle import BundleError, resolve_bundle
from model.data.objects import load_models
from model.data.shape_symmetry import cached_near_symmetries
from model.inference.estimator import PoseEstimator
from model.inference.types import ObjectCloud
from model.inference.latent_cache import (LatentCacheConfig, cached_table, default_cache_dir, symmetry_folders, table_file,
                                          table_label)


def add_arguments(p) -> None:
    p.add_argument("--model", default="default", metavar="NAME|DIR",
                   help="a bundled model's name or a bundle folder (default: %(default)s)")
    p.add_argument("--objects", type=Path, metavar="MODELS_DIR",
                   help="a BOP models folder to build the tables of instead of the bundle's objects")
    p.add_argument("--cache-dir", type=Path, metavar="DIR",
                   help="where the tables go: the server's latent_cache_dir "
                        "(default: $PARTICLEPOSE_CACHE_DIR, else ~/.cache/particlepose/latents)")
    p.add_argument("--directions", type=int, default=LatentCacheConfig.directions, metavar="N",
                   help="the server's latent_cache_directions (default: %(default)s)")
    p.add_argument("--bf16", action="store_true", help="tables for a server run with --bf16")
    p.add_argument("--device", default="cpu", help="where to encode: cpu, cuda or cuda:N; the tables serve on "
                                                   "any device (default: %(default)s)")


def run(args) -> int:
    try:
        bundle = resolve_bundle(args.model)
        models = load_models(args.objects or bundle.objects)
        config = LatentCacheConfig(directions=args.directions, cache_dir=args.cache_dir or default_cache_dir())
    except (BundleError, ValueError) as e:
        print(f"build-tables: {e}", file=sys.stderr)
        return 2
    estimator = PoseEstimator.from_checkpoint(bundle.checkpoint, device=args.device, bf16=args.bf16,
                                              latent_cache=config)
    built = 0
    for obj_id, model in models.items():
        near = cached_near_symmetries(model, *symmetry_folders(estimator.latent_cache))
        cloud = ObjectCloud.of(model, estimator.config.cloud.object_points, near)
        key = estimator.table_key(cloud)
        found = cached_table(key, estimator.latent_cache, estimator.device)
        shape = f"{len(near.turns)} near-symmetric turns{' and a free axis' if near.free_axis is not None else ''}"
        if found is not None:
            print(f"obj {obj_id} {model.name}: found {found[1]}; {shape}")
            continue
        start = time.monotonic()
        with table_label(f"obj {obj_id}"):
            estimator.prepare(cloud)
        built += 1
        seconds = time.monotonic() - start
        print(f"obj {obj_id} {model.name}: built in {seconds:.0f} s, {table_file(config.cache_dir, key)}; {shape}")
    flags = f"--latent-cache-dir {config.cache_dir} --latent-cache-directions {args.directions}"
    print(f"{len(models)} tables, {built} built; serve with {flags}{' --bf16' if args.bf16 else ''} to use them")
    return 0
