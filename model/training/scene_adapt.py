"""The scene-encoder stage: a scene encoder of the model's own, adapted to sensors and segmenters' masks.

The encoder of stages 1-2 learnt from one renderer's clouds with one noise model, and since then
it has been frozen: the latent tables are its encodings of clean renders of each object. A scene
cloud from another sensor (time of flight, an Xtion), or cut and grown by a segmenter's mask,
lands farther from the table latent at its own true pose than the renders it learnt from did
(a mean normalised distance of 0.43 on the held-out sensor and backdrop against 0.21 on the
project's own test split; docs/training.md, "A scene encoder adapted to sensors and masks"), and
the head, which compares the two, errs by as much.

This stage copies the encoder into ``ScoreModel.scene_encoder`` and trains that copy alone, on
randomised renders with corrupted and cleaned masks, towards

- the DSM loss through the frozen head, with object latents from the frozen tables (what
  inference feeds the head), and
- ``latent_weight`` × the distance from each scene latent to the table latent at its true pose,
  normalised by that latent's spread (the latent-consistency term of stage 2,
  docs/design.md#training-the-score-model).

The object encoder, the head and so every shipped table stay as they were
(:func:`~model.inference.latent_cache.encoder_digest` reads the object encoder only), and the scene cloud is
drawn afresh from its target's points at every step. A step encodes ``scenes`` clouds forward and
backward: about 1.5 s for 24 clouds of 512 points on 2 CPU cores (docs/training.md).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from model.network.checkpoint import load_checkpoint
from model.network.diffusion import dsm_loss, perturb, sample_times
from model.inference.estimator import PoseEstimator
from model.training.head_train import object_tables
from model.inference.latent_cache import LatentCacheConfig, LatentTable, encoder_digest, posed_latents
from model.network.score_model import ScoreModel
from model.training.train import (band_summary, checkpointed_loop, cosine_lr, has_checkpoint, latent_consistency,
                    load_training_state, make_batch)
from model.training.train_data import TrainScene


@dataclass(frozen=True)
class SceneAdaptConfig:
    """``scenes`` scene clouds per step, each paired with ``poses_per_scene`` noisy poses."""

    steps: int = 1500
    scenes: int = 24
    poses_per_scene: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_steps: int = 50
    grad_clip: float = 1.0
    latent_weight: float = 1.0
    rotation_weight: float = 2.0
    time_power: float = 2.0
    seed: int = 0
    checkpoint_every_s: float = 180.0
    val_every: int = 250
    log_every: int = 50

    def __post_init__(self):
        if self.scenes < 1 or self.poses_per_scene < 1:
            raise ValueError(f"scene adaptation needs scenes and poses_per_scene ≥ 1, got {self.scenes}, "
                             f"{self.poses_per_scene}")
        if self.latent_weight < 0:
            raise ValueError(f"scene adaptation latent_weight must be ≥ 0, got {self.latent_weight}")


def with_scene_encoder(model: ScoreModel) -> ScoreModel:
    """``model`` with a scene encoder copied from its encoder, so that it estimates exactly as
    ``model`` does until the copy is trained; ``model`` itself where it has one already."""
    if model.scene_encoder is not None:
        return model
    new = ScoreModel(dataclasses.replace(model.config, scene_encoder=True))
    state = model.state_dict()
    state.update({f"scene_encoder.{k}": v for k, v in model.encoder.state_dict().items()})
    new.load_state_dict(state, strict=True)
    return new


def graft_scene_encoder(target: ScoreModel, source: ScoreModel) -> ScoreModel:
    """``target`` with ``source``'s scene encoder: a head fitted to other objects (``fit``) on the
    same object encoder takes the adapted scene side as it is, since the scene encoder was trained
    towards that encoder's latents. Raises ValueError where the object encoders differ."""
    if source.scene_encoder is None:
        raise ValueError("graft: the source model has no scene encoder")
    if encoder_digest(source) != encoder_digest(target):
        raise ValueError("graft: the two models have different object encoders, so the scene encoder was "
                         "adapted to other latents")
    model = with_scene_encoder(target)
    model.scene_encoder.load_state_dict(source.scene_encoder.state_dict())
    return model


@dataclass
class AdaptLosses:
    """One batch: ``sq, z2 (B·n, 6)`` squared residuals and those of predicting zero, ``time (B·n,)``,
    ``latent (B,)`` the normalised distance to the table latent at the true pose."""

    total: torch.Tensor
    sq: torch.Tensor
    z2: torch.Tensor
    time: torch.Tensor
    latent: torch.Tensor


