"""``particlepose evaluate``: run the estimator on every target of a BOP split and score it.

Writes ``results.csv`` (BOP results format: ``scene_id,im_id,obj_id,score,R,t,time``, R row-major,
t in mm, one row per target for the hypothesis chosen by ``--selection``), ``summary.json``
(ACC-0.1 and AUC per object and on average, for five selection rules: score, latent, joint, single
particle, oracle; plus each rule's rank correlation with the true ranking of the particles, and its
ACC-0.1 up to the symmetries of each object's shape, :mod:`model.data.shape_symmetry`), and
``recall.png`` (recall against threshold), and ``modes.csv`` (the same format, one row per mode of
:mod:`model.inference.modes`, best first; summary.json's ``modes`` has their recall@1-3 and set
recall, :mod:`model.evaluation.mode_recall`), and ``sets.csv`` (the same format: each target's first
mode and the modes flagged indistinguishable from it). summary.json's ``bop19`` holds BOP19's AR of
results.csv (:mod:`model.evaluation.bop19`: VSD, MSSD, MSPD, overall and per object). Each
finished image's targets are also kept under ``targets/``
(:func:`~model.evaluation.records.save_records`), so ``--resume`` carries an interrupted run on
where it stopped. The files are written by :mod:`model.evaluation.records` (the records and the
CSVs) and :mod:`model.evaluation.report` (summary.json, the plot, the printed table).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from itertools import groupby
from pathlib import Path

import numpy as np

from model.data import ASSETS
from model.data.bop import iter_targets
from model.data.masks import BoxNoise, MaskNoise, noisy_box, perturb_mask
from model.data.objects import load_models
from model.data.pointcloud import backproject
from model.evaluation.classical import ClassicalConfig, ClassicalEstimator
from model.evaluation.pose_errors import ACC_THRESHOLD, metric_points, pose_error, recall
from model.evaluation.records import TargetResult, failed_target, load_records, record_name, save_records, write_csv
from model.evaluation.report import bop19_summary, format_table, modes_into, plot_recall, summarise
from model.data.shape_symmetry import errors_up_to, shape_symmetries
from model.evaluation.mode_recall import FAMILY_STEP_DEG
from model.inference.boxes import Box, BoxSegment, segment_boxes_in_detail
from model.inference.clean import CleanConfig, clean_mask
from model.inference.estimator import RUNTIMES, PoseEstimator
from model.inference.latent_cache import LatentCacheConfig, default_cache_dir
from model.inference.modes import ModeConfig, ModeShape
from model.inference.pipeline import PRESETS, Pipeline, pipeline
from model.inference.refine import RefineConfig
from model.inference.sampler import SamplerConfig
from model.inference.selection import RULES as SELECTION_RULES
from model.inference.types import BoxRegion, EstimationRequest, InferenceParams, ObjectCloud
from model.inference.verify import DepthView
from model.network.config import from_settings

DEFAULT_CHECKPOINT = ASSETS / "model" / "default"


def near_errors(R: np.ndarray, t: np.ndarray, truth, points: np.ndarray, shape: ModeShape, errors: np.ndarray,
                diameter: float) -> tuple[np.ndarray | None, np.ndarray]:
    """Each particle's error (``R (P, 3, 3), t (P, 3)`` against ``truth.R, truth.t``, on the metric
    ``points``, in diameters) turned about the shape's free axis every 10° (``None`` without one),
    and up to its near-symmetries with those turns: ``-> family (P,) | None, near (P,)``, each no
    larger than ``errors (P,)`` (ADD-S for a declared-symmetric object)."""
    family_turns = shape.free_axis.turns(FAMILY_STEP_DEG) if shape.free_axis is not None else np.eye(4)[None]
    family = None
    if shape.free_axis is not None:
        family = np.minimum(errors, errors_up_to(R, t, truth.R, truth.t, points, family_turns[1:]) / diameter)
    turns = [T @ F for T in [np.eye(4), *shape.twins] for F in family_turns][1:]
    near = np.minimum(errors, errors_up_to(R, t, truth.R, truth.t, points, np.stack(turns)) / diameter) if turns else errors
    return family, near


def target_boxes(group: list, boxes: str, noise: BoxNoise | None, seed: int) -> list[Box | None]:
    """Each target's ``bbox_visib`` (``boxes`` "visib") or ``bbox_obj`` ("obj") from
    scene_gt_info.json, clipped to the image (None where nothing of it is inside), with a
    detector's error drawn where ``noise`` is given: what a 2D detector would send in place of the
    masks. Raises ValueError without scene_gt_info."""
    out = []
    for g in group:
        box = g.bbox_visib if boxes == "visib" else g.bbox_obj
        if box is None:
            raise ValueError(f"--boxes {boxes}: scene {g.scene_id} has no scene_gt_info.json to take the boxes from")
        if noise is not None:
            box = noisy_box(box, noise, np.random.default_rng([seed, g.scene_id, g.im_id, g.gt_index]))
        x, y, w, h = (int(round(v)) for v in box)
        out.append(Box(x, y, w, h).clipped(g.depth.shape[1], g.depth.shape[0]) if w > 0 and h > 0 else None)
    return out


def box_masks(group: list, boxes: list[Box | None], diameters: list[float]) -> list[BoxSegment | None]:
    """Each target's box of an image segmented (:mod:`model.inference.boxes`), all the image's
    boxes together; None for a target without a box."""
    given = [i for i, b in enumerate(boxes) if b is not None]
    out: list[BoxSegment | None] = [None] * len(group)
    if given:
        found = segment_boxes_in_detail(group[0].depth, group[0].intrinsics, [boxes[i] for i in given],
                                        [diameters[i] for i in given])
        for i, segment in zip(given, found):
            out[i] = segment
    return out


def run_evaluation(
    estimator: PoseEstimator, data: Path, split: str, params: InferenceParams, limit: int | None = None,
    progress: bool = True, min_visib_fract: float = 0.1, per_target: bool = False,
    mask_noise: MaskNoise | None = None, clean: CleanConfig | None = CleanConfig(), records: Path | None = None,
    boxes: str | None = None, box_noise: BoxNoise | None = None,
) -> list[TargetResult]:
    """Estimate every target and measure every particle. The targets of an image share one batch
    and its wall time, unless ``per_target``: then each is its own request, timed alone.

    ``mask_noise`` corrupts each target's mask first, drawn from (params.seed, scene, image, gt
    index), so every run of the same split corrupts it alike; ``clean`` cleans it
    (:mod:`model.inference.clean`; None passes the mask through). A target left with no point is
    counted as failed, with every particle's error infinite.

    ``records``: a folder where each image's results are saved once it is done, and where the
    images saved by an earlier run of the same settings are read back instead of estimated again.
    The per-request seeds make a resumed run's results those of an uninterrupted one."""
    if isinstance(estimator, PoseEstimator):
        estimator.warm_up()  # a one-off, not part of any image's time
    models = load_models(data / "models")
    clouds = {k: ObjectCloud.of(m, estimator.config.cloud.object_points) for k, m in models.items()}
    points = {k: metric_points(m.vertices) for k, m in models.items()}
    symmetries: dict[int, np.ndarray] = {}  # shape symmetries of the asymmetric objects met so far
    targets = iter_targets(data / split, min_visib_fract=min_visib_fract)
    done = {}
    if records is not None:
        records.mkdir(parents=True, exist_ok=True)
        done = {f.stem: f for f in records.glob("*.npz")}
    results: list[TargetResult] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="evaluate", unit="target", total=limit)
    for (scene_id, im_id), group in groupby(targets, key=lambda g: (g.scene_id, g.im_id)):
        group = list(group)
        image = record_name(scene_id, im_id)
        if image in done:
            saved = load_records(done[image])
            results += saved[: None if limit is None else max(0, limit - len(results))]
            if bar is not None:
                bar.update(len(saved))
            if limit is not None and len(results) >= limit:
                break
            continue
        first = len(results)
        observed = []
        group = [g for g in group if (g.mask & (g.depth > 0)).any()]  # nothing visible: not a target
        # What the server does before inference, the mask cleaning and the box segmentation, is
        # part of the image's time: the noise drawn for a run is not.
        preparing = 0.0
        start = time.perf_counter()
        if boxes is not None and group:
            given = box_masks(group, target_boxes(group, boxes, box_noise, params.seed),
                              [models[g.obj_id].diameter for g in group])
        for k, g in enumerate(group):
            mask = g.mask
            rng = np.random.default_rng([params.seed, scene_id, im_id, g.gt_index])
            if mask_noise is not None:
                preparing += time.perf_counter() - start
                mask = perturb_mask(mask, mask_noise, rng, [o.mask for o in group if o.gt_index != g.gt_index])
                start = time.perf_counter()
            region = None
            if boxes is not None:
                mask = given[k].mask if given[k] is not None else np.zeros(g.depth.shape, dtype=bool)
            if clean is not None and mask.any():
                mask = clean_mask(g.depth, mask, g.intrinsics, models[g.obj_id].diameter, clean).mask
            if boxes is not None and mask.any():
                region = BoxRegion.of(g.depth, given[k].candidates, mask, g.intrinsics, frame=0)
            cloud = backproject(g.depth, mask, g.intrinsics)
            if len(cloud) == 0:
                results.append(failed_target(g, models[g.obj_id].symmetric, params.particles))
                continue
            observed.append((g, cloud, region))
        preparing += time.perf_counter() - start
        truncated = limit is not None and len(observed) > limit - len(results)
        if limit is not None:
            observed = observed[: max(0, limit - len(results))]
        if not observed:
            if limit is not None and len(results) >= limit:
                break
            continue
        group = [g for g, _, _ in observed]
        requests = [EstimationRequest(cloud, clouds[g.obj_id], params, view=DepthView(g.depth, g.intrinsics),
                                      region=region)
                    for g, cloud, region in observed]
        if estimator.latent_cache is not None:
            for r in requests:
                estimator.prepare(r.obj)  # a one-off per object, not part of any image's time
        # The image's time: its preparation and its one batch, or its targets' own times summed.
        outputs, seconds = [], preparing
        stages: dict[str, float] = {"prepare": preparing}
        for batch in ([[r] for r in requests] if per_target else [requests]):
            start = time.perf_counter()
            ran = estimator.estimate_batch(batch)
            seconds += time.perf_counter() - start
            outputs += ran
            for name, s in ran[0].stage_seconds.items():  # one sampler run: its requests share the stages
                stages[name] = stages.get(name, 0.0) + s
        for g, out in zip(group, outputs):
            hyps = sorted(out.hypotheses, key=lambda h: h.particle)
            R = np.stack([h.R for h in hyps])
            t = np.stack([h.t for h in hyps])
            model = models[g.obj_id]
            errors = np.array([pose_error(R[i], t[i], g.R, g.t, points[g.obj_id], model.symmetric)
                               for i in range(len(hyps))]) / model.diameter
            checked = hyps[0].free_space_violation is not None  # what the engine did, not what it was told
            if not model.symmetric and g.obj_id not in symmetries:
                symmetries[g.obj_id] = shape_symmetries(model)
            turns = symmetries.get(g.obj_id, ())  # none kept for a declared-symmetric object (ADD-S)
            shape = errors_up_to(R, t, g.R, g.t, points[g.obj_id], turns) / model.diameter if len(turns) else errors
            family, near = near_errors(R, t, g, points[g.obj_id], clouds[g.obj_id].shape, errors, model.diameter)
            results.append(TargetResult(
                scene_id, im_id, g.obj_id, model.symmetric, errors,
                np.array([h.score_key for h in hyps]), np.array([h.latent_distance for h in hyps]), R, t, seconds,
                np.array([h.free_space_violation for h in hyps]) if checked else None,
                estimator.verify.weight if checked else 0.0, stages, shape,
                np.array([h.fit_residual for h in hyps]), out.second_look_dropped, family, near,
                np.array([-1 if h.twin_of is None else h.twin_of for h in hyps]),
            ))
        if records is not None and not truncated:  # an image cut short by the limit is not complete
            save_records(records / f"{image}.npz", results[first:])
        if bar is not None:
            bar.update(len(group))
            sel = np.array([r.errors[r.pick(params.selection)] for r in results])
            bar.set_postfix({f"acc_{params.selection}": f"{recall(sel, ACC_THRESHOLD):.3f}"})
        if limit is not None and len(results) >= limit:
            break
    if bar is not None:
        bar.close()
    if not results:
        raise ValueError(f"evaluate: no target with visible depth in {data / split}")
    return results


