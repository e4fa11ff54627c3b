"""Typed model configurations and the named presets ``paper``, ``cpu`` and ``tiny``.

A :class:`ModelConfig` fully determines the network's parameter shapes and its input/output
conventions, so it travels with every checkpoint as JSON (see :mod:`model.network.checkpoint`).

Example:
    >>> cfg = preset("cpu")
    >>> ModelConfig.from_dict(cfg.to_dict()) == cfg
    True
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal


@dataclass(frozen=True)
class EncoderConfig:
    """Vector-neuron encoder sizes (docs/design.md#the-encoder). ``latent_vectors`` is D: the latent is ``(D, 3)``."""

    knn: int = 20
    stem_channels: int = 64
    hidden: int = 128
    blocks: int = 5
    latent_vectors: int = 94
    # 'mean' as the paper's code; 'max' is the original VN max-pool, which keeps more directions.
    pooling: Literal["mean", "max"] = "mean"


@dataclass(frozen=True)
class ScoreNetConfig:
    """Score head: time embedding, feature MLP and decoder.

    ``frame='camera'`` is the paper: flattened camera-frame latents plus the pose's ``[t, ω]``.
    ``frame='hypothesis'`` feeds the latents expressed in the hypothesis frame, ``H̃⁻¹ z``, so the
    head is invariant to the global pose (docs/design.md#the-score-head). ``alignment_features`` adds the torque-like
    vector and the mean offset between index-aligned scene and object latents. ``heads='split'``
    gives translation and rotation their own MLP, so neither part takes the other's gradient.
    """

    frame: Literal["camera", "hypothesis"] = "camera"
    alignment_features: bool = False
    heads: Literal["joint", "split"] = "joint"
    feature_layers: tuple[int, ...] = (512, 512, 512)
    feature_dim: int = 256
    decoder_layers: tuple[int, ...] = (256, 256)
    dropout: float = 0.2
    time_embed_dim: int = 128
    fourier_scale: float = 30.0


@dataclass(frozen=True)
class DiffusionConfig:
    """VE-SDE ``dx = σ^t dw`` noise schedule and the pose noise scales.

    ``std(t) = sqrt((σ^{2t} − 1) / (2 ln σ))``. The rotation noise is ``rotation_scale·std(t)``
    (radians per axis), the translation noise ``translation_scale·std(t)`` in network units.
    The paper uses 1 for both.
    """

    sigma: float = 0.5
    t_min: float = 1e-5
    t_max: float = 1.0
    rotation_scale: float = 1.0
    translation_scale: float = 1.0


@dataclass(frozen=True)
class CloudConfig:
    """Point-cloud sizes and units.

    ``unit_m`` is the network's length unit (the paper's ``pc_scale`` of 500 mm).
    ``object_points`` face centroids are kept per object; the partial render and the scene cloud
    are each resampled to ``points``.
    """

    points: int = 1024
    object_points: int = 2048
    unit_m: float = 0.5
    # Training-time front-facing threshold noise: ε ~ N(0, std) clipped to ±clip, per sample.
    render_noise_std: float = 0.1
    render_noise_clip: float = 0.3


@dataclass(frozen=True)
class ModelConfig:
    name: str = "paper"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    score_net: ScoreNetConfig = field(default_factory=ScoreNetConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    cloud: CloudConfig = field(default_factory=CloudConfig)
    # A second encoder of the same sizes for scene clouds (model.training.scene_adapt): the sensor's
    # clouds are noisy, cut and grown by masks where the object renders are clean, so the scene
    # side can adapt to them while the object side, and with it every latent table, stays as it is.
    scene_encoder: bool = False

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Build from a dict, rejecting unknown keys so a typo never passes silently."""
        sections = {
            "encoder": EncoderConfig,
            "score_net": ScoreNetConfig,
            "diffusion": DiffusionConfig,
            "cloud": CloudConfig,
        }
        unknown = set(data) - {"name", "scene_encoder", *sections}
        if unknown:
            raise ValueError(f"model config: unknown keys {sorted(unknown)}")
        scene_encoder = data.get("scene_encoder", False)
        if not isinstance(scene_encoder, bool):
            raise ValueError(f"model config: scene_encoder must be true or false, got {scene_encoder!r}")
        kwargs: dict[str, Any] = {"name": str(data.get("name", "custom")), "scene_encoder": scene_encoder}
        for key, section in sections.items():
            kwargs[key] = _section_from_dict(section, data.get(key, {}), key)
        return cls(**kwargs)

    @classmethod
    def from_json(cls, path: str | Path) -> "ModelConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))


def _section_from_dict(section: type, values: dict[str, Any], where: str):
    names = {f.name: f for f in dataclasses.fields(section)}
    unknown = set(values) - set(names)
    if unknown:
        raise ValueError(f"model config: unknown keys in '{where}': {sorted(unknown)}")
    # JSON has no tuples; the dataclasses are frozen and hashable, so lists become tuples.
    return section(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def paper() -> ModelConfig:
    """The paper's sizes (reference code with the paper's D = 94)."""
    return ModelConfig(name="paper")


def cpu() -> ModelConfig:
    """A reduced model that trains in hours on 2 CPU cores.

    Hypothesis-frame inputs, alignment features and split heads
    (docs/design.md#training-the-score-model); max pooling keeps the latent from collapsing onto
    the camera ray; noise scales matched to where an object can be
    (within a few cm of the scene centroid) and to a near-uniform rotation at t = 1.
    """
    return ModelConfig(
        name="cpu",
        encoder=EncoderConfig(knn=16, stem_channels=32, hidden=64, blocks=3, latent_vectors=32, pooling="max"),
        score_net=ScoreNetConfig(
            frame="hypothesis",
            alignment_features=True,
            heads="split",
            feature_layers=(256, 256),
            feature_dim=256,
            decoder_layers=(256,),
            dropout=0.0,
            time_embed_dim=64,
        ),
        diffusion=DiffusionConfig(rotation_scale=2.0, translation_scale=0.25),
        cloud=CloudConfig(points=512, object_points=1024),
    )


def tiny() -> ModelConfig:
    """A very small model for tests: same structure as ``cpu``, a fraction of its cost."""
    return ModelConfig(
        name="tiny",
        encoder=EncoderConfig(knn=8, stem_channels=8, hidden=16, blocks=2, latent_vectors=8, pooling="max"),
        score_net=ScoreNetConfig(
            frame="hypothesis",
            alignment_features=True,
            heads="split",
            feature_layers=(64,),
            feature_dim=64,
            decoder_layers=(64,),
            dropout=0.0,
            time_embed_dim=16,
        ),
        diffusion=DiffusionConfig(rotation_scale=2.0, translation_scale=0.15),
        cloud=CloudConfig(points=128, object_points=256),
    )


PRESETS = {"paper": paper, "cpu": cpu, "tiny": tiny}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown model config '{name}': expected one of {sorted(PRESETS)} or a JSON file")
    return PRESETS[name]()


def load_config(name_or_path: str) -> ModelConfig:
    """A preset name, or the path of a JSON config file."""
    if name_or_path in PRESETS:
        return preset(name_or_path)
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f"unknown model config '{name_or_path}': not a preset {sorted(PRESETS)} nor a file")
    return ModelConfig.from_json(path)


def from_settings(config: type, text: str, base: Any = None):
    """The dataclass ``config`` with its defaults (or the instance ``base``) overridden by ``text``:
    ``from_settings(SamplerConfig, 'noise_scale=0.01,rank_units=score')``. Values are typed by the
    defaults (a tuple's items are ``:``-separated: ``rank_times=0.1:0.2``; ``none`` is ``None``
    where the field may be ``None``). Raises ``ValueError``
    naming an unknown setting, a mistyped value, or what the dataclass itself refuses."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    out: dict[str, Any] = {}
    for item in filter(None, text.split(",")):
        name, _, value = item.partition("=")
        if name not in fields:
            raise ValueError(f"unknown setting '{name}'; known: {', '.join(sorted(fields))}")
        default = getattr(config, name)
        try:
            if value.lower() == "none" and "None" in str(fields[name].type):
                out[name] = None
            elif isinstance(default, tuple):
                item = type(default[0]) if default else float
                out[name] = tuple(item(x) for x in value.split(":"))
            elif isinstance(default, bool):  # bool('false') is True
                out[name] = {"true": True, "false": False, "1": True, "0": False}[value.lower()]
            else:
                out[name] = value if isinstance(default, str) else type(default)(value)
        except (ValueError, KeyError):
            raise ValueError(f"setting {name}: '{value}' is not a {type(default).__name__}") from None
    return config(**out) if base is None else dataclasses.replace(base, **out)
