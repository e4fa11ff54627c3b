"""Denoising score-matching training of the score model (paper §Training; docs/design.md#training-the-score-model).

One step: B scenes are encoded once; each gets ``noise_levels`` noisy copies of its ground-truth
pose; the object is partially rendered at every noisy pose (per-sample threshold noise) and
encoded; the head's raw score is regressed onto ``−z``. The translation and rotation parts of the
loss are logged separately and per noise band, since the total hides whether rotation learns.

Optionally (``latent_weight > 0``) the object rendered at the true pose is encoded too, and its
latent is pulled onto the scene latent, relative to the latent's own spread. That is the
property selection by latent relies on, made explicit.
"""
from __future__ import annotations

import json
import math
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from model.network.checkpoint import checkpoint_paths, load_checkpoint, save_checkpoint
from model.network.diffusion import DSMLoss, dsm_loss, perturb, sample_times
from model.network.score_model import ScoreModel, encoders
from model.data.pointcloud import sample_points
from model.inference.render import partial_render, training_threshold
from model.training.train_data import SceneSource, TrainScene

# Noise bands for logging: diffusion time t in [lo, hi).
BANDS: tuple[tuple[float, float], ...] = ((0.0, 0.1), (0.1, 0.4), (0.4, 1.01))


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 10000
    scenes_per_step: int = 8
    noise_levels: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    grad_clip: float = 1.0
    rotation_weight: float = 1.0
    # t = t_min + (t_max − t_min)·u^p, u ~ U(0, 1): p > 1 puts more samples at small noise,
    # where the fine rotation score (and so the accuracy) is learned. p = 1 is the paper.
    time_power: float = 1.0
    latent_weight: float = 0.0
    bf16: bool = False
    compile: bool = False
    seed: int = 0
    checkpoint_every_s: float = 180.0
    val_every: int = 200
    val_batches: int = 8
    log_every: int = 20