# ------------------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="BOP dataset root (with models/ and the split)")
    p.add_argument("--split", default="test")
    p.add_argument("--method", choices=("particles", "classical"), default="particles",
                   help="'particles': the learned model (the default); 'classical': the registration baseline with "
                        "no training, FPFH + RANSAC + point-to-plane ICP (model.evaluation.classical, needs "
                        "pip install .[baseline]), one pose per target; the model, pipeline and cache flags are "
                        "then ignored")
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--model", default=None, metavar="NAME|DIR",
                   help="a model bundle (particlepose models lists the bundled ones); sets --checkpoint")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--selection", choices=SELECTION_RULES, default=None,
                   help="the rule whose pick results.csv holds (default: the preset's; summary.json has every rule)")
    p.add_argument("--render-interval", type=int, default=1)
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--steps", type=int, default=None, help="Langevin steps of a full search (default: the preset's, "
                   "25 for default and 100 for paper)")
    p.add_argument("--seed", type=int, default=0)
    add_pipeline_arguments(p)
    p.add_argument("--mask-noise", type=mask_noise, default=None, metavar="KIND=PX",
                   help="corrupt every target's mask first: dilate=PX, erode=PX, jitter=PX (a ragged boundary "
                        "of up to PX), bleed=PX (grown onto the nearest other object or the support only), "
                        "cut=SHARE (a piece on the side facing the nearest other object missing) or instance "
                        "(the nearest other object's mask merged in), drawn per target from --seed")
    p.add_argument("--boxes", choices=("visib", "obj"), default=None,
                   help="give each target its box from scene_gt_info.json (bbox_visib or bbox_obj) as a filled "
                        "mask in place of its mask: what a 2D detector sends")
    p.add_argument("--box-noise", type=box_noise, default=None, metavar="scale=F,shift=F",
                   help="with --boxes: a detector's error, each box scaled by up to F of its size and shifted by "
                        "up to F of it, drawn per target from --seed")
    p.add_argument("--clean", action=argparse.BooleanOptionalAction, default=True,
                   help="clean each mask against the depth before estimating (the default; model.inference.clean)")
    p.add_argument("--clean-settings", type=settings_of(CleanConfig), default="", metavar="FIELD=VALUE,...",
                   help="mask-cleaning settings over the defaults, e.g. 'rim_ratio=0' (model.inference.clean)")
    p.add_argument("--limit", type=int, default=None, help="evaluate only the first N targets")
    p.add_argument("--bop19", action=argparse.BooleanOptionalAction, default=True,
                   help="score results.csv by BOP19's AR (VSD, MSSD, MSPD) into summary.json (the default; "
                        "model.evaluation.bop19)")
    p.add_argument("--resume", action="store_true",
                   help="carry on an interrupted run into the same --out with the same settings: the images it "
                        "finished (OUT/targets) are read back, not estimated again")
    p.add_argument("--bf16", action="store_true", help="encode under bf16 autocast")
    p.add_argument("--compile", action="store_true", help="torch.compile the encoder")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--runtime", choices=RUNTIMES, default="auto",
                   help="what takes the latent cache's Langevin steps: onnxruntime (one ONNX Runtime graph a step, "
                        "CPU only; model.inference.step_graph), torch (eager), auto (onnxruntime on a CPU with the "
                        "latent cache)")
    p.add_argument("--one-at-a-time", action="store_true",
                   help="estimate each target as a request of its own, timed alone (one object a request), "
                        "instead of an image's targets in one batch")
    add_cache_arguments(p)


