"""Training stage 3: the score head alone, on frozen encoder latents (docs/design.md#training-the-score-model).

With the encoder in the loop a step renders and encodes every noisy pose: about 2 steps/s of
32 poses on 2 cores. With the encoder frozen, each training scene is encoded once (a few clouds
per target), and the object latent at any pose comes from the object's latent table,
``z_o = R·L(d) + t`` (:mod:`model.inference.latent_cache`), which is exactly what inference with the cache
feeds the head. A step then costs the head alone, so the head sees about a thousand times more
noisy poses per CPU hour. The loss is the same DSM loss (:func:`model.network.diffusion.dsm_loss`).

Checkpoints hold the whole model (the frozen encoder unchanged), so they load wherever a
stage-1/2 checkpoint does.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import shutil
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from model.network.checkpoint import load_checkpoint, tables_beside
from model.network.diffusion import dsm_loss, perturb, sample_times
from model.inference.estimator import PoseEstimator
from model.inference.types import ObjectCloud
from model.inference.latent_cache import (
    LatentCacheConfig, LatentTable, encoder_digest, posed_latents, table_file, table_label,
)
from model.network.score_model import ScoreModel
from model.training.train import band_summary, checkpointed_loop, cosine_lr, has_checkpoint, load_training_state, make_batch
from model.training.train_data import TrainScene


@dataclass(frozen=True)
class HeadTrainConfig:
    """``samples_per_target``: scene clouds drawn (and encoded) per training target, the only
    variety the frozen latents have besides the pose noise."""

    steps: int = 20000
    batch: int = 1024
    samples_per_target: int = 4
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 200
    grad_clip: float = 1.0
    rotation_weight: float = 2.0
    time_power: float = 2.0
    seed: int = 0
    checkpoint_every_s: float = 180.0
    val_every: int = 500
    val_poses: int = 8192
    log_every: int = 50


@dataclass
class LatentSet:
    """Encoded scenes in the network frame, one row per scene cloud.

    ``z_s (N, D, 3)``, ground truth ``R (N, 3, 3)``, ``t (N, 3)``, camera centre ``camera (N, 3)``,
    ``obj (N,)`` long: the row's index into the sorted object ids.
    """

    z_s: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    camera: torch.Tensor
    obj: torch.Tensor

    def __len__(self) -> int:
        return len(self.z_s)

    def save(self, path: Path, key: str) -> None:
        tmp = path.with_suffix(".tmp")
        save_file({k: v.contiguous() for k, v in asdict(self).items()}, str(tmp), metadata={"key": key})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, key: str) -> "LatentSet | None":
        """The set saved at ``path`` if it was saved under ``key`` (see :func:`latent_set_key`), else None."""
        from safetensors import safe_open

        if not path.is_file():
            return None
        with safe_open(str(path), "pt") as f:
            if (f.metadata() or {}).get("key") != key:
                return None
        return cls(**load_file(str(path)))


def latent_set_key(encoder_hash: str, scenes: list[TrainScene], samples: int, seed: int) -> str:
    """SHA-256 of what an encoded set depends on: the encoder, the scenes and how they are sampled."""
    h = hashlib.sha256(json.dumps({"encoder": encoder_hash, "samples": samples, "seed": seed}).encode())
    for scene in scenes:
        h.update(np.int64(scene.obj_id).tobytes())
        for array in (scene.points, scene.R, scene.t):
            h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()


def encode_scenes(estimator: PoseEstimator, scenes: list[TrainScene], obj_ids: list[int], samples: int,
                  seed: int, chunk: int = 64, progress: bool = True) -> LatentSet:
    """Encode ``samples`` random clouds of every scene with the estimator's (frozen) encoder."""
    cloud = estimator.config.cloud
    rng = np.random.default_rng(seed)
    index = {k: i for i, k in enumerate(obj_ids)}
    work = [s for s in scenes for _ in range(samples)]
    parts: list[LatentSet] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(work), desc="encode scenes", unit="cloud")
    with torch.inference_mode():
        for start in range(0, len(work), chunk):
            group = work[start:start + chunk]
            batch = make_batch(group, cloud.points, cloud.unit_m, rng)
            z_s = estimator.encode(batch.scenes.to(estimator.device), scene=True).cpu()
            parts.append(LatentSet(z_s, batch.R, batch.t, batch.camera,
                                   torch.tensor([index[s.obj_id] for s in group])))
            if bar is not None:
                bar.update(len(group))
    if bar is not None:
        bar.close()
    return LatentSet(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(LatentSet)))