def cosine_lr(step: int, lr: float, warmup_steps: int, steps: int) -> float:
    """Linear warm-up to ``lr`` over ``warmup_steps``, then a cosine decay to 0 at ``steps``."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    progress = (step - warmup_steps) / max(1, steps - warmup_steps)
    return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


@dataclass
class Batch:
    """Network-frame tensors for B scenes."""

    scenes: torch.Tensor  # (B, N, 3), centred
    R: torch.Tensor  # (B, 3, 3) ground truth
    t: torch.Tensor  # (B, 3)
    camera: torch.Tensor  # (B, 3), camera centre in each centred frame
    obj_ids: list[int]


def make_batch(scenes: list[TrainScene], n_points: int, unit_m: float, rng: np.random.Generator) -> Batch:
    clouds, cams, Rs, ts = [], [], [], []
    for s in scenes:
        pts = sample_points(s.points, n_points, rng) / unit_m
        centroid = pts.mean(0)
        clouds.append(pts - centroid)
        cams.append(-centroid)
        Rs.append(s.R)
        ts.append(s.t / unit_m - centroid)
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return Batch(f32(clouds), f32(Rs), f32(ts), f32(cams), [s.obj_id for s in scenes])


@dataclass
class StepOutput:
    loss: torch.Tensor
    dsm: DSMLoss
    latent: torch.Tensor | None
    time: torch.Tensor  # (B·n,)
    sq: torch.Tensor  # (B·n, 6) squared residuals
    z2: torch.Tensor  # (B·n, 6) zero-prediction residuals


class Trainer:
    def __init__(self, model: ScoreModel, objects: dict[int, tuple[np.ndarray, np.ndarray]], config: TrainConfig,
                 device: str = "cpu"):
        """``objects``: obj_id -> (points (M, 3) m, normals (M, 3)) object clouds."""
        self.model = model.to(device)
        self.config = config
        self.device = torch.device(device)
        unit = model.config.cloud.unit_m
        self.objects = {
            k: (torch.as_tensor(p, dtype=torch.float32, device=device) / unit,
                torch.as_tensor(n, dtype=torch.float32, device=device))
            for k, (p, n) in objects.items()
        }
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.step = 0
        self.encode, self.encode_scene = encoders(model, config.compile)

    def lr_at(self, step: int) -> float:
        return cosine_lr(step, self.config.lr, self.config.warmup_steps, self.config.steps)

    def render(self, batch: Batch, rep: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
               threshold: torch.Tensor, gen: torch.Generator | None) -> torch.Tensor:
        """Partial renders of each sample's object at ``(R, t)``. ``-> (len(rep), N, 3)``."""
        cloud = self.model.config.cloud
        out = []
        for i, b in enumerate(rep.tolist()):
            pts, nrm = self.objects[batch.obj_ids[b]]
            keys = torch.rand(1, len(pts), generator=gen).to(self.device) if gen is not None else None
            out.append(partial_render(pts, nrm, R[i:i + 1], t[i:i + 1], cloud.points,
                                      camera=batch.camera[b:b + 1], threshold=threshold[i:i + 1], keys=keys))
        return torch.cat(out)

    def forward(self, batch: Batch, gen: torch.Generator) -> StepOutput:
        c, cfg = self.config, self.model.config
        B, n = len(batch.obj_ids), c.noise_levels
        dev = self.device
        rep = torch.arange(B).repeat_interleave(n)
        time_ = sample_times(B * n, cfg.diffusion, gen, power=c.time_power).to(dev)
        R_noisy, t_noisy, z = perturb(batch.R[rep].to(dev), batch.t[rep].to(dev), time_, cfg.diffusion, gen)
        z = z.to(dev)
        threshold = training_threshold(B * n, cfg.cloud.render_noise_std, cfg.cloud.render_noise_clip, gen)
        renders = self.render(batch, rep, R_noisy, t_noisy, threshold, gen)
        autocast = torch.autocast(dev.type, dtype=torch.bfloat16) if c.bf16 else nullcontext()
        with autocast:
            z_s = self.encode_scene(batch.scenes.to(dev))
            z_o = self.encode(renders)
            f = self.model.raw_score(z_s[rep.to(dev)], z_o, R_noisy, t_noisy, time_).float()
            latent = None
            if c.latent_weight > 0:
                gt_renders = self.render(batch, torch.arange(B), batch.R.to(dev), batch.t.to(dev),
                                         torch.zeros(B), gen)
                z_gt = self.encode(gt_renders).float()
                latent = latent_consistency(z_s.float(), z_gt).mean()
        dsm = dsm_loss(f, z, c.rotation_weight)
        loss = dsm.total + (c.latent_weight * latent if latent is not None else 0.0)
        return StepOutput(loss, dsm, latent, time_.detach(), ((f + z) ** 2).detach(), (z ** 2).detach())

    def train_step(self, batch: Batch, gen: torch.Generator) -> StepOutput:
        self.model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(self.step)
        out = self.forward(batch, gen)
        self.optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        average_gradients(self.model)
        if self.config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.step += 1
        return out

    @torch.no_grad()
    def validate(self, batches: list[Batch], seed: int = 12345) -> dict[str, float]:
        """Held-out losses per part and band, and their ratio to predicting zero (1.0 = nothing
        learned). The same noise draws every time, so values compare across steps."""
        self.model.eval()
        gen = torch.Generator().manual_seed(seed)
        outs = [self.forward(b, gen) for b in batches]
        return band_summary(torch.cat([o.time for o in outs]), torch.cat([o.sq for o in outs]),
                            torch.cat([o.z2 for o in outs]))


def latent_consistency(z_s: torch.Tensor, z_gt: torch.Tensor) -> torch.Tensor:
    """The squared distance from each scene latent to the object latent at its true pose, over
    that latent's own spread about its mean vector, so the term is scale-free: 0 when they agree.
    ``(B, D, 3), (B, D, 3) -> (B,)``."""
    spread = (z_gt - z_gt.mean(1, keepdim=True)).pow(2).sum((1, 2)).clamp_min(1e-6)
    return (z_s - z_gt).pow(2).sum((1, 2)) / spread


