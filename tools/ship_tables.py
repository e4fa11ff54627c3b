"""Build the latent tables that ship beside a checkpoint (``NAME.latents/``), so that a server with
the default settings (fp32, 2,562 directions) starts without encoding any table.

    python tools/ship_tables.py --checkpoint assets/model/default --objects assets/objects

Tables depend on the encoder and the object meshes only; rerun after either changes (a test checks
that the shipped tables match the bundled model and objects).
"""
import argparse
from pathlib import Path

import torch

from model.checkpoint import load_checkpoint
from model.data.objects import load_models
from model.engine import PoseEstimator
from model.head_train import object_tables
from model.latent_cache import LatentCacheConfig, tables_beside


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--objects", type=Path, required=True)
    p.add_argument("--bf16", action="store_true", help="tables for servers that run under bf16")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    out = tables_beside(a.checkpoint)
    # The folder is written as a cache here, and read-only wherever the checkpoint is used.
    model, _ = load_checkpoint(a.checkpoint)
    estimator = PoseEstimator(model, bf16=a.bf16, compile=True, encoder_batch=64,
                              latent_cache=LatentCacheConfig(cache_dir=out))
    ids, _ = object_tables(estimator, load_models(a.objects))
    print(f"tables of objects {ids} in {out}")


if __name__ == "__main__":
    main()