def with_new_head(model: ScoreModel, changes: dict) -> ScoreModel:
    """``model``'s encoders under a freshly initialised head: the old head settings with ``changes``
    (``ScoreNetConfig`` fields, e.g. ``{"feature_layers": [512, 512]}``)."""
    from model.network.config import ModelConfig

    data = model.config.to_dict()
    unknown = set(changes) - set(data["score_net"])
    if unknown:
        raise ValueError(f"new head: unknown score_net settings {sorted(unknown)}")
    data["score_net"].update(changes)
    new = ScoreModel(ModelConfig.from_dict(data))
    new.encoder.load_state_dict(model.encoder.state_dict())
    if model.scene_encoder is not None:
        new.scene_encoder.load_state_dict(model.scene_encoder.state_dict())
    return new


class HeadTrainer:
    """DSM steps of the score head on a :class:`LatentSet`; ``tables[i]`` belongs to object
    index ``i``. Has the ``model``, ``optimizer`` and ``step`` that the checkpoint writers use."""

    def __init__(self, model: ScoreModel, tables: list[LatentTable], config: HeadTrainConfig):
        self.model, self.tables, self.config = model, tables, config
        model.requires_grad_(False)
        model.score_net.requires_grad_(True)
        self.optimizer = torch.optim.AdamW(model.score_net.parameters(), lr=config.lr,
                                           weight_decay=config.weight_decay)
        self.step = 0

    def lr_at(self, step: int) -> float:
        return cosine_lr(step, self.config.lr, self.config.warmup_steps, self.config.steps)

    def residuals(self, data: LatentSet, rows: torch.Tensor, gen: torch.Generator
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Noisy poses of ``rows`` and the head's raw score there.
        ``-> f (B, 6), z (B, 6), time (B,)``."""
        diffusion = self.model.config.diffusion
        # posed_latents takes runs of one object each: sort the rows by object.
        rows = rows[torch.argsort(data.obj[rows], stable=True)]
        time_ = sample_times(len(rows), diffusion, gen, power=self.config.time_power)
        R, t, z = perturb(data.R[rows], data.t[rows], time_, diffusion, gen)
        counts = torch.bincount(data.obj[rows], minlength=len(self.tables)).tolist()
        present = [(tab, n) for tab, n in zip(self.tables, counts) if n]
        z_o = posed_latents([tab for tab, _ in present], R, t, data.camera[rows], [n for _, n in present])
        f = self.model.raw_score(data.z_s[rows], z_o, R, t, time_)
        return f, z, time_

    def train_step(self, data: LatentSet, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One optimizer step on a random batch. ``-> sq (B, 6), z² (B, 6), time (B,)``."""
        self.model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(self.step)
        rows = torch.randint(len(data), (self.config.batch,), generator=gen)
        f, z, time_ = self.residuals(data, rows, gen)
        self.optimizer.zero_grad(set_to_none=True)
        dsm_loss(f, z, self.config.rotation_weight).total.backward()
        if self.config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.score_net.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.step += 1
        return ((f + z) ** 2).detach(), (z ** 2).detach(), time_

    @torch.no_grad()
    def validate(self, data: LatentSet, seed: int = 12345) -> dict[str, float]:
        """Held-out loss ratios per part and band (1.0 = predicting zero), on the same
        ``val_poses`` noisy poses every time."""
        self.model.eval()
        gen = torch.Generator().manual_seed(seed)
        rows = torch.randint(len(data), (self.config.val_poses,), generator=gen)
        sq, z2, times = [], [], []
        for part in rows.split(self.config.batch):
            f, z, time_ = self.residuals(data, part, gen)
            sq.append((f + z) ** 2)
            z2.append(z ** 2)
            times.append(time_)
        return band_summary(torch.cat(times), torch.cat(sq), torch.cat(z2))


def object_tables(estimator: PoseEstimator, models: dict) -> tuple[list[int], list[LatentTable]]:
    """The sorted object ids and their latent tables, built (or loaded from the caches) from the
    same object clouds as inference uses. The tables are inference-mode tensors, as
    :meth:`PoseEstimator.prepare` makes them."""
    ids = sorted(models)
    tables = []
    for k in ids:
        with table_label(f"obj {k}"):
            tables.append(estimator.prepare(ObjectCloud.of(models[k], estimator.config.cloud.object_points)))
    return ids, tables


def ship_tables(checkpoint: Path, objects: Path, device: str = "cpu", bf16: bool = False,
                compile: bool = True, sources: tuple[Path, ...] = ()) -> tuple[list[int], Path]:
    """Build the latent tables of every object in the BOP models folder ``objects`` into
    ``CHECKPOINT.latents/``, where any later use of the checkpoint reads them (read-only); returns
    the object ids and the folder. A table already in one of the cache folders ``sources`` (the
    training tables, the starting bundle's) is copied, not built again: the encoder is frozen, so
    a table with the same key is the same table."""
    from model.data.objects import load_models

    out = tables_beside(checkpoint)
    model, _ = load_checkpoint(checkpoint)
    estimator = PoseEstimator(model, device=device, bf16=bf16, compile=compile, encoder_batch=64,
                              latent_cache=LatentCacheConfig(cache_dir=out))
    models = load_models(objects)
    for obj in models.values():
        key = estimator.table_key(ObjectCloud.of(obj, estimator.config.cloud.object_points))
        found = next((path for path in (table_file(src, key) for src in sources) if path.is_file()), None)
        if found is not None and not table_file(out, key).is_file():
            out.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(found, table_file(out, key))
    ids, _ = object_tables(estimator, models)
    return ids, out


def fit_head(
    model: ScoreModel, train: list[TrainScene], val: list[TrainScene], models: dict, config: HeadTrainConfig,
    out_dir: str | Path, resume: bool = False, bf16: bool = False, compile: bool = False,
    cache: LatentCacheConfig = LatentCacheConfig(), latents_dir: str | Path | None = None, progress: bool = True,
) -> list[dict]:
    """Train the head until ``config.steps``; write ``last.*`` every ``checkpoint_every_s``,
    ``best.*`` at the lowest held-out loss, and ``history.jsonl``. Encoded scene sets are kept in
    ``latents_dir`` (default ``out_dir``) and reused by any run with the same encoder and scenes.
    Returns the validation history of this call."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    estimator = PoseEstimator(model, bf16=bf16, compile=compile, encoder_batch=64, latent_cache=cache)
    ids, tables = object_tables(estimator, models)
    # Training needs ordinary tensors, not inference-mode ones.
    trainer = HeadTrainer(model, [LatentTable(t.grid, t.latents.clone(), t.neighbours) for t in tables], config)
    best = math.inf
    if resume and has_checkpoint(out_dir, "last"):
        best = float(load_training_state(trainer, out_dir, "last").get("best_val", math.inf))
    digest = encoder_digest(model)
    scene_digest = encoder_digest(model, scene=True)
    sets = {}
    latents_dir = Path(latents_dir or out_dir)
    latents_dir.mkdir(parents=True, exist_ok=True)
    for name, scenes, samples, seed in (("train", train, config.samples_per_target, config.seed + 1),
                                        ("val", val, 1, config.seed + 2)):
        key = latent_set_key(scene_digest, scenes, samples, seed)
        path = latents_dir / f"latents_{name}_{key[:16]}.safetensors"
        sets[name] = LatentSet.load(path, key)
        if sets[name] is None:
            sets[name] = encode_scenes(estimator, scenes, ids, samples, seed, progress=progress)
            sets[name].save(path, key)
    (out_dir / "train_config.json").write_text(json.dumps(asdict(config), indent=2))
    metadata = {"head_train_config": asdict(config), "encoder_digest": digest}
    window: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def train_step() -> dict[str, str] | None:
        nonlocal window
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + trainer.step)
        window = (window + [trainer.train_step(sets["train"], gen)])[-config.log_every:]
        if trainer.step % config.log_every:
            return None
        s = band_summary(torch.cat([w[2] for w in window]), torch.cat([w[0] for w in window]),
                         torch.cat([w[1] for w in window]))
        return {"trans": f"{s['trans_ratio']:.3f}", "rot": f"{s['rot_ratio']:.3f}"}

    return checkpointed_loop(
        trainer, out_dir, config.steps, config.val_every, config.checkpoint_every_s, train_step,
        lambda: trainer.validate(sets["val"]), lambda val: val["trans_ratio"] + val["rot_ratio"],
        lambda val: (f"held-out trans {val['trans_ratio']:.3f} rot {val['rot_ratio']:.3f} "
                     f"(rot at t < 0.1: {val.get('rot_ratio_t0-0.1', float('nan')):.3f})"),
        metadata, best, "train head", progress)


# ------------------------------------------------------------------------------------- command

# HeadTrainConfig fields with a command-line flag of their own.
_CONFIG_FLAGS = ("steps", "batch", "samples_per_target", "lr", "rotation_weight", "time_power", "seed", "val_every",
                 "checkpoint_every_s")


def head_settings(text: str) -> dict:
    """``--new-head`` value: a JSON object of ScoreNetConfig fields."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object of score_net settings, got {text!r}")
    return value