def band_summary(time_: torch.Tensor, sq: torch.Tensor, z2: torch.Tensor) -> dict[str, float]:
    """Per-dimension translation and rotation losses, overall and per band, with ratios to zero."""
    out: dict[str, float] = {}
    for name, sl in (("trans", slice(0, 3)), ("rot", slice(3, 6))):
        out[name] = float(sq[:, sl].mean())
        out[f"{name}_ratio"] = float(sq[:, sl].mean() / z2[:, sl].mean())
        for lo, hi in BANDS:
            m = (time_ >= lo) & (time_ < hi)
            if m.any():
                out[f"{name}_ratio_t{lo:g}-{min(hi, 1):g}"] = float(sq[m][:, sl].mean() / z2[m][:, sl].mean())
    return out


# ------------------------------------------------------------------------------------- checkpoints


def save_training_state(trainer: Trainer, out_dir: Path, name: str, metadata: dict) -> None:
    """Model checkpoint ``name.{safetensors,json}`` plus ``name.optim.safetensors`` (AdamW state)."""
    save_checkpoint(trainer.model, out_dir / name, {**metadata, "step": trainer.step})
    state = trainer.optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, s in state["state"].items():
        for key, value in s.items():
            if torch.is_tensor(value) and value.dim() > 0:
                tensors[f"{idx}.{key}"] = value.contiguous()
            else:
                scalars[f"{idx}.{key}"] = float(value)
    save_file(tensors, str(out_dir / f"{name}.optim.safetensors"),
              metadata={"scalars": json.dumps(scalars), "param_groups": json.dumps(state["param_groups"])})


def load_training_state(trainer: Trainer, out_dir: Path, name: str) -> dict:
    """Restore model weights, optimizer state and step from a checkpoint written above."""
    from safetensors import safe_open

    model, meta = load_checkpoint(out_dir / name)
    trainer.model.load_state_dict(model.state_dict())
    path = out_dir / f"{name}.optim.safetensors"
    tensors = load_file(str(path))
    with safe_open(str(path), "pt") as f:
        header = f.metadata()
    scalars = json.loads(header["scalars"])
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        idx, name_ = key.split(".", 1)
        state.setdefault(int(idx), {})[name_] = value
    for key, value in scalars.items():
        idx, name_ = key.split(".", 1)
        state.setdefault(int(idx), {})[name_] = torch.tensor(value)
    trainer.optimizer.load_state_dict({"state": state, "param_groups": json.loads(header["param_groups"])})
    trainer.step = int(meta["step"])
    return meta


def has_checkpoint(out_dir: Path, name: str) -> bool:
    weights, meta = checkpoint_paths(out_dir / name)
    return weights.is_file() and meta.is_file() and (out_dir / f"{name}.optim.safetensors").is_file()


# ------------------------------------------------------------------------------------- loop


