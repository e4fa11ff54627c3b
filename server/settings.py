"""The server's configuration: one flat dataclass whose fields are the command-line flags, the
keys of a ``--config`` file (JSON or TOML) and ``PARTICLEPOSE_<SETTING>`` environment variables.
Flags override the environment, the environment overrides the file, the file the defaults.

Example:
    >>> ServerConfig(port=6000).port
    6000
    >>> config_from_mapping({"max-queue-size": 8}).max_queue_size
    8
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from model.data import ASSETS
from model.network.config import from_settings
from model.inference.modes import ModeConfig
from model.inference.pipeline import pipeline
from model.inference.refine import RefineConfig
from model.inference.sampler import SamplerConfig
from model.inference.selection import RULES

DEFAULT_OBJECTS = ASSETS / "objects"
DEFAULT_CHECKPOINT = ASSETS / "model" / "default.safetensors"
MIB = 1024 * 1024


class ConfigError(ValueError):
    """A configuration the server cannot start with; the message says which setting and why."""


def _opt(default: Any, help: str) -> Any:
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class ServerConfig:
    host: str = _opt("127.0.0.1", "address to listen on")
    port: int = _opt(50051, "gRPC port (0: any free port)")
    model: str = _opt("", "a model bundle, a bundled name (particlepose models: default, generalist, ycbv) or a bundle folder; "
                          "sets the checkpoint, and the objects unless --objects names others")
    objects: str = _opt(str(DEFAULT_OBJECTS), "BOP models folder of the objects to serve")
    checkpoint: str = _opt(str(DEFAULT_CHECKPOINT), "model checkpoint (.safetensors with its .json)")
    device: str = _opt("auto", "auto, cpu, cuda or cuda:N")
    bf16: bool = _opt(False, "encode under bf16 autocast (fast on GPUs and AMX CPUs)")
    compile: bool = _opt(False, "torch.compile the encoder (about 2× faster encodes on CPU); warm-up then "
                                "compiles every chunk size first, a minute or two")
    latent_cache: bool = _opt(True, "look object latents up in per-object tables built at start-up (once per "
                                    "model and mesh: tables persist on disk) instead of rendering and encoding "
                                    "them; k = 1 fidelity at k ≫ 10 speed, and what the bundled head is trained on")
    latent_cache_directions: int = _opt(2562, "viewing directions per object table")
    runtime: str = _opt("auto", "what takes the latent cache's Langevin steps: onnxruntime (the step as one ONNX "
                                "Runtime graph, traced at warm-up, CPU only), torch (eager), or auto (onnxruntime "
                                "on a CPU with the latent cache, else torch)")
    preset: str = _opt("default", "the pipeline: default (ICP, the depth check, the joint ranking) or "
                                  "paper (the paper's sampler and ranking, no ICP, no depth check, no second "
                                  "look); sampler, refine, verify and second_look override it")
    refine: bool | None = _opt(None, "ICP every final pose onto the observed depth before ranking (not the paper's "
                                     "method; on in the default preset, about 2× the inference time with the "
                                     "latent cache)")
    verify: bool | None = _opt(None, "weigh the ranking by how much of each pose the frame's depth image contradicts "
                                     "(surface that would hide depth seen behind it; not the paper's method; on "
                                     "in the default preset)")
    second_look: bool | None = _opt(None, "estimate again on the points the first estimate's best poses explain, "
                                          "where it leaves 2% of the cloud or more unexplained (background a "
                                          "grown mask let in; not the paper's method; on in the default preset)")
    clean_masks: bool = _opt(True, "drop what cannot be the object from each mask before estimating: the support "
                                   "plane around it, surfaces apart from it with background between, specks, points beyond the "
                                   "object's diameter (model.inference.clean); a mask left empty fails that object "
                                   "with FAILED_PRECONDITION")
    sampler: str = _opt("", "sampler settings over the preset's, FIELD=VALUE,... (e.g. noise_scale=0.5)")
    icp: str = _opt("", "ICP settings over the defaults, FIELD=VALUE,... (e.g. iterations=5; model.inference.refine)")
    latent_cache_dir: str = _opt("", "where tables persist, keyed by encoder and mesh hashes "
                                     "(empty: $PARTICLEPOSE_CACHE_DIR or ~/.cache/particlepose/latents)")
    torch_threads: int = _opt(0, "CPU threads of torch's operators (0: torch's default); 1 avoids "
                                 "oversubscription on a shared machine")
    workers: int = _opt(16, "most PoseEstimator RPCs in progress at once (a stream holds one for its life); "
                            "beyond it a call gets RESOURCE_EXHAUSTED; health checks and reflection do not count")
    max_batch_particles: int = _opt(256, "pose particles per device batch")
    max_queue_delay_ms: float = _opt(5.0, "how long the first frame of a batch waits for more")
    max_queue_size: int = _opt(64, "frames waiting for a batch before RESOURCE_EXHAUSTED")
    max_particles: int = _opt(256, "most particles a request may ask for per object")
    max_steps: int = _opt(1000, "most Langevin steps a request may ask for")
    frame_budget_ms: float = _opt(5000.0, "most inference time one frame may ask for, from the cost of a particle-step "
                                          "measured at start-up; beyond it RESOURCE_EXHAUSTED (0: no budget)")
    max_objects_per_request: int = _opt(16, "most object queries in one frame")
    min_scene_points: int = _opt(16, "fewer valid depth pixels under a mask fail that object")
    default_particles: int = _opt(20, "particles when a request leaves it unset")
    default_steps: int | None = _opt(None, "Langevin steps when a request leaves it unset (unset: the preset's, "
                                           "25 for default and 100 for paper)")
    default_render_interval: int = _opt(1, "rendering interval k when a request leaves it unset")
    default_selection: str | None = _opt(None, "selection rule when a request leaves it unset: score, latent or "
                                               "joint (unset: the preset's, joint for default and score for paper)")
    default_num_hypotheses: int = _opt(0, "hypotheses returned when a request leaves it unset (0: all)")
    default_max_modes: int = _opt(0, "modes returned when a request leaves it unset (0: all)")
    mode_rotation_deg: float = _opt(ModeConfig.rotation_deg, "hypotheses within this rotation (degrees, up to the "
                                                              "object's symmetries) of each other are one mode")
    mode_translation: float = _opt(ModeConfig.translation, "... and within this distance between their object "
                                                           "centres, in object diameters")
    mode_residual: float = _opt(ModeConfig.residual, "modes whose fit residuals differ by at most this share of the "
                                                     "smaller are indistinguishable ...")
    mode_violation: float = _opt(ModeConfig.violation, "... if their free-space violations differ by at most this")
    mode_near_symmetric_only: bool = _opt(ModeConfig.near_symmetric_only, "... and one is the other turned by a "
                                                                          "near-symmetry of the object's shape")
    tracking_start_time: float = _opt(0.15, "diffusion time a warm start begins at, in (0, 1]")
    tracking_lost_fit_ratio: float = _opt(1.5, "a warm start whose best pose's fit residual exceeds this ratio times "
                                               "the track's last full search's is lost (inf: never)")
    tracking_lost_score_ratio: float = _opt(math.inf, "... as is one whose score-rule key exceeds this ratio times the "
                                                      "last full search's (inf, the default: never)")
    tracking_particles: int = _opt(5, "particles of a warm start (tracking), at most the request's own")
    tracking_scene_sample: int = _opt(256, "points of the scene cloud a warm start draws, encodes and fits (0: the "
                                           "model's own, as a full search)")
    tracking_light: bool = _opt(True, "a warm start leaves out the polish of the best-fitting particles and the "
                                      "second look, and refines its half turns in its one ICP pass (a lost "
                                      "track's full search has both and two passes)")
    max_receive_message_bytes: int = _opt(64 * MIB, "largest request message")
    max_send_message_bytes: int = _opt(16 * MIB, "largest response message")
    metrics_host: str = _opt("127.0.0.1", "address of the Prometheus metrics endpoint")
    metrics_port: int = _opt(9464, "Prometheus metrics port (0: any free port, -1: off)")
    tls_cert: str = _opt("", "server certificate chain (PEM); with tls_key, serves TLS")
    tls_key: str = _opt("", "server private key (PEM)")
    tls_client_ca: str = _opt("", "CA bundle (PEM) that client certificates must chain to (mutual TLS)")
    # repr=False: a config printed in a log or a traceback must not show the secret.
    auth_token: str = field(default="", repr=False, metadata={
        "help": "bearer token every call but health checks must send (visible to ps: prefer auth_token_file "
                "or $PARTICLEPOSE_AUTH_TOKEN)"})
    auth_token_file: str = _opt("", "file holding the bearer token (surrounding whitespace ignored)")
    grace_s: float = _opt(10.0, "on shutdown (and when a connection reaches max_connection_age_s), how long "
                                "in-flight calls may take to finish")
    max_connection_age_s: float = _opt(0.0, "close each client connection after this long (GOAWAY, then grace_s for "
                                            "its open calls), so clients reconnect and re-resolve DNS (0: never)")
    log_level: str = _opt("INFO", "DEBUG, INFO, WARNING or ERROR")

    def __post_init__(self) -> None:
        problems = []
        for name in ("workers", "max_batch_particles", "max_queue_size", "max_particles", "max_steps",
                     "max_objects_per_request", "min_scene_points", "default_particles",
                     "default_render_interval", "max_receive_message_bytes", "max_send_message_bytes"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be ≥ 1, got {getattr(self, name)}")
        for name in ("port", "metrics_port"):
            low = -1 if name == "metrics_port" else 0
            if not low <= getattr(self, name) <= 65535:
                problems.append(f"{name} must be in [{low}, 65535], got {getattr(self, name)}")
        for name in ("max_queue_delay_ms", "grace_s", "max_connection_age_s", "frame_budget_ms"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                problems.append(f"{name} must be ≥ 0, got {getattr(self, name)}")
        if self.latent_cache_directions < 4:
            problems.append(f"latent_cache_directions must be ≥ 4, got {self.latent_cache_directions}")
        for name, check in (("preset", lambda: pipeline(self.preset)),
                            ("sampler", lambda: from_settings(SamplerConfig, self.sampler)),
                            ("icp", lambda: from_settings(RefineConfig, self.icp))):
            try:
                check()
            except ValueError as e:
                problems.append(f"{name}: {e}")
        if self.torch_threads < 0:
            problems.append(f"torch_threads must be ≥ 0, got {self.torch_threads}")
        for name in ("default_num_hypotheses", "default_max_modes"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be ≥ 0, got {getattr(self, name)}")
        for name in ("mode_rotation_deg", "mode_translation", "mode_residual", "mode_violation"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                problems.append(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        if self.default_selection is not None and self.default_selection not in RULES:
            problems.append(f"default_selection must be one of {RULES}, got {self.default_selection!r}")
        if self.default_steps is not None and self.default_steps < 1:
            problems.append(f"default_steps must be ≥ 1, got {self.default_steps}")
        if self.default_particles > self.max_particles:
            problems.append(f"default_particles {self.default_particles} exceeds max_particles {self.max_particles}")
        try:
            if self.full_search_steps > self.max_steps:
                problems.append(f"default_steps {self.full_search_steps} exceeds max_steps {self.max_steps}")
        except ValueError:
            pass  # an unknown preset, named above
        if self.max_particles > self.max_batch_particles:
            problems.append(f"max_particles {self.max_particles} exceeds max_batch_particles {self.max_batch_particles}: "
                            "such a request could never be batched")
        if not 0.0 < self.tracking_start_time <= 1.0:
            problems.append(f"tracking_start_time must be in (0, 1], got {self.tracking_start_time}")
        for name in ("tracking_lost_fit_ratio", "tracking_lost_score_ratio"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0 (inf: never lost), got {getattr(self, name)}")
        if self.tracking_particles < 1:
            problems.append(f"tracking_particles must be ≥ 1, got {self.tracking_particles}")
        if self.tracking_scene_sample < 0:
            problems.append(f"tracking_scene_sample must be ≥ 0 (0: the model's own), got {self.tracking_scene_sample}")
        if bool(self.tls_cert) != bool(self.tls_key):
            problems.append("tls_cert and tls_key go together")
        if self.tls_client_ca and not self.tls_cert:
            problems.append("tls_client_ca needs tls_cert and tls_key")
        if self.auth_token and self.auth_token_file:
            problems.append("auth_token and auth_token_file exclude each other")
        if self.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            problems.append(f"log_level must be DEBUG, INFO, WARNING or ERROR, got {self.log_level!r}")
        if problems:
            raise ConfigError("server config: " + "; ".join(problems))

    @property
    def full_search_steps(self) -> int:
        """``default_steps``, else the preset's steps."""
        return self.default_steps if self.default_steps is not None else pipeline(self.preset).steps

    @property
    def selection(self) -> str:
        """``default_selection``, else the preset's rule."""
        return self.default_selection if self.default_selection is not None else pipeline(self.preset).selection

    @property
    def modes(self) -> ModeConfig:
        """The mode tolerances (model.inference.modes)."""
        return ModeConfig(self.mode_rotation_deg, self.mode_translation, self.mode_residual, self.mode_violation,
                          self.mode_near_symmetric_only)

    @property
    def tls(self) -> bool:
        return bool(self.tls_cert)