def add_arguments(p) -> None:
    from model.evaluation.run import DEFAULT_CHECKPOINT, add_cache_arguments

    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT,
                   help="model whose encoder is frozen and whose head training starts from")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="BOP dataset root(s) with a train split")
    p.add_argument("--val-data", type=Path, required=True, help="BOP dataset root for the held-out loss")
    p.add_argument("--val-split", default="test")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.* if present")
    p.add_argument("--bf16", action="store_true", help="encode scenes and tables under bf16 autocast")
    p.add_argument("--compile", action="store_true", help="torch.compile the encoder for encoding")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--new-head", type=head_settings, default=None, metavar="JSON",
                   help='start from a fresh head with these score_net settings changed, e.g. \'{"feature_dim": 512}\'')
    p.add_argument("--latents-dir", type=Path, default=None,
                   help="where encoded scene sets are kept and shared between runs (default: OUT)")
    p.add_argument("--corrupt-masks", action="store_true",
                   help="give every target's mask a random segmenter-like error first (model.data.masks)")
    p.add_argument("--clean", action=argparse.BooleanOptionalAction, default=False,
                   help="clean every mask as inference does (model.inference.clean) before encoding")
    add_cache_arguments(p, switch=False)
    for f in _CONFIG_FLAGS:
        default = getattr(HeadTrainConfig, f)
        p.add_argument("--" + f.replace("_", "-"), type=type(default), default=default)