class SceneAdapter:
    """Optimizer steps of ``model.scene_encoder`` alone; ``tables[i]`` belongs to object ``obj_ids[i]``.
    Has the ``model``, ``optimizer`` and ``step`` that the checkpoint writers use."""

    def __init__(self, model: ScoreModel, tables: list[LatentTable], obj_ids: list[int], config: SceneAdaptConfig):
        if model.scene_encoder is None:
            raise ValueError("scene adaptation: the model has no scene encoder (see with_scene_encoder)")
        self.model, self.tables, self.config = model, tables, config
        self.index = {k: i for i, k in enumerate(obj_ids)}
        model.requires_grad_(False)
        model.scene_encoder.requires_grad_(True)
        self.optimizer = torch.optim.AdamW(model.scene_encoder.parameters(), lr=config.lr,
                                           weight_decay=config.weight_decay)
        self.step = 0

    def lr_at(self, step: int) -> float:
        return cosine_lr(step, self.config.lr, self.config.warmup_steps, self.config.steps)

    def losses(self, scenes: list[TrainScene], rng: np.random.Generator, gen: torch.Generator) -> AdaptLosses:
        cfg, c = self.model.config, self.config
        # posed_latents takes runs of one object each: sort the scenes by object.
        scenes = sorted(scenes, key=lambda s: self.index[s.obj_id])
        batch = make_batch(scenes, cfg.cloud.points, cfg.cloud.unit_m, rng)
        counts = np.bincount([self.index[s.obj_id] for s in scenes], minlength=len(self.tables))
        tables = [tab for tab, n in zip(self.tables, counts) if n]
        runs = [int(n) for n in counts if n]
        z_s = self.model.encode_scene(batch.scenes)
        z_gt = posed_latents(tables, batch.R, batch.t, batch.camera, runs)
        latent = latent_consistency(z_s, z_gt)
        n = c.poses_per_scene
        rep = torch.arange(len(scenes)).repeat_interleave(n)
        time_ = sample_times(len(rep), cfg.diffusion, gen, power=c.time_power)
        R, t, z = perturb(batch.R[rep], batch.t[rep], time_, cfg.diffusion, gen)
        z_o = posed_latents(tables, R, t, batch.camera[rep], [k * n for k in runs])
        f = self.model.raw_score(z_s[rep], z_o, R, t, time_)
        total = dsm_loss(f, z, c.rotation_weight).total + c.latent_weight * latent.mean()
        return AdaptLosses(total, ((f + z) ** 2).detach(), (z ** 2).detach(), time_, latent.detach())

    def train_step(self, scenes: list[TrainScene], rng: np.random.Generator, gen: torch.Generator) -> AdaptLosses:
        """One optimizer step on ``config.scenes`` scenes drawn from ``scenes``."""
        self.model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(self.step)
        rows = rng.choice(len(scenes), min(self.config.scenes, len(scenes)), replace=False)
        out = self.losses([scenes[i] for i in rows], rng, gen)
        self.optimizer.zero_grad(set_to_none=True)
        out.total.backward()
        if self.config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.scene_encoder.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.step += 1
        return out

    @torch.no_grad()
    def validate(self, scenes: list[TrainScene], seed: int = 12345) -> dict[str, float]:
        """Loss ratios per part and band (1.0 = predicting zero) and the mean latent distance, on
        the same clouds and noisy poses every time."""
        self.model.eval()
        rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
        parts = [self.losses(scenes[i:i + 64], rng, gen) for i in range(0, len(scenes), 64)]
        out = band_summary(torch.cat([p.time for p in parts]), torch.cat([p.sq for p in parts]),
                           torch.cat([p.z2 for p in parts]))
        out["latent"] = float(torch.cat([p.latent for p in parts]).mean())
        return out


