"""Streaming as tracking: warm-start the diffusion from the previous frame's pose (GenPose).

A full search starts every particle from the prior at ``t = 1`` and runs the whole schedule.
A warm start (:class:`model.inference.types.WarmStart` on the request) instead draws the particles
from the forward-noised distribution around a given pose at a smaller time ``t_start``
(:func:`model.inference.sampler.warm_particles`) and runs the schedule from ``t_start`` down to
``t_min`` with fewer steps: the noise level then matches how far the object can have moved since
the last frame, not how far it can be anywhere in the scene.

The track counts as lost, and the caller runs a full search, when the warm start's best pose fits
the depth worse than ``lost_fit_ratio`` times the pose of the track's last full search did (their
fit residuals on each frame's whole cloud, :attr:`EstimationResult.whole_cloud_fit`: a second
look's own residuals leave out the points it dropped), or its score-rule key (by default the denoising error)
exceeds ``lost_score_ratio`` times that search's (off by default). The fit is the steadier of the
two: at a ratio of 3 the score flagged 14 of the 247 warm starts of the real dev videos, 10 of them
right already, while a pose that slipped fits the depth worse (docs/history/2026-12-21.md,
"Tracking at frame rate").

A track follows the first mode (:mod:`model.inference.modes`) and keeps the modes the depth could
not tell from it alive, however many modes the response kept: the next warm start puts particles
around each of them as well, so that a frame that does tell them apart can switch. A frame whose
image size or intrinsics differ from the track's drops every track of the stream: the poses were
in another camera's frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.pointcloud import CameraIntrinsics
from model.inference.types import EstimationResult


@dataclass
class Track:
    """One tracked object of a stream: its last selected pose, what its last full search reached
    (the yardsticks of :func:`is_lost`: the best pose's score-rule key and whole-cloud fit), the
    poses of the modes indistinguishable from the selected one, and the camera it was seen by."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    reference_score: float
    reference_fit: float  # metres
    others: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # ((3, 3), (3,)) each, best-ranked first
    camera: CameraIntrinsics | None = None

    @classmethod
    def of(cls, result: EstimationResult, camera: CameraIntrinsics, continued: "Track | None" = None) -> "Track":
        """The track a frame's ``result`` leaves: its best pose and the modes indistinguishable from
        its first mode (from every mode of the result, whatever the request's max_modes returned).
        The yardsticks are those of the track a warm start ``continued``, or ``result``'s own where
        it was a full search (``continued`` None)."""
        best = result.best
        score, fit = ((best.score_key, result.whole_cloud_fit) if continued is None
                      else (continued.reference_score, continued.reference_fit))
        twins = [result.modes[j].hypothesis for j in result.modes[0].indistinguishable_from]
        return cls(best.R, best.t, score, fit, tuple((h.R, h.t) for h in twins), camera)


def restart_on_camera_change(tracks: dict[tuple[int, int], Track], camera: CameraIntrinsics) -> set[tuple[int, int]]:
    """Drop every track of a stream seen through another camera than ``camera`` (its poses are in
    that camera's frame; intrinsics compare exactly, as a client sends the same numbers for one
    camera). ``-> the keys of the tracks dropped``, all of them or none."""
    if not any(track.camera != camera for track in tracks.values()):
        return set()
    dropped = set(tracks)
    tracks.clear()
    return dropped


def is_lost(result: EstimationResult, track: Track, lost_score_ratio: float, lost_fit_ratio: float) -> bool:
    """Whether a warm start's ``result`` lost the track (module docstring)."""
    return (result.whole_cloud_fit > lost_fit_ratio * track.reference_fit
            or result.best.score_key > lost_score_ratio * track.reference_score)