def run(args) -> int:
    from model.evaluation.run import cache_config
    from model.inference.clean import CleanConfig

    from model.training.train_data import BopScenes

    if args.threads:
        torch.set_num_threads(args.threads)
    config = HeadTrainConfig(**{f: getattr(args, f) for f in _CONFIG_FLAGS})
    clean = CleanConfig() if args.clean else None
    source = BopScenes(args.data, "train", corrupt_masks=args.corrupt_masks, clean=clean, seed=config.seed)
    val = BopScenes(args.val_data, args.val_split, corrupt_masks=args.corrupt_masks, clean=clean, seed=config.seed + 1)
    resuming = args.resume and has_checkpoint(args.out, "last")
    model, _ = load_checkpoint(args.out / "last" if resuming else args.checkpoint)
    if args.new_head is not None and not resuming:
        model = with_new_head(model, args.new_head)
    cache = cache_config(args)
    history = fit_head(model, source.scenes, val.scenes, source.objects, config, args.out, resume=args.resume,
                       bf16=args.bf16, compile=args.compile, cache=cache,
                       latents_dir=args.latents_dir)
    final = f"; held-out rot {history[-1]['rot_ratio']:.3f}" if history else ""
    print(f"trained the head to step {config.steps}{final}; checkpoints in {args.out}")
    return 0
