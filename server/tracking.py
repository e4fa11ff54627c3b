"""Streaming as tracking: warm-start the diffusion from the previous frame's pose (GenPose).

A full search starts every particle from the prior at ``t = 1`` and runs the whole schedule.
A warm start (:class:`model.engine.WarmStart` on the request) instead draws the particles from
the forward-noised distribution around a given pose at a smaller time ``t_start`` (``model.diffusion.perturb``) and runs the schedule from
``t_start`` down to ``t_min`` with fewer steps: the noise level then matches how far the object
can have moved since the last frame, not how far it can be anywhere in the scene.

When the warm start's best score norm exceeds ``lost_score_ratio`` times the score norm that the
track's last full search reached, the track counts as lost and the caller runs a full search.

A track follows the first mode (:mod:`model.modes`) and keeps the modes the depth could not tell
from it alive: the next warm start puts particles around each of them as well, so that a frame
that does tell them apart can switch. A frame whose image size or intrinsics differ from the
track's drops every track of the stream: the poses were in another camera's frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.engine import EstimationResult


@dataclass
class Track:
    """One tracked object of a stream: its last selected pose, the score-rule key (by default
    the denoising error) its last full search reached (the yardstick of :func:`is_lost`), the
    poses of the modes indistinguishable from the selected one, and the camera it was seen by
    (:func:`camera_of`)."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    reference_score: float
    others: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # ((3, 3), (3,)) each, best-ranked first
    camera: tuple = ()

    @classmethod
    def of(cls, result: EstimationResult, reference_score: float, camera: tuple) -> "Track":
        """The track a frame's result leaves: its best pose and the modes indistinguishable from
        its first mode (all of them, whatever the request's max_modes returned)."""
        best = result.best
        return cls(best.R, best.t, reference_score, tuple((h.R, h.t) for h in result.twins), camera)


def restart_on_camera_change(tracks: dict[tuple[int, int], Track], camera: tuple) -> set[tuple[int, int]]:
    """Drop every track of a stream seen through another camera than ``camera`` (its poses are in
    that camera's frame; intrinsics compare exactly, as a client sends the same numbers for one
    camera). ``-> the keys of the tracks dropped``, all of them or none."""
    if not any(track.camera != camera for track in tracks.values()):
        return set()
    dropped = set(tracks)
    tracks.clear()
    return dropped


def camera_of(intrinsics) -> tuple:
    """What must stay the same for a track to go on: a frame's ``CameraIntrinsics`` message as
    ``(fx, fy, cx, cy, width, height)``."""
    i = intrinsics
    return (i.fx, i.fy, i.cx, i.cy, i.width, i.height)


def is_lost(result: EstimationResult, track: Track, lost_score_ratio: float) -> bool:
    return result.best.score_key > lost_score_ratio * track.reference_score