def _fields() -> dict[str, tuple[type, dataclasses.Field]]:
    """Each setting's type (``bool`` for ``bool | None``: None means the preset's) and field."""
    hints = typing.get_type_hints(ServerConfig)
    return {f.name: (next(a for a in typing.get_args(hints[f.name]) if a is not type(None))
                     if typing.get_args(hints[f.name]) else hints[f.name], f)
            for f in dataclasses.fields(ServerConfig)}


def config_from_mapping(values: Mapping[str, Any], base: ServerConfig | None = None) -> ServerConfig:
    """``base`` (default: the defaults) with ``values`` applied; keys may use ``-`` or ``_``.

    Raises ConfigError for an unknown key or a value of the wrong type.
    """
    fields = _fields()
    updates: dict[str, Any] = {}
    for key, value in values.items():
        name = key.replace("-", "_")
        if name not in fields:
            raise ConfigError(f"server config: unknown key {key!r}")
        kind = fields[name][0]
        ok = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            raise ConfigError(f"server config: {key} must be {kind.__name__}, got {value!r}")
        updates[name] = value
    return dataclasses.replace(base or ServerConfig(), **updates)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The key-value table of a ``.json`` or ``.toml`` file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path}: not found")
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(path.read_text())
        elif path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            raise ConfigError(f"config file {path}: expected a .json or .toml file")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"config file {path}: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a table of settings")
    return data


