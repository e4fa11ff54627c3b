"""``particlepose fit``: a BOP models folder in, a servable model bundle out.

Stages, each resumable (``--resume`` skips what is done and continues training from its last
checkpoint):

1. ``check``: the models folder is usable (models_info.json, mm units, non-empty meshes, unique ids).
2. ``render``: randomised synthetic data of the objects (``make-dataset --randomize``): a training
   split, a validation split (for the held-out loss), a test split from the same generator and a
   held-out split whose sensor (time of flight) and backdrop (bin) training never sees.
3. ``train``: the score head on the frozen encoder of the starting bundle (``--from``), on
   segmenter-like corrupted and then cleaned masks, with checkpoints every few minutes.
4. ``tables``: the fp32 latent tables of the bundle's objects, shipped in the bundle.
5. ``evaluate``: the test and held-out splits, and every ``--val-data``.
6. ``bundle``: ``bundle.json``, ``report.md`` and the recall curves.

The bundle serves the objects it was fitted on, or, with ``--bundle-objects``, another set: a
generalist is fitted on many training shapes and ships with objects it never saw. Its synthetic
test splits (of the training shapes) are then neither rendered nor evaluated.

The budget (``--hours``) sets the images per object and the training steps; either can be set.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MM = 1000.0
# Rates on 2 CPU cores, from the ycbv fit (docs/training.md, "`ycbv`: the 21 YCB-Video objects"):
# about 0.5 s to render a randomised image, about 5 head steps of 1,024 poses per second on one
# thread; a GPU takes the head about 10× faster.
RENDER_S_PER_IMAGE = 0.5
HEAD_STEPS_PER_S = {"cpu": 5.0, "cuda": 50.0}
# The same fit's tables took 38 s an object and its evaluation 0.95 s a target; the encode of the
# training clouds about 0.05 s each. A GPU is taken as 10× faster for each.
TABLE_S_PER_OBJECT = 38.0
EVAL_S_PER_TARGET = 0.95
TARGETS_PER_IMAGE = 3.1
PARALLEL_RENDER_IMAGES = 100
# The rule the bundle is served with, model.inference.pipeline's default preset's, which the report leads
# with. A literal because fit imports torch only inside its stages; a test holds the two equal.
SERVED_RULE = "joint"
ENCODE_S_PER_CLOUD = 0.05
# Fractions of the budget: rendering, training; the rest is encoding, tables and evaluation.
RENDER_SHARE, TRAIN_SHARE = 0.5, 0.3
SPLITS = {  # name: (split, seed offset, images per object or None for the budget's, extra make-dataset flags)
    "train": ("train", 1, None, []),
    "val": ("test", 2, 6, []),
    "heldout": ("test", 3, 8, ["--sensors", "tof", "--backdrops", "bin"]),
    "test": ("test", 4, 6, []),
}


class FitError(ValueError):
    """Input ``fit`` cannot use, naming the file and the fix."""


@dataclass(frozen=True)
class Plan:
    images_per_object: int
    steps: int


def stage_seconds(schedule: Plan, objects: int, device: str, mask_draws: int = 2,
                  served: int | None = None) -> dict[str, float]:
    """What each stage should take, from the rates measured above: ``name -> seconds``. ``served``:
    the bundle's objects when they are not the ``objects`` trained on (their tables only)."""
    kind = "cuda" if device.startswith("cuda") else "cpu"
    speed = 10.0 if kind == "cuda" else 1.0
    eval_images = sum(max(2, min(n, schedule.images_per_object // 10)) for _, _, n, _ in SPLITS.values() if n) * objects
    train_clouds = schedule.images_per_object * objects * TARGETS_PER_IMAGE * mask_draws
    return {
        "render": RENDER_S_PER_IMAGE * (schedule.images_per_object * objects + eval_images),
        "train": schedule.steps / HEAD_STEPS_PER_S[kind] + ENCODE_S_PER_CLOUD * train_clouds / speed,
        "tables": TABLE_S_PER_OBJECT * (objects if served is None else served) / speed,
        "evaluate": EVAL_S_PER_TARGET * TARGETS_PER_IMAGE * eval_images * 2 / 3 / speed,  # test and held-out
    }


class Progress:
    """The whole fit's stage count and ETA: the estimates of the stages still to run, scaled by how
    the finished ones compared with theirs on this machine."""

    def __init__(self, estimates: dict[str, float]):
        self.estimates = estimates
        self.spent: dict[str, float] = {}

    def begin(self, name: str) -> str:
        done = [n for n in self.estimates if n in self.spent]
        pace = sum(self.spent[n] for n in done) / sum(self.estimates[n] for n in done) if done else 1.0
        left = pace * sum(v for n, v in self.estimates.items() if n not in self.spent)
        stage = list(self.estimates).index(name) + 1 if name in self.estimates else len(self.estimates)
        eta = time.strftime("%H:%M", time.localtime(time.time() + left))
        return (f"stage {stage}/{len(self.estimates)} {name}: about {_minutes(pace * self.estimates.get(name, 0.0))}; "
                f"the fit ends in about {_minutes(left)} (ETA {eta})")

    def end(self, name: str, seconds: float) -> None:
        self.spent[name] = seconds


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def plan(hours: float, objects: int, device: str, images_per_object: int | None = None,
         steps: int | None = None) -> Plan:
    """Images per object and head steps for a budget of ``hours`` on ``device``."""
    budget_s = hours * 3600.0
    images = images_per_object or int(np.clip(RENDER_SHARE * budget_s / (RENDER_S_PER_IMAGE * objects), 10, 400))
    rate = HEAD_STEPS_PER_S["cuda" if device.startswith("cuda") else "cpu"]
    return Plan(images, steps or int(np.clip(TRAIN_SHARE * budget_s * rate, 200, 200_000)))


# ------------------------------------------------------------------------------------- check


def check_objects(folder: Path, write_info: bool = False) -> list[str]:
    """Refuse a models folder that cannot be fitted; return warnings for what merely looks odd.

    ``write_info`` writes a missing models_info.json from the meshes (diameter and box, no symmetry)."""
    import trimesh

    from model.data.objects import MODELS_INFO, mesh_info

    folder = Path(folder)
    if not folder.is_dir():
        raise FitError(f"--objects {folder}: not a folder (expected a BOP models folder)")
    info_path = folder / MODELS_INFO
    meshes = sorted(folder.glob("obj_*.ply"))
    if not info_path.is_file():
        if not write_info:
            raise FitError(f"{info_path}: missing; write one with `particlepose fit --write-models-info ...` "
                           f"(diameter and box from the meshes, no symmetries) or with bop_toolkit")
        info = {}
        for mesh in meshes:
            vertices = np.asarray(trimesh.load(mesh, file_type="ply", process=False, force="mesh").vertices)
            info[str(int(mesh.stem.split("_")[1]))] = mesh_info(vertices)
        info_path.write_text(json.dumps(info, indent=1))
    pairs = json.loads(info_path.read_text(), object_pairs_hook=lambda kv: kv)
    ids = [int(k) for k, _ in pairs]
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise FitError(f"{info_path}: object id(s) {repeated} appear more than once; give each object its own id")
    if not ids:
        raise FitError(f"{info_path}: lists no object")
    warnings = []
    for obj_id, entry in ((int(k), dict(v)) for k, v in pairs):
        path = folder / f"obj_{obj_id:06d}.ply"
        if not path.is_file():
            raise FitError(f"{path}: object {obj_id} of {info_path} has no mesh")
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
        if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
            raise FitError(f"{path}: empty mesh (no triangles); export the object's surface")
        areas = mesh.area_faces
        if (areas > 0).sum() < 4 or float(areas.sum()) <= 0:
            raise FitError(f"{path}: degenerate mesh (its triangles have no area)")
        diameter = float(entry.get("diameter", mesh_info(np.asarray(mesh.vertices))["diameter"]))
        if diameter < 10.0:
            raise FitError(f"{path}: diameter {diameter:.4g} mm; the mesh looks like metres, BOP meshes are in mm "
                           f"(scale it by 1000)")
        if diameter > 5000.0:
            raise FitError(f"{path}: diameter {diameter / MM:.1f} m; too large for a tabletop object, check its unit")
        if not mesh.is_watertight:
            warnings.append(f"{path}: not watertight (open or non-manifold edges); it renders, but check the export")
    return warnings


def _check_out(out: Path, objects: Path, resume: bool) -> None:
    """Refuse an --out that holds another bundle (or another fit's work) unless it is this fit's."""
    manifest = out / "fit.json"
    if not out.exists() or not any(out.iterdir()):
        return
    if not manifest.is_file():
        raise FitError(f"--out {out}: not empty and not a fit of these objects; choose an empty folder")
    recorded = json.loads(manifest.read_text())
    if recorded.get("objects_digest") != _objects_digest(objects):
        raise FitError(f"--out {out}: holds a bundle fitted on other objects ({recorded.get('objects')}); "
                       f"choose another folder")
    if not resume:
        raise FitError(f"--out {out}: holds a fit of these objects; pass --resume to continue it")


def _objects_digest(objects: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    for path in sorted(Path(objects).glob("*")):
        if path.suffix in (".ply", ".json"):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------- stages


def _stage(out: Path, name: str, resume: bool, work, progress: Progress) -> None:
    marker = out / "work" / f"{name}.done"
    if resume and marker.is_file():
        print(f"fit: {name}: done before, skipped")
        progress.end(name, progress.estimates.get(name, 0.0))  # its time is not this run's
        return
    start = time.time()
    print(f"fit: {progress.begin(name)}")
    work()
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(f"{time.time() - start:.0f} s\n")
    progress.end(name, time.time() - start)
    print(f"fit: {name}: {time.time() - start:.0f} s")


def _render(out: Path, objects: Path, images: int, seed: int, splits: tuple[str, ...], count_objects: int) -> None:
    from model.data.generate import make_dataset

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    for name, (split, offset, per_object, extra) in SPLITS.items():
        if name not in splits:
            continue
        root = out / "data" / name
        if (root / f"{name}.done").is_file():
            continue
        shutil.rmtree(root, ignore_errors=True)
        # Evaluation splits shrink with a small budget, never below 2 images per object.
        count = images if per_object is None else max(2, min(per_object, images // 10))
        make_dataset(["--out", str(root), "--split", split, "--images-per-object", str(count),
                      "--seed", str(seed + offset), "--randomize", "--objects", str(objects), *extra,
                      # A worker process takes seconds to start: worth it for a real split, not a tiny one.
                      "--workers", str(cpus if count * count_objects >= PARALLEL_RENDER_IMAGES else 1)])
        (root / f"{name}.done").write_text("")


def _train(out: Path, start: Path, steps: int | None, budget_steps: int, device: str, bf16: bool, compile: bool,
           mask_draws: int, resume: bool, table_directions: int) -> None:
    """Train the head; ``steps`` None: half the number of training clouds, at most ``budget_steps``.
    ``table_directions``: size of the training objects' latent tables (only training uses them)."""
    from model.network.checkpoint import load_checkpoint
    from model.inference.clean import CleanConfig
    from model.training.head_train import HeadTrainConfig, fit_head
    from model.inference.latent_cache import LatentCacheConfig
    from model.training.train import has_checkpoint
    from model.training.train_data import BopScenes

    train_root = out / "data" / "train"
    clean = CleanConfig()
    # The split once per draw: every target gets that many independent mask corruptions.
    source = BopScenes([train_root] * mask_draws, "train", corrupt_masks=True, clean=clean, seed=0)
    val = BopScenes(out / "data" / "val", "test", corrupt_masks=True, clean=clean, seed=1)
    if steps is None:
        # With about 10,000 training clouds the held-out loss stops falling after 2,000-6,000 steps
        # of 1,024 poses and rises after that, as the head learns the clouds (docs/training.md,
        # "`default`: the 10 bundled objects, refitted"): more images or mask draws pay where more
        # steps do not.
        steps = int(np.clip(len(source.scenes) // 2, 200, budget_steps))
        print(f"fit: {len(source.scenes)} training clouds: {steps} head steps")
    head = out / "work" / "head"
    resuming = resume and has_checkpoint(head, "last")
    model, _ = load_checkpoint(head / "last" if resuming else start)
    config = HeadTrainConfig(steps=steps, samples_per_target=1, lr=3e-4, val_every=max(100, steps // 12))
    fit_head(model.to(device), source.scenes, val.scenes, source.objects, config, head, resume=resuming, bf16=bf16,
             compile=compile, cache=LatentCacheConfig(cache_dir=out / "work" / "tables", directions=table_directions),
             latents_dir=out / "work" / "latents")


def evaluate_bundle(out: Path, device: str, splits: dict[str, Path], limit: int | None = None) -> dict[str, dict]:
    """summary.json of every split (name -> BOP root with a test split), written in OUT/eval/NAME."""
    from model.inference.estimator import PoseEstimator
    from model.inference.types import InferenceParams
    from model.evaluation.records import save_records
    from model.evaluation.report import plot_recall, summarise
    from model.evaluation.run import run_evaluation
    from model.evaluation.pose_errors import recall_curve
    from model.inference.latent_cache import LatentCacheConfig, default_cache_dir
    from model.inference.pipeline import PRESETS

    estimator = PoseEstimator.from_checkpoint(out / "model", device=device,
                                              latent_cache=LatentCacheConfig(cache_dir=default_cache_dir())
                                              ).with_pipeline(PRESETS["default"])
    summaries = {}
    for name, root in splits.items():
        results = run_evaluation(estimator, root, "test", InferenceParams(), limit=limit)
        summary = summarise(results)
        summary["recall_curve"] = recall_curve(np.array([r.errors[r.pick(SERVED_RULE)] for r in results])).tolist()
        folder = out / "eval" / name
        folder.mkdir(parents=True, exist_ok=True)
        save_records(folder / "targets.npz", results)  # every particle's keys and errors, for re-ranking
        (folder / "summary.json").write_text(json.dumps(summary, indent=2))
        plot_recall(folder / "recall.png", results)
        summaries[name] = summary
    return summaries


def plot_curves(path: Path, history: list[dict], summaries: dict[str, dict]) -> None:
    """``curves.png``: the held-out loss over the training steps (translation and rotation, as a
    fraction of predicting zero) and the recall against threshold under the served rule on every
    evaluated split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.evaluation.pose_errors import ACC_THRESHOLD, AUC_THRESHOLDS

    fig, (loss, recall) = plt.subplots(1, 2, figsize=(10, 4))
    steps = [h["step"] for h in history]
    for key, label in (("trans_ratio", "translation"), ("rot_ratio", "rotation")):
        loss.plot(steps, [h[key] for h in history], marker="o", ms=3, label=label)
    loss.set_xlabel("head step")
    loss.set_ylabel("held-out DSM loss / predicting zero")
    loss.set_title("training")
    loss.legend()
    for split, s in summaries.items():
        if "recall_curve" in s:
            recall.plot(AUC_THRESHOLDS, s["recall_curve"],
                        label=f"{split} ({100 * s['rules'][SERVED_RULE]['mean']['acc']:.1f}%)")
    recall.axvline(ACC_THRESHOLD, color="grey", lw=0.8, ls="--")
    recall.set_xlabel("threshold (× diameter)")
    recall.set_ylabel(f"recall by {SERVED_RULE} (ADD / ADD-S)")
    recall.set_ylim(0, 1)
    recall.set_title("accuracy")
    recall.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(summaries: dict[str, dict], names: dict[int, str]) -> str:
    """report.md's table: one row per split, then per-object ACC-0.1 under the served rule."""
    lines = ["| split | targets | ACC-0.1 score | latent | joint | oracle | AUC score | s/target |",
             "|---|---|---|---|---|---|---|---|"]
    for split, s in summaries.items():
        r = s["rules"]
        lines.append(f"| {split} | {s['targets']} | {100 * r['score']['mean']['acc']:.1f}% | "
                     f"{100 * r['latent']['mean']['acc']:.1f}% | {100 * r['joint']['mean']['acc']:.1f}% | "
                     f"{100 * r['oracle']['mean']['acc']:.1f}% | "
                     f"{r['score']['mean']['auc']:.3f} | {s['seconds_per_target']:.2f} |")
    lines += ["", f"Per object, ACC-0.1 by {SERVED_RULE}:", "", "| object | " + " | ".join(summaries) + " |",
              "|---|" + "---|" * len(summaries)]
    ids = sorted({int(o) for s in summaries.values() for o in s["rules"][SERVED_RULE]["per_object"]})
    for obj_id in ids:
        cells = []
        for s in summaries.values():
            entry = s["rules"][SERVED_RULE]["per_object"].get(str(obj_id))
            cells.append(f"{100 * entry['acc']:.0f}% ({entry['targets']})" if entry else "")
        lines.append(f"| {obj_id} {names.get(obj_id, '')} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--objects", type=Path, required=True, help="BOP models folder (meshes in mm, models_info.json)")
    p.add_argument("--out", type=Path, required=True, help="the bundle folder to write")
    p.add_argument("--name", default=None, help="the bundle's name (default: the --out folder's name)")
    p.add_argument("--hours", type=float, default=2.0, help="time budget; sets the data and the steps")
    p.add_argument("--from", dest="start", default="default", metavar="NAME|DIR",
                   help="the bundle whose encoder is kept and whose head training starts from")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="torch.compile the encoder for encoding scenes and tables (a minute to compile, then ~2× faster)")
    p.add_argument("--val-data", type=Path, action="append", default=[],
                   help="a BOP dataset (test split) to evaluate on too; repeat for several")
    p.add_argument("--bundle-objects", type=Path, default=None,
                   help="the BOP models folder the bundle serves (default: --objects); for a generalist fitted on "
                        "training shapes")
    p.add_argument("--table-directions", type=int, default=None,
                   help="directions of the training objects' latent tables (default: as many as the shipped "
                        "tables; fewer are faster to build for many training shapes)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                   help="encode the training clouds and tables under bf16 (default: where it is fast, a GPU or a "
                        "CPU with AMX or AVX-512 bf16)")
    p.add_argument("--resume", action="store_true", help="continue a fit in --out")
    p.add_argument("--images-per-object", type=int, default=None, help="override the budget's training images")
    p.add_argument("--steps", type=int, default=None, help="override the budget's head steps")
    p.add_argument("--mask-draws", type=int, default=2,
                   help="mask corruptions drawn per training target (each loads and encodes the split once more)")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--write-models-info", action="store_true",
                   help="write a missing models_info.json from the meshes (no symmetries)")
    p.add_argument("--eval-limit", type=int, default=None, help="evaluate at most N targets per split")


def run(args: argparse.Namespace) -> int:
    from model.network.bundle import resolve_bundle
    from model.network.checkpoint import checkpoint_paths
    from model.data.objects import MODELS_INFO, load_models, read_models_info
    from model.inference.estimator import bf16_is_fast
    from model.inference.types import InferenceParams
    from model.training.head_train import ship_tables
    from model.inference.latent_cache import LatentCacheConfig
    from model.network.checkpoint import tables_beside

    served = args.bundle_objects or args.objects
    try:
        for warning in check_objects(args.objects, args.write_models_info):
            print(f"fit: warning: {warning}")
        if args.bundle_objects is not None:
            for warning in check_objects(args.bundle_objects):
                print(f"fit: warning: {warning}")
        _check_out(args.out, args.objects, args.resume)
    except FitError as e:
        print(f"fit: {e}")
        return 2
    # The bundle's own objects get synthetic test splits; a generalist's training shapes do not.
    generalist = served.resolve() != args.objects.resolve()
    rendered = ("train", "val") if generalist else tuple(SPLITS)
    bf16 = bf16_is_fast(args.device) if args.bf16 is None else args.bf16
    table_directions = args.table_directions or LatentCacheConfig().directions
    out = args.out
    info = read_models_info(args.objects / MODELS_INFO)
    schedule = plan(args.hours, len(info), args.device, args.images_per_object, args.steps)
    start = resolve_bundle(args.start)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fit.json").write_text(json.dumps({
        "objects": str(args.objects), "objects_digest": _objects_digest(args.objects), "from": start.name,
        "bundle_objects": str(served), "table_directions": table_directions, "bf16": bf16,
        "hours": args.hours, "images_per_object": schedule.images_per_object, "steps": schedule.steps,
        "device": args.device, "seed": args.seed}, indent=2))
    print(f"fit: {len(info)} objects, {schedule.images_per_object} training images each, up to {schedule.steps} "
          f"head steps from '{start.name}' on {args.device}")

    served_count = len(read_models_info(served / MODELS_INFO)) if generalist else None
    progress = Progress(stage_seconds(schedule, len(info), args.device, args.mask_draws, served_count))
    _stage(out, "render", args.resume,
           lambda: _render(out, args.objects, schedule.images_per_object, args.seed, rendered, len(info)), progress)
    _stage(out, "train", args.resume,
           lambda: _train(out, start.checkpoint, args.steps, schedule.steps, args.device, bf16, args.compile,
                          args.mask_draws, args.resume, table_directions), progress)

    def ship() -> None:
        head = out / "work" / "head"
        best = head / "best" if checkpoint_paths(head / "best")[0].is_file() else head / "last"
        for src, dst in zip(checkpoint_paths(best), checkpoint_paths(out / "model")):
            shutil.copyfile(src, dst)
        if (out / "objects").resolve() != served.resolve():
            shutil.copytree(served, out / "objects", dirs_exist_ok=True)
        ship_tables(out / "model", out / "objects", args.device, compile=args.compile,
                    sources=(out / "work" / "tables", tables_beside(start.checkpoint)))

    _stage(out, "tables", args.resume, ship, progress)
    splits = {} if generalist else {"synthetic test": out / "data" / "test",
                                    "held-out sensor and backdrop": out / "data" / "heldout"}
    splits.update({root.name: root for root in args.val_data})
    summaries: dict[str, dict] = {}

    def evaluate() -> None:
        summaries.update(evaluate_bundle(out, args.device, splits, args.eval_limit))
        (out / "work" / "evaluation.json").write_text(json.dumps(summaries))

    _stage(out, "evaluate", args.resume, evaluate, progress)
    if not summaries:
        summaries.update(json.loads((out / "work" / "evaluation.json").read_text()))
    # A generalist's evaluation sets hold objects of their own, so its training shapes name none of them.
    names = {} if generalist else {k: info[k].get("ycb_name", m.name) for k, m in load_models(args.objects).items()}
    name = args.name or out.name
    trained_on = (f"{len(info)} training shapes ({args.objects.name}), serving {served_count} other objects"
                  if generalist else f"{len(info)} objects of {args.objects.name}")
    head_config = out / "work" / "head" / "train_config.json"
    steps = json.loads(head_config.read_text())["steps"] if head_config.is_file() else schedule.steps
    figures = {f"{split}, ACC-0.1 by {rule}": f"{100 * s['rules'][rule]['mean']['acc']:.1f}%"
               for split, s in summaries.items() for rule in ("score", SERVED_RULE)}
    (out / "bundle.json").write_text(json.dumps({
        "name": name, "description": f"{trained_on}, fitted from '{start.name}'",
        "checkpoint": "model", "objects": "objects",
        "training_data": f"make-dataset --randomize, {schedule.images_per_object} images per object "
                         f"(structured light and stereo; table, wall, none), corrupted and cleaned masks",
        "figures": figures}, indent=2))
    (out / "report.md").write_text(
        f"# Model bundle `{name}`\n\nMade by `particlepose fit` from `{start.name}` on {trained_on} "
        f"({schedule.images_per_object} randomised training images per object, {steps} head steps, "
        f"{args.device}). Evaluated with the default pipeline (20 particles, {InferenceParams().steps} steps, latent cache, ICP, depth "
        f"check, mask cleaning, fp32). `curves.png` beside this file shows the held-out loss over training and "
        f"the recall curves.\n\n"
        + report(summaries, names) + "\n")
    history_path = out / "work" / "head" / "history.jsonl"
    history = [json.loads(line) for line in history_path.read_text().splitlines()] if history_path.is_file() else []
    plot_curves(out / "curves.png", history, summaries)
    print(f"fit: bundle '{name}' in {out}")
    print(report(summaries, names))
    return 0
