"""The ``particlepose`` command line: one sub-command per job.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "make-dataset": ("model.data.generate", "render a BOP-format dataset of the bundled objects"),
    "train": ("model.training.train", "train the score model by denoising score matching"),
    "train-head": ("model.training.head_train", "train the score head alone on frozen encoder latents (stage 3)"),
    "adapt-encoder": ("model.training.scene_adapt", "train a scene encoder of the model's own on sensor-like clouds, "
                                           "with the head and the latent tables frozen"),
    "evaluate": ("model.evaluation.run", "run the estimator on a BOP split and score it"),
    "fit": ("model.training.fit", "fit a servable model bundle to a BOP models folder (render, train, tables, evaluate)"),
    "models": ("model.network.bundle", "list the bundled models with their objects, training data and figures"),
    "build-tables": ("model.training.build_tables", "build (or find) the latent tables of a bundle's objects ahead of serving"),
    "serve": ("server.app", "serve the gRPC pose-estimation API"),
    "bench": ("particlepose.bench.service", "latent cache against k = 1 and k = 10, and server throughput under load"),
    "bench-tracking": ("particlepose.bench.tracking", "compare streaming-as-tracking with per-frame estimation"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="particlepose", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        command = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(command)
        command.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Latent table builds report their progress through logging; `serve` replaces this with JSON lines.
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