def box_noise(text: str) -> BoxNoise:
    """``scale=F,shift=F`` as a BoxNoise; a bad one is an argparse error naming the rule."""
    try:
        return BoxNoise.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def mask_noise(text: str) -> MaskNoise:
    """``KIND=PX`` as a MaskNoise; a bad one is an argparse error naming the flag's rule."""
    try:
        return MaskNoise.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def settings_of(config: type):
    """An argparse type for ``FIELD=VALUE,...`` settings of the dataclass ``config``: the text, once
    it parses; a bad one is an argparse error naming it."""
    def check(text: str) -> str:
        try:
            from_settings(config, text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return text

    check.__name__ = f"{config.__name__} settings"  # what argparse names in its error
    return check


def add_pipeline_arguments(p: argparse.ArgumentParser) -> None:
    """``--preset`` and the settings that override it (:mod:`model.inference.pipeline`)."""
    p.add_argument("--preset", choices=tuple(PRESETS), default="default",
                   help="the pipeline: 'default' (ICP, depth check, the joint ranking) or 'paper' "
                        "(the paper's sampler, step 2/|s|^2, noise 0.01, wrapped-normal start, ranked by the "
                        "final score norm, no ICP, no depth check); the flags below override it")
    p.add_argument("--sampler", type=settings_of(SamplerConfig), default="", metavar="FIELD=VALUE,...",
                   help="sampler settings over the preset's, e.g. 'noise_scale=0.5,rank_units=score'")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="ICP every final particle onto the observed depth before ranking (on in the default "
                        "preset; not the paper's method)")
    p.add_argument("--icp", type=settings_of(RefineConfig), default="", metavar="FIELD=VALUE,...",
                   help="ICP settings over the defaults, e.g. 'iterations=5,model_points=512' (model.inference.refine)")
    p.add_argument("--verify", action=argparse.BooleanOptionalAction, default=None,
                   help="weigh the ranking by how much of each pose the depth image contradicts (on in the "
                        "default preset; not the paper's method, model.inference.verify)")
    p.add_argument("--second-look", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate again on the points the first estimate's best poses explain, where it leaves "
                        "some of the cloud unexplained (on in the default preset; not the paper's method, "
                        "model.inference.second_look)")


