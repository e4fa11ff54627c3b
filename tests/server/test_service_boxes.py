"""Boxes on the wire (protocol revision 8), over a real socket: a box query is segmented by depth
and estimated like a mask; each bad box fails its own object with its code and field, while the
frame's other objects are answered and the server goes on."""
from __future__ import annotations

import logging

import grpc
import numpy as np
import pytest

from client import Box, Frame, InferenceParams, ObjectQuery
from client.convert import decode_mask_png, frame_to_proto, violations_from_status
from client.stubs import pose_estimator_pb2 as pb
from service_helpers import BOX, CYLINDER, INTRINSICS, frame_of, raw_stub, render, two_objects

WALL_MM = 500  # a wall behind the objects: every box takes some of it in
PARAMS = InferenceParams(seed=1)


def on_wall(depth_mm: np.ndarray) -> np.ndarray:
    out = depth_mm.copy()
    out[out == 0] = WALL_MM
    return out


def bounding_box(mask: np.ndarray, margin: int = 0) -> Box:
    """The box around ``mask (H, W)``'s pixels, grown by ``margin`` px on every side."""
    rows, cols = np.nonzero(mask)
    return Box(int(cols.min()) - margin, int(rows.min()) - margin, int(np.ptp(cols)) + 1 + 2 * margin,
               int(np.ptp(rows)) + 1 + 2 * margin)


def of_the_object(mask: np.ndarray, truth: np.ndarray, covered: float = 0.8) -> bool:
    """At least 95% of ``mask`` lies on the object's visible pixels ``truth``, and it covers at
    least ``covered`` of them."""
    on = int((mask & truth).sum())
    return on >= 0.95 * mask.sum() and on >= covered * truth.sum()


def inside(mask: np.ndarray, box: Box) -> bool:
    frame = np.zeros_like(mask)
    frame[box.y:box.y + box.height, box.x:box.x + box.width] = True
    return not (mask & ~frame).any()


def test_a_box_query_is_estimated_from_the_objects_pixels_and_returns_the_mask_it_used(server, client):
    view = render(server)
    depth = on_wall(view.depth_mm)
    box = bounding_box(view.mask, margin=4)
    by_box = client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, box=box, return_mask=True)],
                                   PARAMS)).objects[0]
    by_mask = client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, mask=view.mask, return_mask=True)],
                                    PARAMS)).objects[0]
    assert by_box.ok, by_box.message
    assert by_box.box == box and not by_box.box_clipped
    assert by_box.mask.shape == (120, 160) and by_box.mask.dtype == bool and inside(by_box.mask, box)
    # The wall inside the box is left out: the server estimates from the object's own pixels, as
    # from its mask, and gives the mask query's poses.
    np.testing.assert_array_equal(by_box.mask, by_mask.mask)
    assert by_box.scene_points == by_mask.scene_points == int(view.mask.sum())
    np.testing.assert_array_equal(by_box.best.t, by_mask.best.t)
    assert np.linalg.norm(by_box.best.t - view.t) < 0.03  # the object is a 6 × 4 × 3 cm box
    assert len(by_box.hypotheses) == server.config.default_particles
    # A mask query echoes no box, and without return_mask no mask comes back.
    assert by_mask.box is None and not by_mask.box_clipped
    plain = client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, box=box)], PARAMS)).objects[0]
    assert plain.ok and plain.mask is None


def test_the_returned_mask_travels_as_a_png_of_the_image(server):
    view = render(server)
    request = frame_to_proto(Frame(on_wall(view.depth_mm), "mm", INTRINSICS,
                                   [ObjectQuery(BOX, box=bounding_box(view.mask, 2), return_mask=True)], PARAMS))
    (result,) = raw_stub(server).EstimatePose(request, timeout=30).results
    assert result.mask_png.startswith(b"\x89PNG")
    np.testing.assert_array_equal(decode_mask_png(result.mask_png), view.mask)


def test_a_box_partly_outside_the_image_is_clipped_and_answered(server, client, caplog):
    view = render(server, shift=-0.13)  # near the image's left edge
    box = bounding_box(view.mask, margin=3)
    reaching = Box(box.x - 10, box.y, box.width + 10, box.height)
    assert reaching.x < 0 <= box.x
    with caplog.at_level(logging.INFO, logger="server.validation"):
        result = client.estimate(Frame(on_wall(view.depth_mm), "mm", INTRINSICS,
                                       [ObjectQuery(BOX, box=reaching, return_mask=True)], PARAMS, request_id="clip"))
    (obj,) = result.objects
    assert obj.ok, obj.message
    assert obj.box_clipped and obj.box == Box(0, box.y, box.x + box.width, box.height)
    assert inside(obj.mask, obj.box) and of_the_object(obj.mask, view.mask)
    (record,) = [r for r in caplog.records if r.getMessage() == "box clipped"]
    assert record.fields == {"request_id": "clip", "field": "objects[0].box",
                             "box": [reaching.x, box.y, reaching.width, box.height],
                             "clipped": [0, box.y, obj.box.width, box.height]}


