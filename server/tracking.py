"""Streaming as tracking: warm-start the diffusion from the previous frame's pose (GenPose).

A full search starts every particle from the prior at ``t = 1`` and runs the whole schedule.
A warm start (:class:`model.engine.WarmStart` on the request) instead draws the particles from
the forward-noised distribution around a given pose at a smaller time ``t_start`` (``model.diffusion.perturb``) and runs the schedule from
``t_start`` down to ``t_min`` with fewer steps: the noise level then matches how far the object
can have moved since the last frame, not how far it can be anywhere in the scene.

When the warm start's best score norm exceeds ``lost_score_ratio`` times the score norm that the
track's last full search reached, the track counts as lost and the caller runs a full search.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.engine import EstimationResult


@dataclass
class Track:
    """One tracked object of a stream: its last selected pose, and the score-rule key (by default
    the denoising error) its last full search reached: the yardstick of :func:`is_lost`."""

    R: np.ndarray
    t: np.ndarray
    reference_score: float


def is_lost(result: EstimationResult, track: Track, lost_score_ratio: float) -> bool:
    return result.best.score_key > lost_score_ratio * track.reference_score