def pipeline_of(args: argparse.Namespace) -> Pipeline:
    return pipeline(args.preset, args.sampler, args.refine, args.verify, args.icp, args.second_look)


def add_cache_arguments(p: argparse.ArgumentParser, switch: bool = True) -> None:
    """The latent-table settings; ``switch`` adds ``--latent-cache`` for commands where it is optional."""
    if switch:
        p.add_argument("--latent-cache", action=argparse.BooleanOptionalAction, default=True,
                       help="look object latents up in per-object tables (the default; the model's head is "
                            "trained on them) instead of rendering every k-th step (k is then ignored)")
    p.add_argument("--cache-directions", type=int, default=LatentCacheConfig.directions)
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where tables persist (default: $PARTICLEPOSE_CACHE_DIR or ~/.cache/particlepose/latents)")


def cache_config(args: argparse.Namespace) -> LatentCacheConfig:
    return LatentCacheConfig(directions=args.cache_directions, cache_dir=args.cache_dir or default_cache_dir())


def start_records(out: Path, settings: dict, resume: bool) -> Path:
    """The records folder of a run into ``out``: emptied for a new run; for a resumed one, kept when
    the earlier run's settings (``out/settings.json``) are these, else a ValueError naming the
    settings that differ, since mixing two settings' results would report neither."""
    records = out / "targets"
    stored = out / "settings.json"
    settings = json.loads(json.dumps(settings))  # as it reads back: tuples become lists
    if resume and stored.exists():
        before = json.loads(stored.read_text())
        changed = sorted(k for k in settings.keys() | before.keys() if settings.get(k) != before.get(k))
        if changed:
            raise ValueError(f"--resume: {out} holds a run with other settings ({', '.join(changed)}); "
                             "use another --out or the same settings")
    else:
        for f in records.glob("*.npz") if records.exists() else ():
            f.unlink()
    out.mkdir(parents=True, exist_ok=True)
    stored.write_text(json.dumps(settings, indent=2))
    return records