@pytest.fixture(scope="module")
def pair(server):
    """The box and the cylinder side by side before the wall (uint16 mm) and their visible masks."""
    depth, masks = two_objects(server)
    return on_wall(depth), masks


def test_overlapping_boxes_each_get_their_own_pixels(server, client, pair):
    depth, masks = pair
    boxes = {k: bounding_box(masks[k], margin=6) for k in (BOX, CYLINDER)}
    first, second = boxes[BOX], boxes[CYLINDER]
    assert min(first.x + first.width, second.x + second.width) > max(first.x, second.x)  # they share columns
    result = client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(k, box=boxes[k], return_mask=True)
                                                             for k in (BOX, CYLINDER)], PARAMS))
    got = {o.object_id: o for o in result.objects}
    assert all(o.ok for o in got.values()), [o.message for o in got.values()]
    assert not (got[BOX].mask & got[CYLINDER].mask).any()
    for k in (BOX, CYLINDER):
        assert inside(got[k].mask, boxes[k]) and of_the_object(got[k].mask, masks[k], covered=0.5)


def test_a_box_leaves_out_the_pixels_another_querys_mask_claims(server, client, pair):
    depth, masks = pair
    # The box's box, grown to the right over the cylinder, whose mask the frame sends.
    tight = bounding_box(masks[BOX], margin=2)
    box = Box(tight.x, tight.y, tight.width + 10, tight.height)
    assert (masks[CYLINDER][box.y:box.y + box.height, box.x:box.x + box.width]).sum() > 50
    result = client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(CYLINDER, mask=masks[CYLINDER]),
                                                             ObjectQuery(BOX, box=box, return_mask=True)], PARAMS))
    cylinder, obj = result.objects
    assert cylinder.ok and obj.ok, obj.message
    assert not (obj.mask & masks[CYLINDER]).any() and of_the_object(obj.mask, masks[BOX])


def _set_box(**fields):
    """Sets fields of objects[1].box."""
    def change(request: pb.EstimatePoseRequest, masks: dict[int, np.ndarray]) -> None:
        for name, value in fields.items():
            setattr(request.objects[1].box, name, value)
    return change


def _box_at(box: Box):
    return _set_box(x=box.x, y=box.y, width=box.width, height=box.height)


def _no_region(request: pb.EstimatePoseRequest, masks) -> None:
    request.objects[1].ClearField("box")


def _hole_in_the_corner(request: pb.EstimatePoseRequest, masks) -> None:
    depth = np.frombuffer(request.depth.data, "<u2").reshape(120, 160).copy()
    depth[:20, :20] = 0
    request.depth.data = depth.tobytes()
    _box_at(Box(0, 0, 15, 15))(request, masks)


def _repeat_the_box(request: pb.EstimatePoseRequest, masks) -> None:
    again = pb.ObjectQuery(object_id=BOX, instance=1)
    again.box.CopyFrom(request.objects[1].box)
    again.box.x += 1  # IoU 40 / 42 = 0.95: not the same numbers, the same pixels
    request.objects.append(again)


def _on_the_claimed_cylinder(request: pb.EstimatePoseRequest, masks) -> None:
    _box_at(bounding_box(masks[CYLINDER]))(request, masks)


INVALID, PRECONDITION = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION
# (name, change to a valid frame of [the cylinder's mask, the box's box], the failing query, code,
# field, words of the message). objects[0] and the box query before a repeat are answered.
CASES = [
    ("negative width", _set_box(width=-3), 1, INVALID, "objects[1].box.width",
     "objects[1].box.width: must be > 0, got -3"),
    ("zero height", _set_box(height=0), 1, INVALID, "objects[1].box.height",
     "objects[1].box.height: must be > 0, got 0"),
    ("wholly right of the image", _set_box(x=160), 1, INVALID, "objects[1].box", "wholly outside the 160 × 120"),
    ("wholly above the image", _set_box(y=-200, height=150), 1, INVALID, "objects[1].box", "wholly outside"),
    ("neither mask nor box", _no_region, 1, INVALID, "objects[1]", "objects[1]: set mask or box"),
    ("no valid depth in the box", _hole_in_the_corner, 1, PRECONDITION, "objects[1].box",
     "found no pixel with valid depth"),
    ("a box on the wall alone", _box_at(Box(0, 0, 15, 15)), 1, PRECONDITION, "objects[1].box",
     "kept none of its 225 pixels with valid depth"),
    ("a box on pixels another query's mask claims", _on_the_claimed_cylinder, 1, PRECONDITION, "objects[1].box",
     "kept none of its"),
    ("a box of 3 × 3 pixels, which the cleaning drops", _box_at(Box(63, 58, 3, 3)), 1, PRECONDITION,
     "objects[1].box", "masked pixels with depth were dropped by the mask cleaning"),
    ("the same box twice", _repeat_the_box, 2, PRECONDITION, "objects[2].box",
     "objects[2].box: covers the same pixels as objects[1].box (IoU 0.9"),
]