def checkpointed_loop(
    trainer, out_dir: Path, steps: int, val_every: int, checkpoint_every_s: float,
    train_step: Callable[[], dict[str, str] | None], validate: Callable[[], dict[str, float]],
    val_loss: Callable[[dict[str, float]], float], describe: Callable[[dict[str, float]], str],
    metadata: dict, best: float, desc: str, progress: bool,
) -> list[dict]:
    """The loop of the stages that train one part of a model with the rest frozen (the head,
    the scene encoder), on one process. ``trainer`` has ``model``, ``optimizer``, ``step`` and
    ``lr_at``; ``train_step()`` takes one optimizer step and returns the progress bar's postfix,
    or None to leave it. A fresh run validates the starting model first (step 0); then every
    ``val_every`` steps and at the end, ``validate()`` appends to ``history.jsonl`` and writes
    ``best.*`` at the lowest ``val_loss``; ``last.*`` is written every ``checkpoint_every_s`` and
    at the end. ``metadata`` (kept in both) gains ``val`` and ``best_val``, ``best`` being the
    lowest loss so far (``inf`` for a fresh run). Returns this call's validation records."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=trainer.step, desc=desc, unit="step")
    start, last_save = time.time(), time.time()
    history: list[dict] = []

    def run_validation() -> None:
        nonlocal best
        val = validate()
        step = trainer.step
        record = {"step": step, "elapsed_s": round(time.time() - start, 1), "lr": trainer.lr_at(step), **val}
        history.append(record)
        with open(out_dir / "history.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")
        metadata["val"] = val
        if step > 0 and val_loss(val) < best:
            best = val_loss(val)
            metadata["best_val"] = best
            save_training_state(trainer, out_dir, "best", metadata)
        if bar is not None:
            bar.write(f"step {step}: {describe(val)}")

    if trainer.step == 0:
        run_validation()
    while trainer.step < steps:
        postfix = train_step()
        if bar is not None:
            bar.update(1)
            if postfix:
                bar.set_postfix(postfix)
        if trainer.step % val_every == 0 or trainer.step == steps:
            run_validation()
        if time.time() - last_save > checkpoint_every_s or trainer.step == steps:
            metadata["best_val"] = best
            save_training_state(trainer, out_dir, "last", metadata)
            last_save = time.time()
    if bar is not None:
        bar.close()
    return history


@dataclass
class TrainReport:
    steps: int
    seconds: float
    history: list[dict] = field(default_factory=list)


def fit(
    model: ScoreModel,
    source: SceneSource,
    config: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    device: str = "cpu",
    progress: bool = True,
    val_source: SceneSource | None = None,
) -> TrainReport:
    """Train until ``config.steps``; checkpoint every ``checkpoint_every_s`` seconds and at the end.

    Writes ``last.*`` (resumable) and ``best.*`` (lowest held-out loss) in ``out_dir``, and one
    JSON line per validation to ``history.jsonl``.
    """
    from model.data.objects import object_cloud

    rank, _ = init_distributed(device)
    lead = rank == 0  # only the first rank logs, validates and writes
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    cloud = model.config.cloud
    objects = {k: object_cloud(o, cloud.object_points) for k, o in source.objects.items()}
    trainer = Trainer(model, objects, config, device)
    best = math.inf
    if resume and has_checkpoint(out_dir, "last"):
        meta = load_training_state(trainer, out_dir, "last")
        best = float(meta.get("best_val", math.inf))
    broadcast_parameters(trainer.model)
    # A step's randomness depends on the seed and the step index only, so a resumed run
    # continues the same stream.
    val_rng = np.random.default_rng(config.seed + 1_000_003)
    val_src = val_source or source
    val_batches = [
        make_batch([val_src.sample(val_rng) for _ in range(config.scenes_per_step)], cloud.points, cloud.unit_m, val_rng)
        for _ in range(config.val_batches)
    ]
    if lead:
        (out_dir / "train_config.json").write_text(json.dumps(asdict(config), indent=2))
    bar = None
    if progress and lead:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, initial=trainer.step, desc="train", unit="step")
    start = time.time()
    last_save = time.time()
    window: list[StepOutput] = []
    history: list[dict] = []
    metadata = {"train_config": asdict(config)}
    while trainer.step < config.steps:
        rng = np.random.default_rng([config.seed, rank, trainer.step])
        gen = torch.Generator().manual_seed((config.seed * 1_000_003 + trainer.step) * 64 + rank)
        batch = make_batch([source.sample(rng) for _ in range(config.scenes_per_step)], cloud.points, cloud.unit_m, rng)
        out = trainer.train_step(batch, gen)
        window.append(out)
        window = window[-config.log_every:]
        if bar is not None:
            bar.update(1)
            if trainer.step % config.log_every == 0 or trainer.step == config.steps:
                s = band_summary(torch.cat([o.time for o in window]), torch.cat([o.sq for o in window]),
                                 torch.cat([o.z2 for o in window]))
                post = {"loss": f"{float(torch.stack([o.loss.detach() for o in window]).mean()):.3f}",
                        "trans": f"{s['trans_ratio']:.3f}", "rot": f"{s['rot_ratio']:.3f}"}
                if out.latent is not None:
                    post["lat"] = f"{float(torch.stack([o.latent.detach() for o in window]).mean()):.3f}"
                bar.set_postfix(post)
        if not lead:
            continue
        if trainer.step % config.val_every == 0 or trainer.step == config.steps:
            val = trainer.validate(val_batches)
            record = {"step": trainer.step, "elapsed_s": round(time.time() - start, 1), "lr": trainer.lr_at(trainer.step), **val}
            history.append(record)
            with open(out_dir / "history.jsonl", "a") as fh:
                fh.write(json.dumps(record) + "\n")
            metadata["val"] = val
            score = val["trans_ratio"] + val["rot_ratio"]
            if score < best:
                best = score
                metadata["best_val"] = best
                save_training_state(trainer, out_dir, "best", metadata)
            if bar is not None:
                bar.write(f"step {trainer.step}: held-out trans {val['trans_ratio']:.3f} rot {val['rot_ratio']:.3f} (× zero)")
        if time.time() - last_save > config.checkpoint_every_s or trainer.step == config.steps:
            metadata["best_val"] = best
            save_training_state(trainer, out_dir, "last", metadata)
            last_save = time.time()
    if bar is not None:
        bar.close()
    return TrainReport(trainer.step, time.time() - start, history)


# ------------------------------------------------------------------------------------- data parallel


def init_distributed(device: str) -> tuple[int, int]:
    """Join the process group when launched by torchrun (gloo on CPU, nccl on CUDA).
    Returns ``(rank, world_size)``; ``(0, 1)`` when not distributed."""
    import os

    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank(), world


def broadcast_parameters(model: torch.nn.Module) -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        for tensor in list(model.parameters()) + list(model.buffers()):
            dist.broadcast(tensor.data, src=0)


def average_gradients(model: torch.nn.Module) -> None:
    """All-reduce the gradients so every rank takes the same optimizer step (data parallelism:
    each rank draws its own scenes, the step uses them all)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return
    world = dist.get_world_size()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


