"""What an evaluation reports of its targets: summary.json's figures per selection rule
(:func:`summarise`), the modes' (:func:`modes_into`) and BOP19's (:func:`bop19_summary`), the
recall plot and the printed table."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from model.data.objects import load_models
from model.evaluation import bop19
from model.evaluation.mode_recall import (format_modes, mode_summary, without_near_symmetry, write_modes_csv,
                                          write_sets_csv)
from model.evaluation.pose_errors import ACC_THRESHOLD, AUC_THRESHOLDS, auc, rank_correlation, recall, recall_curve
from model.evaluation.records import RULES, TargetResult
from model.inference.modes import ModeConfig, ModeShape


def summarise(results: list[TargetResult]) -> dict:
    """ACC-0.1, AUC and rank correlations per rule, per object and averaged over objects."""
    obj_ids = sorted({r.obj_id for r in results})
    summary: dict = {"targets": len(results), "objects": obj_ids, "rules": {}}
    images = {(r.scene_id, r.im_id): r.seconds for r in results}
    summary["seconds_per_image"] = float(np.mean(list(images.values())))
    summary["seconds_per_target"] = float(sum(images.values()) / len(results))
    by_image = {(r.scene_id, r.im_id): r.stages for r in results}
    names = sorted({name for stages in by_image.values() for name in stages})
    summary["stage_seconds_per_target"] = {
        name: float(sum(stages.get(name, 0.0) for stages in by_image.values()) / len(results)) for name in names}
    dropped = np.array([r.second_look_dropped for r in results])
    summary["second_look"] = {"share_of_targets": float((dropped > 0).mean()),
                              "mean_dropped": float(dropped[dropped > 0].mean()) if (dropped > 0).any() else 0.0}
    for rule in RULES:
        chosen = np.array([r.errors[r.pick(rule)] for r in results])
        ids = np.array([r.obj_id for r in results])
        per_object = {
            str(o): {"targets": int((ids == o).sum()), "acc": recall(chosen[ids == o], ACC_THRESHOLD),
                     "auc": auc(chosen[ids == o])}
            for o in obj_ids
        }
        shape = np.array([r.shape_error(rule) for r in results])
        shape_per_object = {str(o): recall(shape[ids == o], ACC_THRESHOLD) for o in obj_ids}
        near = np.array([r.near_error(rule) for r in results])
        near_per_object = {str(o): recall(near[ids == o], ACC_THRESHOLD) for o in obj_ids}
        corr = np.array([(np.nan, np.nan) if r.failed else rank_correlation(r.ranking_key(rule), r.errors)
                         for r in results])
        summary["rules"][rule] = {
            "mean": {"acc": float(np.mean([v["acc"] for v in per_object.values()])),
                     "auc": float(np.mean([v["auc"] for v in per_object.values()]))},
            "pooled": {"acc": recall(chosen, ACC_THRESHOLD), "auc": auc(chosen)},
            "spearman": float(np.nanmean(corr[:, 0])) if np.isfinite(corr[:, 0]).any() else float("nan"),
            "kendall": float(np.nanmean(corr[:, 1])) if np.isfinite(corr[:, 1]).any() else float("nan"),
            "per_object": per_object,
            "shape": {"mean": {"acc": float(np.mean(list(shape_per_object.values())))}, "per_object": shape_per_object},
            # up to the near-symmetries (model.data.shape_symmetry.near_symmetries): NaN for older records
            "near": {"mean": {"acc": float(np.mean(list(near_per_object.values()))) if np.isfinite(near).all()
                              else float("nan")}, "per_object": near_per_object},
        }
    return summary


def plot_recall(path: Path, results: list[TargetResult]) -> None:
    """``recall.png``: each rule's recall against the threshold, with its AUC."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for rule in RULES:
        chosen = np.array([r.errors[r.pick(rule)] for r in results])
        ax.plot(AUC_THRESHOLDS, recall_curve(chosen), label=f"{rule} (AUC {auc(chosen):.3f})")
    ax.axvline(ACC_THRESHOLD, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("threshold (× diameter)")
    ax.set_ylabel("recall (ADD / ADD-S)")
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_table(summary: dict) -> str:
    """The printed table of a summary: per rule ACC-0.1, AUC, the rank correlations and ACC-0.1 up
    to shape; then the timings, the second look, the modes and BOP19."""
    lines = [f"{'rule':<8} {'ACC-0.1':>8} {'AUC':>7} {'spearman':>9} {'kendall':>8} {'up to shape':>12} "
             f"{'up to near':>11}"]
    for rule, v in summary["rules"].items():
        lines.append(f"{rule:<8} {100 * v['mean']['acc']:>7.1f}% {v['mean']['auc']:>7.3f} "
                     f"{v['spearman']:>9.3f} {v['kendall']:>8.3f} {100 * v['shape']['mean']['acc']:>11.1f}% "
                     f"{100 * v['near']['mean']['acc']:>10.1f}%")
    lines.append(f"{summary['targets']} targets, {summary['seconds_per_target']:.2f} s per target "
                 f"({summary['seconds_per_image']:.2f} s per image)")
    if summary["second_look"]["share_of_targets"]:
        lines.append(f"second look on {100 * summary['second_look']['share_of_targets']:.1f}% of the targets, "
                     f"leaving out {100 * summary['second_look']['mean_dropped']:.1f}% of their clouds on average")
    if "modes" in summary:
        lines.append(format_modes(summary["modes"]))
    if "bop19" in summary:
        b = summary["bop19"]
        lines.append(f"BOP19 AR {b['ar']:.3f} (VSD {b['ar_vsd']:.3f}, MSSD {b['ar_mssd']:.3f}, "
                     f"MSPD {b['ar_mspd']:.3f}) of results.csv, {b['targets']} targets, {b['instances']} instances")
        lines.append("  AR per object: " + ", ".join(f"{o} {v['ar']:.3f}" for o, v in b["per_object"].items()))
    return "\n".join(lines)


def modes_into(path: Path, data: Path, results: list[TargetResult], rule: str,
               config: ModeConfig = ModeConfig()) -> dict:
    """Write ``modes.csv`` at ``path`` and ``sets.csv`` beside it, and return summary.json's
    ``modes`` (:mod:`model.evaluation.mode_recall`), with the estimator's tolerances ``config``."""
    ids = {r.obj_id for r in results}
    models = load_models(data / "models", sorted(ids))
    shapes = {k: ModeShape.of(m) for k, m in models.items()}
    write_modes_csv(path, results, shapes, rule, config)
    write_sets_csv(path.with_name("sets.csv"), results, shapes, rule, config)
    return mode_summary(results, shapes, without_near_symmetry(models, ids), rule, config)


def bop19_summary(data: Path, split: str, csv_path: Path, results: list[TargetResult], limited: bool) -> dict:
    """BOP19's scores of the results CSV (the pick of each target, scored by its ranking),
    for summary.json. The targets are the split's (:func:`model.evaluation.bop19.split_targets`);
    a run cut short by ``--limit`` is scored on the targets it estimated only, since the rest
    would count as misses."""
    split_data = bop19.Split(data, split)
    targets, source = bop19.split_targets(split_data)
    if limited:
        estimated = {(r.scene_id, r.im_id, r.obj_id) for r in results}
        targets = [t for t in targets if (t.scene_id, t.im_id, t.obj_id) in estimated]
        source += ", only those the run estimated (--limit)"
    scores = bop19.score(data, split, bop19.read_estimates(csv_path), targets)
    scores.targets_source = source
    return scores.as_dict()