@pytest.mark.parametrize("name, change, failing, code, field, words", CASES, ids=[c[0] for c in CASES])
def test_each_bad_box_fails_its_own_object_naming_the_field(server, client, pair, name, change, failing, code,
                                                            field, words):
    depth, masks = pair
    frame = Frame(depth, "mm", INTRINSICS, [ObjectQuery(CYLINDER, mask=masks[CYLINDER]),
                                            ObjectQuery(BOX, box=bounding_box(masks[BOX], 4))], PARAMS)
    request = frame_to_proto(frame)
    change(request, masks)
    response = raw_stub(server).EstimatePose(request, timeout=30)
    assert len(response.results) == len(request.objects)
    bad = response.results[failing]
    assert bad.status.code == code.value[0] and not bad.hypotheses
    assert [v.field for v in violations_from_status(bad.status)] == [field]
    assert words in bad.status.message and bad.status.message.startswith(field)
    for i, other in enumerate(response.results):
        if i != failing:
            assert other.status.code == 0 and other.hypotheses, other.status.message
    # The server goes on: the next frame is answered.
    assert client.estimate(frame_of(render(server))).objects[0].ok


def test_too_few_valid_depth_pixels_kept_of_a_box_fail_that_object(make_server, pair):
    depth, masks = pair
    # The cylinder shows fewer pixels than this server needs, the box more.
    assert masks[CYLINDER].sum() < 400 < masks[BOX].sum()
    server = make_server(min_scene_points=400)
    box = bounding_box(masks[CYLINDER], margin=3)
    frame = Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, mask=masks[BOX]), ObjectQuery(CYLINDER, box=box)],
                  PARAMS)
    by_mask, by_box = raw_stub(server).EstimatePose(frame_to_proto(frame), timeout=30).results
    assert by_mask.status.code == 0 and by_mask.hypotheses
    assert by_box.status.code == PRECONDITION.value[0] and not by_box.hypotheses
    assert [v.field for v in violations_from_status(by_box.status)] == ["objects[1].box"]
    kept = by_box.scene_points
    assert 0 < kept <= masks[CYLINDER].sum()
    # Every pixel of the box has depth (the object or the wall).
    assert by_box.status.message == (f"objects[1].box: {kept} of the {box.width * box.height} pixels with valid "
                                     f"depth in the box are kept as the object's; at least 400 are needed")
    assert by_box.box == pb.Box(x=box.x, y=box.y, width=box.width, height=box.height)


def test_a_query_with_both_mask_and_box_on_the_wire_is_read_as_the_last(server, pair):
    depth, masks = pair
    request = frame_to_proto(Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, mask=masks[BOX])], PARAMS))
    # A client that writes both fields of the oneof: the mask, then a box wholly outside the image.
    box = pb.ObjectQuery(box=pb.Box(x=160, y=0, width=5, height=5))
    query = pb.ObjectQuery.FromString(request.objects[0].SerializeToString() + box.SerializeToString())
    assert query.WhichOneof("region") == "box" and query.object_id == BOX
    request.objects[0].CopyFrom(query)
    (result,) = raw_stub(server).EstimatePose(request, timeout=30).results
    assert result.status.code == INVALID.value[0]
    assert [v.field for v in violations_from_status(result.status)] == ["objects[0].box"]


def test_a_frame_s_boxes_reach_the_estimator_with_what_they_may_hold_under_one_frame_key(server, client, pair,
                                                                                       monkeypatch):
    depth, masks = pair
    seen = []
    run = server.estimator.estimate_batch
    monkeypatch.setattr(server.estimator, "estimate_batch", lambda requests: seen.append(requests) or run(requests))
    boxes = {k: bounding_box(masks[k], margin=6) for k in (BOX, CYLINDER)}
    client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(BOX, box=boxes[BOX]),
                                                    ObjectQuery(CYLINDER, mask=masks[CYLINDER])], PARAMS))
    client.estimate(Frame(depth, "mm", INTRINSICS, [ObjectQuery(k, box=boxes[k]) for k in (BOX, CYLINDER)], PARAMS))
    (by_box, by_mask), both = seen[-2], seen[-1]
    assert by_mask.region is None
    # The box's candidates hold the cloud it was given, flagged as such: the second look chooses among them.
    assert by_box.region.first.sum() == len(by_box.scene_points) <= len(by_box.region.candidates)
    np.testing.assert_array_equal(by_box.region.candidates[by_box.region.first], by_box.scene_points)
    assert both[0].region.frame == both[1].region.frame != by_box.region.frame
