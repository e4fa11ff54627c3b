"""The model side of the server: loading the estimator, the jobs the batcher runs, warm-up."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from client.stubs import pose_estimator_pb2 as pb
from model.network.checkpoint import CheckpointError, checkpoint_paths, load_checkpoint
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, EstimationResult, InferenceParams, WarmStart
from model.inference.latent_cache import LatentCacheConfig, default_cache_dir, with_shipped_tables
from model.inference.modes import ModeConfig
from model.inference.pipeline import PRESETS, Pipeline

from server.settings import ConfigError, ServerConfig
from server.objects import ServedObject


@dataclass(frozen=True)
class Job:
    """One object of one frame: a full search, or a warm start from a previous pose."""

    request: EstimationRequest
    warm_start: WarmStart | None = None

    @property
    def particles(self) -> int:
        return self.request.params.particles


def run_jobs(estimator: PoseEstimator, jobs: list[Job]) -> list[EstimationResult]:
    """Results in job order, full searches and warm starts together in one batched call."""
    return estimator.estimate_batch(
        [dataclasses.replace(job.request, warm_start=job.warm_start) for job in jobs]
    )


def resolve_device(name: str) -> str:
    """``auto`` is the GPU when there is one. Raises ConfigError for a GPU that is not there."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {name}: torch sees no CUDA device here; use --device cpu")
    if name != "cpu" and not name.startswith("cuda"):
        raise ConfigError(f"device {name!r}: expected auto, cpu, cuda or cuda:N")
    return name


def latent_cache_config(config: ServerConfig) -> LatentCacheConfig | None:
    """The estimator's latent-cache settings, ``None`` when the server renders instead."""
    if not config.latent_cache:
        return None
    return LatentCacheConfig(directions=config.latent_cache_directions,
                             cache_dir=Path(config.latent_cache_dir) if config.latent_cache_dir else default_cache_dir())


def load_estimator(
    checkpoint: str | Path, device: str, bf16: bool, latent_cache: LatentCacheConfig | None = None,
    compile: bool = False, pipeline: Pipeline = PRESETS["default"], modes: ModeConfig = ModeConfig(),
    light_warm_starts: bool = True, runtime: str = "auto",
) -> tuple[PoseEstimator, pb.ModelInfo]:
    """The estimator and what GetServerInfo says of its model. Raises ConfigError with the reason
    when the checkpoint cannot be loaded."""
    try:
        weights, _ = checkpoint_paths(checkpoint)
        if not weights.is_file():
            raise ConfigError(
                f"checkpoint {weights} not found: pass --checkpoint with a trained model "
                "(a NAME.safetensors beside its NAME.json)"
            )
        model, metadata = load_checkpoint(weights)
        _require_finite(model, weights)
    except CheckpointError as e:
        raise ConfigError(str(e)) from e
    try:
        estimator = PoseEstimator(model, device=device, bf16=bf16, compile=compile, modes=modes,
                                  light_warm_starts=light_warm_starts, runtime=runtime,
                                  latent_cache=with_shipped_tables(latent_cache, weights)).with_pipeline(pipeline)
    except ValueError as e:
        raise ConfigError(f"runtime: {e}") from None
    info = pb.ModelInfo(
        name=model.config.name,
        version="sha256:" + _file_sha256(weights)[:16],
        config_json=json.dumps(model.config.to_dict()),
        metadata={str(k): json.dumps(v) for k, v in metadata.items()},
        device=str(estimator.device),
    )
    return estimator, info


def warmup_job(obj: ServedObject, params: InferenceParams) -> Job:
    """A full search for ``obj`` seen 0.5 m ahead of the camera, its whole cloud as the scene:
    it runs every code path a request does, so the first real request pays no start-up cost."""
    scene = obj.cloud.points + np.array([0.0, 0.0, 0.5])
    return Job(EstimationRequest(scene_points=scene, obj=obj.cloud, params=params))


def _require_finite(model: torch.nn.Module, weights: Path) -> None:
    """safetensors has no checksum: damage inside the data section loads without complaint and
    would serve NaN poses, so look at the values themselves."""
    bad = [name for name, p in model.state_dict().items() if p.is_floating_point() and not torch.isfinite(p).all()]
    if bad:
        raise ConfigError(f"checkpoint {weights}: NaN or infinite weights in {bad[:5]}{' …' if len(bad) > 5 else ''} "
                          "(a damaged file?)")


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