ENV_PREFIX = "PARTICLEPOSE_"
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def config_from_env(environ: Mapping[str, str]) -> dict[str, Any]:
    """Typed settings from ``PARTICLEPOSE_<SETTING>`` variables, e.g. ``PARTICLEPOSE_MAX_QUEUE_SIZE=8``.
    Other variables with the prefix are not settings and are left alone (``auth_token`` is read by
    :mod:`server.auth`, after the token file). Raises ConfigError for a value of the wrong type."""
    values: dict[str, Any] = {}
    for name, (kind, _) in _fields().items():
        var = ENV_PREFIX + name.upper()
        if name == "auth_token" or var not in environ:
            continue
        raw = environ[var].strip()
        try:
            if kind is bool:
                if raw.lower() not in _TRUE + _FALSE:
                    raise ValueError
                values[name] = raw.lower() in _TRUE
            else:
                values[name] = kind(raw)
        except ValueError:
            raise ConfigError(f"server config: ${var} must be {kind.__name__}, got {raw!r}") from None
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and one flag per setting; unset flags stay ``None`` so that the file's
    values show through."""
    parser.add_argument("--config", metavar="FILE", help="JSON or TOML file with the settings below")
    for name, (kind, f) in _fields().items():
        flag = "--" + name.replace("_", "-")
        default = "the preset's" if f.default is None else f.default
        # argparse expands %-formats in help; these texts are prose ("2% of the cloud"), not formats.
        help_text = f"{f.metadata['help']} (default: {default})".replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            parser.add_argument(flag, type=kind, default=None, metavar=name.split("_")[-1].upper(), help=help_text)


def config_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> ServerConfig:
    """Defaults, then the ``--config`` file, then the environment (``os.environ`` unless given),
    then the flags."""
    base = config_from_mapping(read_config_file(args.config)) if args.config else ServerConfig()
    base = config_from_mapping(config_from_env(os.environ if environ is None else environ), base)
    flags = {name: getattr(args, name) for name in _fields() if getattr(args, name, None) is not None}
    return config_from_mapping(flags, base)
