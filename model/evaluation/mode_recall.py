"""How well the modes (:mod:`model.inference.modes`) cover the truth: ``modes.csv`` and mode recall@k.

The modes of a target are found again from its saved particles (poses, fit residuals, depth
check, ranked by the run's rule), with the same function and tolerances as the engine's, so that
a resumed run and an old run's records are scored alike. Recall@k is the share of targets whose
true pose (ADD(-S) below 0.1 diameters) is within the first k modes' poses; the oracle is the
share with any right particle. A target whose first mode is wrong but whose truth lies in a mode
flagged indistinguishable from the first is one where the depth could not have told, and said so.

Set recall scores what a caller is told to act on: the first mode and every mode flagged
indistinguishable from it (:func:`first_set`), and where the shape has a free axis every turn of
those about it (every 10°: ``TargetResult.family_errors``). It is the share of targets whose truth
lies in that set, beside the set's mean size (a family counts as one); ``sets.csv`` holds each
target's set, a family as its poses every 10°, so that any BOP scorer can compute it.
"""
from __future__ import annotations

import csv
from dataclasses import asdict
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from model.data.objects import ObjectModel
from model.evaluation.pose_errors import ACC_THRESHOLD
from model.evaluation.records import MM, TargetResult, csv_row
from model.data.shape_symmetry import near_symmetries_or_none
from model.inference.modes import Mode, ModeConfig, ModeShape, find_modes

RECALL_AT = (1, 2, 3)
FAMILY_STEP_DEG = 10.0  # a free axis's family as poses every this many degrees


def target_modes(result: TargetResult, shape: ModeShape, rule: str,
                 config: ModeConfig = ModeConfig()) -> tuple[np.ndarray, list[Mode]]:
    """``(order (P,), modes)``: the particles best first by ``rule``, and their modes, whose
    members index ``order``. No modes for a failed target."""
    order = np.argsort(result.ranking_key(rule), kind="stable")
    if result.failed:
        return order, []
    violation = None if result.violation is None else result.violation[order]
    # Records from before the fit residual cannot tell modes apart: none is flagged.
    residual = np.full(len(order), np.nan) if result.residual is None else result.residual[order]
    return order, find_modes(result.R[order], result.t[order], residual, violation, shape, config)


def first_set(modes: list[Mode]) -> list[int]:
    """The indices in ``modes`` (best first) of the set a caller must act on: the first mode and
    every mode flagged indistinguishable from it, in rank order. Empty without modes.

    >>> from model.inference.modes import Mode
    >>> first_set([Mode((0, 3), (2,)), Mode((1,), ()), Mode((2,), (0,))])
    [0, 2]
    """
    return [0, *sorted(set(modes[0].indistinguishable_from) - {0})] if modes else []


def write_modes_csv(path: Path, results: list[TargetResult], shapes: dict[int, ModeShape], rule: str,
                    config: ModeConfig = ModeConfig()) -> None:
    """BOP results CSV with one row per mode, best first; ``score`` is 1 / (1 + the rule's key) of
    the mode's pose, falling with rank."""
    write_poses_csv(path, results, shapes, rule, config, lambda modes: range(len(modes)))


def write_sets_csv(path: Path, results: list[TargetResult], shapes: dict[int, ModeShape], rule: str,
                   config: ModeConfig = ModeConfig()) -> None:
    """BOP results CSV with one row per pose of each target's :func:`first_set`, in rank order,
    scored as ``modes.csv`` scores them; where the shape has a free axis, each mode's pose turned
    about it every :data:`FAMILY_STEP_DEG` (the mode's own pose first)."""
    write_poses_csv(path, results, shapes, rule, config, first_set, families=True)


