"""Protocol revision 7 in the client: modes' free axes and left-out counts, objects'
near-symmetries, from hand-built messages (a revision-7 server's and an older one's) to the typed
values and their JSON, and the free axis's family of poses."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from client.convert import (
    PROTOCOL_REVISION,
    object_info_from_proto,
    object_info_to_dict,
    object_result_from_proto,
    result_to_dict,
    server_info_from_proto,
)
from client.stubs import pose_estimator_pb2 as pb
from client.types import Axis, FrameResult, InferenceParams, Mode, Timing

# A quarter turn about z: x -> y, y -> -x.
RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# Some pose: a third of a turn about (1, 1, 1), 40 cm in front of the camera.
R_POSE = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
T_POSE = np.array([0.05, -0.02, 0.4])


def _pose(R: np.ndarray, t) -> pb.Pose:
    return pb.Pose(rotation=np.asarray(R).reshape(9).tolist(), translation=list(t))


def _mode(rank: int, **fields) -> pb.Mode:
    return pb.Mode(pose=_pose(R_POSE, T_POSE + [0.001 * rank, 0, 0]), rank=rank, rank_key=0.1 * rank,
                   hypothesis_rank=rank, support=10 - rank, fit_residual=0.002 + 0.0001 * rank, **fields)


def _frame(obj) -> FrameResult:
    return FrameResult("r", [obj], Timing(0, 0, 0, 0, 1, 1), InferenceParams())


def test_a_revision_7_mode_keeps_its_free_axis_and_what_max_modes_left_out():
    msg = pb.ObjectResult(object_id=2, modes=[
        _mode(1, indistinguishable_from=[3], free_axis=pb.Axis(direction=[0, 0, 1], point=[0.01, 0.0, 0.02]),
              indistinguishable_left_out=2),
        _mode(2),
        _mode(3, indistinguishable_from=[1]),
    ])
    obj = object_result_from_proto(msg)
    first = obj.modes[0]
    np.testing.assert_array_equal(first.free_axis.direction, [0, 0, 1])
    np.testing.assert_array_equal(first.free_axis.point, [0.01, 0.0, 0.02])
    assert first.indistinguishable_left_out == 2 and first.indistinguishable_from == (3,)
    assert obj.modes[1].free_axis is None and obj.modes[1].indistinguishable_left_out == 0
    assert [m.rank for m in obj.first_set] == [1, 3]

    modes = json.loads(json.dumps(result_to_dict(_frame(obj))))["objects"][0]["modes"]
    assert modes[0]["free_axis"] == {"direction": [0.0, 0.0, 1.0], "point": [0.01, 0.0, 0.02]}
    assert modes[0]["indistinguishable_left_out"] == 2
    assert modes[1]["free_axis"] is None and modes[1]["indistinguishable_left_out"] == 0


def test_a_mode_from_a_server_before_revision_7_has_no_free_axis():
    obj = object_result_from_proto(pb.ObjectResult(object_id=2, modes=[_mode(1, indistinguishable_from=[2]), _mode(2)]))
    assert obj.modes[0].free_axis is None and obj.modes[0].indistinguishable_left_out == 0
    assert [m.rank for m in obj.first_set] == [1, 2]
    mode = result_to_dict(_frame(obj))["objects"][0]["modes"][0]
    assert mode["free_axis"] is None and mode["indistinguishable_left_out"] == 0


def test_an_axis_with_the_wrong_count_of_numbers_is_refused():
    with pytest.raises(ValueError, match="3 direction and 3 point"):
        object_result_from_proto(pb.ObjectResult(modes=[_mode(1, free_axis=pb.Axis(direction=[0, 1], point=[0] * 3))]))


def test_an_objects_near_symmetries_convert_to_turns_and_json():
    half_turn_x = np.diag([1.0, -1.0, -1.0])
    msg = pb.ObjectInfo(object_id=1, name="box", diameter=0.08, bbox_min=[-0.03, -0.02, -0.015],
                        bbox_size=[0.06, 0.04, 0.03], cloud_points=12,
                        near_symmetries=pb.NearSymmetries(
                            turns=[_pose(half_turn_x, [0.0, 0.0, 0.001]), _pose(RZ90, [0.002, 0.0, 0.0])],
                            displacement=[0.0004, 0.0009], tolerance=0.001,
                            free_axis=pb.Axis(direction=[0, 0, 1], point=[0, 0, 0]), free_axis_displacement=0.0007))
    near = object_info_from_proto(msg).near_symmetries
    assert near.turns.shape == (2, 4, 4)
    np.testing.assert_array_equal(near.turns[0][:3, :3], half_turn_x)
    np.testing.assert_array_equal(near.turns[0][:3, 3], [0.0, 0.0, 0.001])
    np.testing.assert_array_equal(near.turns[1][3], [0, 0, 0, 1])
    assert near.displacement == (0.0004, 0.0009) and near.tolerance == 0.001
    np.testing.assert_array_equal(near.free_axis.direction, [0, 0, 1])
    assert near.free_axis_displacement == 0.0007

    doc = json.loads(json.dumps(object_info_to_dict(object_info_from_proto(msg))))
    assert doc["name"] == "box" and doc["cloud_points"] == 12 and doc["bbox_size"] == [0.06, 0.04, 0.03]
    turns = doc["near_symmetries"]["turns"]
    assert len(turns) == 2 and all(len(T) == 4 and all(len(row) == 4 for row in T) for T in turns)
    assert turns[1][0] == [0.0, -1.0, 0.0, 0.002] and turns[1][3] == [0.0, 0.0, 0.0, 1.0]
    assert doc["near_symmetries"]["free_axis"] == {"direction": [0.0, 0.0, 1.0], "point": [0.0, 0.0, 0.0]}
    assert doc["near_symmetries"]["free_axis_displacement"] == 0.0007


def test_near_symmetries_without_a_free_axis_have_no_axis_displacement():
    near = object_info_from_proto(pb.ObjectInfo(near_symmetries=pb.NearSymmetries(tolerance=0.001))).near_symmetries
    assert near.turns.shape == (0, 4, 4) and near.displacement == ()
    assert near.free_axis is None and near.free_axis_displacement is None


def test_objects_and_tolerances_from_a_server_before_revision_7():
    info = object_info_from_proto(pb.ObjectInfo(object_id=1, name="box", bbox_min=[0, 0, 0], bbox_size=[1, 1, 1]))
    assert info.near_symmetries is None and object_info_to_dict(info)["near_symmetries"] is None
    old = server_info_from_proto(pb.ServerInfo(protocol_revision=6, mode_tolerances=pb.ModeTolerances(residual=0.1)))
    assert old.mode_tolerances.near_symmetric_only is False
    tolerances = pb.ModeTolerances(residual=0.1, near_symmetric_only=True)
    new = server_info_from_proto(pb.ServerInfo(protocol_revision=7, mode_tolerances=tolerances))
    assert new.mode_tolerances.near_symmetric_only is True
    assert PROTOCOL_REVISION >= 7


def test_a_turn_about_an_axis_off_the_origin_keeps_the_axis_in_place():
    p = np.array([0.1, 0.2, -0.05])
    T = Axis(np.array([0.0, 0.0, 2.0]), p).turn(math.pi / 2)  # not unit: the direction is normalised
    np.testing.assert_allclose(T[:3, :3], RZ90, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ p + T[:3, 3], p, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ (p + [0.01, 0, 0]) + T[:3, 3], p + [0, 0.01, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ (p + [0, 0, 0.3]) + T[:3, 3], p + [0, 0, 0.3], atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_a_modes_family_is_its_pose_composed_with_each_turn_about_the_axis():
    p = np.array([0.02, -0.01, 0.0])
    mode = Mode(R_POSE, T_POSE, 1, 0.1, 1, 5, 0.002, None, free_axis=Axis(np.array([0.0, 0.0, 1.0]), p))
    family = mode.family(step_deg=90.0)
    assert len(family) == 4 and len(mode.family()) == 36
    np.testing.assert_allclose(family[0][0], R_POSE, atol=1e-12)
    np.testing.assert_allclose(family[0][1], T_POSE, atol=1e-12)
    # H·T for T the quarter turn about z through p: R = R_H Rz, t = R_H (p - Rz p) + t_H.
    np.testing.assert_allclose(family[1][0], R_POSE @ RZ90, atol=1e-12)
    np.testing.assert_allclose(family[1][1], R_POSE @ (p - RZ90 @ p) + T_POSE, atol=1e-12)
    np.testing.assert_allclose(family[2][0], R_POSE @ RZ90 @ RZ90, atol=1e-12)
    for R, t in family:  # every pose of the family puts the axis's point where the mode's pose does
        np.testing.assert_allclose(R @ p + t, R_POSE @ p + T_POSE, atol=1e-12)


def test_a_mode_without_a_free_axis_is_its_own_family():
    mode = Mode(R_POSE, T_POSE, 1, 0.1, 1, 5, 0.002, None)
    ((R, t),) = mode.family()
    np.testing.assert_array_equal(R, R_POSE)
    np.testing.assert_array_equal(t, T_POSE)
    with pytest.raises(ValueError, match="step_deg"):
        mode.family(step_deg=0)