# ------------------------------------------------------------------------------------- command


def add_arguments(p) -> None:
    p.add_argument("--config", default="cpu", help="model config: paper, cpu, tiny or a JSON file")
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="BOP dataset root(s) (models/ and the train split)")
    p.add_argument("--split", default="train")
    p.add_argument("--online", action="store_true",
                   help="render fresh scenes of DATA/models on the fly instead of reading the split")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.* if present")
    p.add_argument("--steps", type=int, default=TrainConfig.steps)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (fast on AMX CPUs and GPUs)")
    p.add_argument("--compile", action="store_true", help="torch.compile the encoder")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    for f in ("scenes_per_step", "noise_levels", "lr", "rotation_weight", "latent_weight", "time_power",
              "seed", "val_every", "checkpoint_every_s"):
        default = getattr(TrainConfig, f)
        p.add_argument("--" + f.replace("_", "-"), type=type(default), default=default)


def run(args) -> int:
    from model.network.config import load_config
    from model.training.train_data import BopScenes, OnlineScenes

    if args.threads:
        torch.set_num_threads(args.threads)
    config = TrainConfig(
        steps=args.steps, scenes_per_step=args.scenes_per_step, noise_levels=args.noise_levels, lr=args.lr,
        rotation_weight=args.rotation_weight, latent_weight=args.latent_weight, time_power=args.time_power,
        bf16=args.bf16, compile=args.compile, seed=args.seed, val_every=args.val_every,
        checkpoint_every_s=args.checkpoint_every_s,
    )
    if args.online:
        from model.data.objects import load_models

        source = OnlineScenes(load_models(args.data[0] / "models"))
    else:
        source = BopScenes(args.data, args.split)
    if args.resume and has_checkpoint(args.out, "last"):
        model, _ = load_checkpoint(args.out / "last")
    else:
        model = ScoreModel(load_config(args.config))
    report = fit(model, source, config, args.out, resume=args.resume, device=args.device)
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()  # a live process group at exit aborts the process
    print(f"trained to step {report.steps} in {report.seconds:.0f} s; checkpoints in {args.out}")
    return 0
