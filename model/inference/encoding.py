"""The score model's encoders as the estimator runs them: clouds in chunks, under bf16 autocast
where asked, and a compiled encoder held to the few batch sizes it is compiled for."""
from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext

import torch

from model.network.score_model import ScoreModel, encoders

EncodeFn = Callable[[torch.Tensor], torch.Tensor]  # network-frame clouds (B, N, 3) -> latents (B, D, 3)


class Encoder:
    """Encodes clouds of ``points`` points into ``latent_vectors`` vectors, ``batch`` clouds a call.

    Args:
        object_fn, scene_fn: the model's encoder of object renders and of observed scene clouds
            (the same function where the model has no scene encoder of its own).
        device: where the clouds are.
        bf16: encode under bf16 autocast.
        batch: clouds per encoder call; small batches are faster on CPU (memory-bound).
        compiled: the functions are ``torch.compile``d, so a short chunk is padded to a power of two.
    """

    def __init__(self, object_fn: EncodeFn, scene_fn: EncodeFn, points: int, latent_vectors: int,
                 device: torch.device, bf16: bool = False, batch: int = 8, compiled: bool = False):
        self.object_fn, self.scene_fn = object_fn, scene_fn
        self.points, self.latent_vectors = points, latent_vectors
        self.device, self.bf16, self.batch, self.compiled = device, bf16, batch, compiled

    @classmethod
    def of(cls, model: ScoreModel, device: torch.device, bf16: bool = False, batch: int = 8,
           compile: bool = False) -> "Encoder":
        """The encoders of ``model``, ``torch.compile``d where ``compile``."""
        object_fn, scene_fn = encoders(model, compile)
        return cls(object_fn, scene_fn, model.config.cloud.points, model.config.encoder.latent_vectors, device, bf16,
                   batch, compile)

    def __call__(self, clouds: torch.Tensor, scene: bool = False) -> torch.Tensor:
        """Network-frame clouds ``(B, N, 3) -> (B, D, 3)`` float32, in chunks: object renders, or
        observed scene clouds where ``scene``."""
        encode = self.scene_fn if scene else self.object_fn
        autocast = torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else nullcontext()
        out = []
        with autocast:
            for chunk in clouds.split(self.batch):
                n = len(chunk)
                if self.compiled and n < self.batch:
                    # A compiled encoder recompiles for every new batch size: pad a short chunk to
                    # a power of two, so a single scene costs one cloud, not a whole batch.
                    size = min(self.batch, 1 << (n - 1).bit_length())
                    chunk = torch.cat([chunk, chunk[:1].expand(size - n, -1, -1)])
                out.append(encode(chunk)[:n].float())
        return torch.cat(out) if out else clouds.new_zeros(0, self.latent_vectors, 3)

    @torch.inference_mode()
    def warm_up(self) -> None:
        """Encode a batch of every chunk size a compiled encoder meets (powers of two up to
        ``batch``), so that no request pays for a compilation. No-op when not compiled."""
        size = 1
        while self.compiled and size <= self.batch:
            gen = torch.Generator().manual_seed(size)
            clouds = torch.randn(size, self.points, 3, generator=gen).to(self.device) * 0.1
            self(clouds)
            if self.scene_fn is not self.object_fn:
                self(clouds, scene=True)
            size *= 2