def run(args: argparse.Namespace) -> int:
    from model.network.bundle import checkpoint_of

    if args.box_noise is not None and args.boxes is None:
        print("evaluate: --box-noise needs --boxes visib|obj", file=sys.stderr)
        return 2
    if args.boxes is not None and args.mask_noise is not None:
        print("evaluate: --boxes replaces the masks, so --mask-noise has none to corrupt: give one of them", file=sys.stderr)
        return 2
    if args.method == "classical":
        return run_classical(args)
    args.checkpoint = checkpoint_of(args.model, args.checkpoint)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    pipe = pipeline_of(args)
    refine, verify = pipe.refine, pipe.verify
    params = InferenceParams(particles=args.particles, steps=args.steps or pipe.steps, render_interval=args.render_interval,
                             selection=args.selection or pipe.selection, seed=args.seed)
    clean = from_settings(CleanConfig, args.clean_settings) if args.clean else None
    settings = {**asdict(params), "checkpoint": str(args.checkpoint), "data": str(args.data),
                "split": args.split, "bf16": args.bf16, "compile": args.compile, "device": args.device,
                "runtime": args.runtime, "one_at_a_time": args.one_at_a_time,
                "latent_cache_directions": args.cache_directions if args.latent_cache else None,
                "preset": args.preset, "sampler": asdict(pipe.sampler), "refine": asdict(refine) if refine else None,
                "verify": asdict(verify) if verify else None,
                "second_look": asdict(pipe.second_look) if pipe.second_look else None,
                **input_settings(args), "clean": asdict(clean) if clean else None}
    return evaluate_into(args, lambda: PoseEstimator.from_checkpoint(
        args.checkpoint, device=args.device, bf16=args.bf16, compile=args.compile, runtime=args.runtime,
        latent_cache=cache_config(args) if args.latent_cache else None).with_pipeline(pipe), params, clean, settings)