def adapt_scene_encoder(
    model: ScoreModel, train: list[TrainScene], val: list[TrainScene], models: dict, config: SceneAdaptConfig,
    out_dir: str | Path, resume: bool = False, cache: LatentCacheConfig = LatentCacheConfig(),
    progress: bool = True, started_from: dict | None = None,
) -> list[dict]:
    """Train ``model``'s scene encoder (copied from its encoder first where it has none) until
    ``config.steps``; write ``last.*`` every ``checkpoint_every_s``, ``best.*`` at the lowest
    validation loss (DSM ratios plus the weighted latent distance), and ``history.jsonl``.
    ``started_from``: kept in the checkpoints' metadata (the starting model's path and metadata,
    so the head's own training record stays with it). Returns the validation history of this call."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    model = with_scene_encoder(model)
    ids, tables = object_tables(PoseEstimator(model, encoder_batch=64, latent_cache=cache), models)
    # Training needs ordinary tensors, not inference-mode ones.
    tables = [LatentTable(t.grid, t.latents.clone(), t.neighbours) for t in tables]
    trainer = SceneAdapter(model, tables, ids, config)
    best = math.inf
    if resume and has_checkpoint(out_dir, "last"):
        best = float(load_training_state(trainer, out_dir, "last").get("best_val", math.inf))
    (out_dir / "adapt_config.json").write_text(json.dumps(asdict(config), indent=2))
    metadata = {"scene_adapt_config": asdict(config), "encoder_digest": encoder_digest(model),
                "started_from": started_from or {}}
    rng = np.random.default_rng(config.seed + trainer.step)

    def train_step() -> dict[str, str] | None:
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + trainer.step)
        out = trainer.train_step(train, rng, gen)
        if trainer.step % config.log_every:
            return None
        return {"loss": f"{float(out.total):.3f}", "latent": f"{float(out.latent.mean()):.3f}"}

    return checkpointed_loop(
        trainer, out_dir, config.steps, config.val_every, config.checkpoint_every_s, train_step,
        lambda: trainer.validate(val),
        lambda val_: val_["trans_ratio"] + val_["rot_ratio"] + config.latent_weight * val_["latent"],
        lambda val_: (f"validation trans {val_['trans_ratio']:.3f} rot {val_['rot_ratio']:.3f} "
                      f"latent {val_['latent']:.3f}"),
        metadata, best, "adapt scene encoder", progress)


# ------------------------------------------------------------------------------------- command

# SceneAdaptConfig fields with a command-line flag of their own.
_CONFIG_FLAGS = ("steps", "scenes", "poses_per_scene", "lr", "latent_weight", "seed", "val_every", "checkpoint_every_s")


def add_arguments(p) -> None:
    from model.evaluation.run import DEFAULT_CHECKPOINT, add_cache_arguments

    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT,
                   help="model whose encoder the scene encoder starts from (its head and tables stay)")
    p.add_argument("--data", type=Path, nargs="+",
                   help="BOP dataset root(s) with a train split, e.g. make-dataset --randomize renders")
    p.add_argument("--val-data", type=Path, help="BOP dataset root for the validation loss")
    p.add_argument("--graft-from", type=Path, default=None, metavar="CHECKPOINT",
                   help="train nothing: write OUT/model, the --checkpoint model with this adapted model's scene "
                        "encoder (the two must share their object encoder)")
    p.add_argument("--val-split", default="test")
    p.add_argument("--mask-draws", type=int, default=2,
                   help="corrupted masks drawn per training target (each a segmenter-like error, then cleaned)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.* if present")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    add_cache_arguments(p, switch=False)
    for f in _CONFIG_FLAGS:
        default = getattr(SceneAdaptConfig, f)
        p.add_argument("--" + f.replace("_", "-"), type=type(default), default=default)


def run(args) -> int:
    from model.inference.clean import CleanConfig

    from model.evaluation.run import cache_config
    from model.inference.latent_cache import with_shipped_tables
    from model.training.train_data import BopScenes

    if args.graft_from is not None:
        from model.network.checkpoint import save_checkpoint

        target, metadata = load_checkpoint(args.checkpoint)
        try:
            model = graft_scene_encoder(target, load_checkpoint(args.graft_from)[0])
        except ValueError as e:
            raise SystemExit(f"adapt-encoder --graft-from: {e}") from None
        save_checkpoint(model, args.out / "model", {**metadata, "scene_encoder_from": str(args.graft_from)})
        print(f"wrote {args.out / 'model'}: {args.checkpoint} with the scene encoder of {args.graft_from}")
        return 0
    if not args.data or args.val_data is None:
        raise SystemExit("adapt-encoder: --data and --val-data are needed to train (or --graft-from)")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.mask_draws < 1:
        raise SystemExit(f"adapt-encoder: --mask-draws must be ≥ 1, got {args.mask_draws}")
    config = SceneAdaptConfig(**{f: getattr(args, f) for f in _CONFIG_FLAGS})
    # The masks are corrupted and cleaned as a segmenter's are at inference (model.data.masks, .clean).
    train = BopScenes(list(args.data) * args.mask_draws, "train", corrupt_masks=True, clean=CleanConfig(),
                      seed=config.seed)
    val = BopScenes(args.val_data, args.val_split, corrupt_masks=True, clean=CleanConfig(), seed=config.seed + 1)
    model, start_metadata = load_checkpoint(args.checkpoint)
    if args.resume and has_checkpoint(args.out, "last"):
        model, _ = load_checkpoint(args.out / "last")
    cache = with_shipped_tables(cache_config(args), args.checkpoint)
    started_from = {"checkpoint": str(args.checkpoint), "metadata": start_metadata}
    history = adapt_scene_encoder(model, train.scenes, val.scenes, train.objects, config, args.out,
                                  resume=args.resume, cache=cache, started_from=started_from)
    final = (f"; validation trans {history[-1]['trans_ratio']:.3f} rot {history[-1]['rot_ratio']:.3f} "
             f"latent {history[-1]['latent']:.3f}") if history else ""
    print(f"adapted the scene encoder to step {config.steps}{final}; checkpoints in {args.out}")
    return 0
