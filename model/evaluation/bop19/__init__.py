"""BOP19 pose scores: VSD, MSSD and MSPD errors, their recalls and the average recall AR.

The definitions are the BOP leaderboard's (Hodaň et al., ECCVW 2020; bop_toolkit's
``eval_bop19_pose.py``; docs/evaluation.md, BOP19 scores); the code is this project's own.
Lengths are in millimetres, as in BOP's files; poses map model to camera, x_cam = R x + t.

- **VSD** (visible surface discrepancy, δ = 15 mm, τ ∈ {0.05, …, 0.50} × diameter): the
  fraction of the visible surface of the estimate and the ground truth (masks from the test
  depth, "bop19" rule) where the two rendered *distances* (along the ray, not z) differ by
  τ or more, or only one of them is visible.
- **MSSD**: the largest distance between a model vertex at the estimate and the same vertex at
  the ground truth turned by the object's symmetry, minimised over its symmetries.
- **MSPD**: the same in pixels, after projection by K, × 640 / image width.
- **Recall** at a threshold: estimates taken per image and object in decreasing score, each
  matched to the not-yet-matched valid ground-truth instance it has the smallest error to, if
  that error is below the threshold; the matched valid instances over all valid instances of
  the dataset. AR_VSD averages 100 (τ, θ) pairs, AR_MSSD and AR_MSPD 10 thresholds each;
  **AR** is their mean.

Only targets (``test_targets_bop19.json``: scene, image, object, ``inst_count``) are scored: per
target the ``inst_count`` estimates of the highest score, against the ``inst_count`` most visible
ground-truth instances of the object (``visib_fract`` of ``scene_gt_info.json``, or measured here
as bop_toolkit's ``calc_gt_info`` does where that file is missing).

The package: the three errors (``errors``), the symmetries they are minimised over
(``symmetry``), the ground truth of a split as scoring reads it (``split``) and the recalls and AR
of a results CSV (``recall``).
"""
from model.evaluation.bop19.errors import (
    MSPD_WIDTH, VSD_DELTA, VSD_TAUS, mspd, mssd, project, projections_overlap, ray_lengths, visible, vsd,
)
from model.evaluation.bop19.recall import (
    MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_THRESHOLDS, Estimate, Scores, greedy_match, read_estimates, score,
)
from model.evaluation.bop19.split import (
    MIN_TARGET_VISIB, TARGETS_FILE, Model, Split, SplitImage, Target, load_model, models_folder, read_depth_mm,
    read_targets, split_targets, visib_fractions,
)
from model.evaluation.bop19.symmetry import SYMMETRY_STEP, continuous_symmetry, discrete_symmetry, symmetries

__all__ = [
    "MIN_TARGET_VISIB", "MSPD_THRESHOLDS", "MSPD_WIDTH", "MSSD_THRESHOLDS", "SYMMETRY_STEP", "TARGETS_FILE",
    "VSD_DELTA", "VSD_TAUS", "VSD_THRESHOLDS", "Estimate", "Model", "Scores", "Split", "SplitImage", "Target",
    "continuous_symmetry", "discrete_symmetry", "greedy_match", "load_model", "models_folder", "mspd", "mssd",
    "project", "projections_overlap", "ray_lengths", "read_depth_mm", "read_estimates", "read_targets", "score",
    "split_targets", "symmetries", "visib_fractions", "visible", "vsd",
]
