"""Build the latent tables that ship beside a checkpoint (``NAME.latents/``), so that a server with
the default settings (fp32, 2,562 directions) starts without encoding any table.

    python tools/ship_tables.py --checkpoint assets/model/default --objects assets/objects

Tables depend on the encoder and the object meshes only; rerun after either changes (a test checks
that the shipped tables match the bundled model and objects).
"""
import argparse
from pathlib import Path

import torch

from model.training.head_train import ship_tables


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--objects", type=Path, required=True)
    p.add_argument("--bf16", action="store_true", help="tables for servers that run under bf16")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    ids, out = ship_tables(a.checkpoint, a.objects, bf16=a.bf16)
    print(f"tables of objects {ids} in {out}")


if __name__ == "__main__":
    main()