def run_classical(args: argparse.Namespace) -> int:
    """``--method classical``: the registration baseline (:mod:`model.evaluation.classical`) through
    :func:`evaluate_into`, scored and written as the learned model's runs are."""
    try:
        estimator = ClassicalEstimator(ClassicalConfig(), seed=args.seed)
    except ImportError as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    # One pose per target; every rule picks it, and the score rule's key (its fit residual)
    # gives results.csv's score.
    params = InferenceParams(particles=1, selection=args.selection or "score", seed=args.seed)
    clean = from_settings(CleanConfig, args.clean_settings) if args.clean else None
    settings = {"method": "classical", "classical": asdict(estimator.settings), "seed": args.seed,
                "selection": params.selection, "data": str(args.data), "split": args.split,
                **input_settings(args), "clean": asdict(clean) if clean else None}
    return evaluate_into(args, lambda: estimator, params, clean, settings)


def input_settings(args: argparse.Namespace) -> dict:
    """settings.json's record of what each target was given in place of its true mask."""
    return {"mask_noise": asdict(args.mask_noise) if args.mask_noise else None, "boxes": args.boxes,
            "box_noise": asdict(args.box_noise) if args.box_noise else None}


def evaluate_into(args: argparse.Namespace, make_estimator, params: InferenceParams, clean: CleanConfig | None,
                  settings: dict) -> int:
    """Start (or resume) the records of ``settings`` in ``args.out``, run the estimator that
    ``make_estimator()`` gives (a :class:`PoseEstimator` or anything with its ``estimate_batch``)
    over the split of ``args``, and write ``results.csv``, ``summary.json`` (with the BOP19 scores
    unless ``--no-bop19``) and ``recall.png``; print the table. A refused resume returns 2 before
    any estimator is made (no model loaded, no table built)."""
    try:
        records = start_records(args.out, settings, args.resume)
    except ValueError as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    estimator = make_estimator()
    results = run_evaluation(estimator, args.data, args.split, params, limit=args.limit, mask_noise=args.mask_noise,
                             clean=clean, records=records, boxes=args.boxes, box_noise=args.box_noise,
                             per_target=args.one_at_a_time)
    summary = summarise(results)
    summary["settings"] = settings
    write_csv(args.out / "results.csv", results, params.selection)
    summary["modes"] = modes_into(args.out / "modes.csv", args.data, results, params.selection,
                                  getattr(estimator, "modes", ModeConfig()))
    if args.bop19:
        summary["bop19"] = bop19_summary(args.data, args.split, args.out / "results.csv", results,
                                         limited=args.limit is not None)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_recall(args.out / "recall.png", results)
    print(format_table(summary))
    return 0