def write_poses_csv(path: Path, results: list[TargetResult], shapes: dict[int, ModeShape], rule: str,
                    config: ModeConfig, pick: Callable[[list[Mode]], Iterable[int]], families: bool = False) -> None:
    """BOP results CSV of the modes ``pick`` chooses of each target's (their indices, best
    first): a row per mode, the pose of its best particle, scored as results.csv scores it, and
    with ``families`` a row per turn of it about the shape's free axis."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scene_id", "im_id", "obj_id", "score", "R", "t", "time"])
        for r in results:
            shape = shapes[r.obj_id]
            turns = (shape.free_axis.turns(FAMILY_STEP_DEG) if families and shape.free_axis is not None
                     else np.eye(4)[None])
            order, modes = target_modes(r, shape, rule, config)
            key = r.ranking_key(rule) * (MM if rule == "latent" else 1.0)  # as results.csv scores it
            for j in pick(modes):
                i = order[modes[j].members[0]]
                for T in turns:
                    w.writerow(csv_row(r, i, float(key[i]), T))


def without_near_symmetry(models: dict[int, ObjectModel], obj_ids: set[int]) -> set[int]:
    """The objects among ``obj_ids`` neither declared symmetric nor with a near-symmetry of their
    shape (:func:`~model.data.shape_symmetry.near_symmetries`)."""
    return {o for o in obj_ids if not models[o].symmetric and near_symmetries_or_none(models[o]).count == 0}


def mode_summary(results: list[TargetResult], shapes: dict[int, ModeShape], plain: set[int], rule: str,
                 config: ModeConfig = ModeConfig()) -> dict:
    """summary.json's ``modes``: recall@1-3 and the oracle over targets, the mean count of modes,
    set recall (:func:`first_set`) pooled over targets, averaged over objects and per object, with
    the sets' mean size,
    how often a wrong first mode has the truth in a mode indistinguishable from it, and for the
    objects in ``plain`` (no near-symmetry) the share of targets whose first mode, and whose every
    mode, lists no indistinguishable mode."""
    hits = {k: [] for k in RECALL_AT}
    oracle, counts, first_wrong, told, first_empty, all_empty = [], [], 0, 0, [], []
    sets: dict[int, list[tuple[bool, int]]] = {}  # object -> (truth in the set, set size) per target
    for r in results:
        order, modes = target_modes(r, shapes[r.obj_id], rule, config)
        right = [bool(r.errors[order[m.members[0]]] < ACC_THRESHOLD) for m in modes]
        in_family = [r.right(order[m.members[0]], ACC_THRESHOLD) for m in modes]  # or a turn about a free axis
        for k in RECALL_AT:
            hits[k].append(any(right[:k]))
        members = first_set(modes)
        sets.setdefault(r.obj_id, []).append((any(in_family[j] for j in members), len(members)))
        oracle.append(bool((r.errors < ACC_THRESHOLD).any()))
        counts.append(len(modes))
        if modes and not right[0]:
            first_wrong += 1
            told += any(right[j] for j in modes[0].indistinguishable_from)
        if modes and r.obj_id in plain:
            first_empty.append(not modes[0].indistinguishable_from)
            all_empty.append(not any(m.indistinguishable_from for m in modes))
    n = len(results)
    return {
        "targets": n,
        **{f"recall@{k}": float(np.mean(v)) for k, v in hits.items()},
        "oracle": float(np.mean(oracle)),
        "mean_modes": float(np.mean(counts)),
        "set_recall": float(np.mean([hit for rows in sets.values() for hit, _ in rows])),
        "mean_set_size": float(np.mean([size for rows in sets.values() for _, size in rows])),
        "set_recall_mean_over_objects": float(np.mean([np.mean([hit for hit, _ in rows]) for rows in sets.values()])),
        "set_per_object": {str(o): {"targets": len(rows), "set_recall": float(np.mean([hit for hit, _ in rows])),
                                    "mean_set_size": float(np.mean([size for _, size in rows]))}
                           for o, rows in sorted(sets.items())},
        "first_wrong": first_wrong,
        "truth_indistinguishable_from_first": told,
        "truth_indistinguishable_share_of_first_wrong": told / first_wrong if first_wrong else float("nan"),
        "no_near_symmetry": {"objects": sorted(plain), "targets": len(first_empty),
                             "first_mode_empty": float(np.mean(first_empty)) if first_empty else float("nan"),
                             "every_mode_empty": float(np.mean(all_empty)) if all_empty else float("nan")},
        "config": asdict(config),
    }


def format_modes(summary: dict) -> str:
    """One line of the printed table."""
    plain = summary["no_near_symmetry"]
    return (f"modes: recall@1 {100 * summary['recall@1']:.1f}%, @2 {100 * summary['recall@2']:.1f}%, "
            f"@3 {100 * summary['recall@3']:.1f}% (oracle {100 * summary['oracle']:.1f}%), "
            f"{summary['mean_modes']:.1f} a target; set recall {100 * summary['set_recall']:.1f}% "
            f"({summary['mean_set_size']:.2f} modes a set); the truth indistinguishable from a wrong first mode in "
            f"{summary['truth_indistinguishable_from_first']} of {summary['first_wrong']}; objects without a "
            f"near-symmetry: first mode alone in {100 * plain['first_mode_empty']:.1f}% of {plain['targets']}")
