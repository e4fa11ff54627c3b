"""Checkpoints: weights as safetensors, configuration and metadata as JSON beside them.

A checkpoint ``NAME`` is the pair ``NAME.safetensors`` + ``NAME.json``; either path (or the stem)
names it. The JSON holds ``{"format": 1, "config": ModelConfig, "metadata": {...}}``. Nothing is
ever unpickled: a ``.pt``/``.pth``/``.ckpt`` file or any file that is not safetensors is refused.

Example:
    >>> import tempfile
    >>> from model.network.config import tiny
    >>> path = save_checkpoint(ScoreModel(tiny()), Path(tempfile.mkdtemp()) / "m", {"step": 0})
    >>> load_checkpoint(path)[1]["step"]
    0
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from model.network.config import ModelConfig
from model.network.score_model import ScoreModel

FORMAT_VERSION = 1
_PICKLE_SUFFIXES = {".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin"}


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded, with the reason."""


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """``(weights.safetensors, config.json)`` for a checkpoint named by either file or its stem."""
    path = Path(path)
    if path.suffix in _PICKLE_SUFFIXES:
        raise CheckpointError(f"checkpoint {path}: pickle files are refused; use a .safetensors checkpoint")
    stem = path.with_suffix("") if path.suffix in {".safetensors", ".json"} else path
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def tables_beside(checkpoint: str | Path) -> Path:
    """Where tables shipped with a checkpoint live: ``NAME.latents/`` beside ``NAME.safetensors``."""
    weights, _ = checkpoint_paths(checkpoint)
    return weights.with_suffix(".latents")


def save_checkpoint(model: ScoreModel, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``path.safetensors`` and ``path.json``; returns the weights path."""
    weights, meta = checkpoint_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(weights))
    doc = {"format": FORMAT_VERSION, "config": model.config.to_dict(), "metadata": metadata or {}}
    meta.write_text(json.dumps(doc, indent=2))
    return weights


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[ScoreModel, dict[str, Any]]:
    """Build the model from the JSON config and load the weights strictly.

    Raises:
        CheckpointError: missing files, a non-safetensors weights file, an unknown format, or
            weights that do not match the config (names and shapes listed).
    """
    weights, meta = checkpoint_paths(path)
    for p in (weights, meta):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {p}: file not found")
    try:
        doc = json.loads(meta.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"checkpoint {meta}: not valid JSON ({e})") from e
    if doc.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {meta}: format {doc.get('format')!r}, expected {FORMAT_VERSION}")
    try:
        config = ModelConfig.from_dict(doc["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {meta}: bad config ({e})") from e
    try:
        state = load_file(str(weights), device=map_location)
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"checkpoint {weights}: not a safetensors file ({e})") from e
    model = ScoreModel(config)
    _check_state(model, state, weights)
    model.load_state_dict(state, strict=True)
    return model, doc.get("metadata", {})


def _check_state(model: ScoreModel, state: dict[str, torch.Tensor], where: Path) -> None:
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: file {tuple(state[k].shape)} vs config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' …' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{' …' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(f"checkpoint {where}: weights do not match the config: " + ", ".join(parts))
