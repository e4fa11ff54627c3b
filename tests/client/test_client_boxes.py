"""The client's boxes (protocol revision 8): the Box and ObjectQuery checks, the messages they
become, the results' box and mask through JSON, and ``estimate --box``'s arguments."""
from __future__ import annotations

import json

import grpc
import numpy as np
import pytest

from client import Box, Frame, FrameResult, Intrinsics, ObjectQuery
from client.cli import build_parser
from client.convert import encode_mask, frame_result_from_proto, frame_to_proto, result_to_dict
from client.stubs import pose_estimator_pb2 as pb

K = Intrinsics(100.0, 100.0, 4.0, 3.0, 8, 6)


def test_a_box_is_whole_pixels_with_a_positive_size():
    assert Box.parse("3,-2,10,5") == Box(3, -2, 10, 5)  # the corner may lie outside the image
    assert Box(np.int64(1), 2, 3, 4) == Box(1, 2, 3, 4)  # from numpy (a BOP json read into arrays)
    for bad, words in [((0, 0, 0, 5), "> 0, got 0 × 5"), ((0, 0, 4, -3), "> 0, got 4 × -3"),
                       ((0.5, 0, 4, 4), "box x: expected a whole number"), ((0, 0, True, 4), "box width")]:
        with pytest.raises(ValueError, match=words):
            Box(*bad)
    for text in ("1,2,3", "1,2,3,4,5", "a,b,c,d", "1.5,2,3,4"):
        with pytest.raises(ValueError, match="box: expected"):
            Box.parse(text)


def test_a_query_takes_a_mask_or_a_box_and_never_both():
    mask = np.ones((6, 8), bool)
    with pytest.raises(ValueError, match="object 3: give mask or box, not both"):
        ObjectQuery(3, mask=mask, box=Box(0, 0, 2, 2))
    with pytest.raises(ValueError, match="object 3: give a mask or a box"):
        ObjectQuery(3)
    with pytest.raises(ValueError, match="expected a client.Box, got tuple"):
        ObjectQuery(3, box=(0, 0, 2, 2))
    assert ObjectQuery(3, mask).mask is mask  # positional, as before boxes


def test_queries_become_the_oneof_they_name():
    frame = Frame(np.zeros((6, 8), np.uint16), "mm", K,
                  [ObjectQuery(1, box=Box(-1, 2, 5, 3), return_mask=True), ObjectQuery(2, mask=np.ones((6, 8), bool))])
    by_box, by_mask = frame_to_proto(frame).objects
    assert by_box.WhichOneof("region") == "box" and by_box.return_mask
    assert (by_box.box.x, by_box.box.y, by_box.box.width, by_box.box.height) == (-1, 2, 5, 3)
    assert by_mask.WhichOneof("region") == "mask" and by_mask.mask.png and not by_mask.return_mask


def test_the_box_the_clip_and_the_mask_come_back_and_into_json():
    returned = np.zeros((6, 8), bool)
    returned[2:4, 1:5] = True
    msg = pb.EstimatePoseResponse(request_id="b", results=[
        pb.ObjectResult(object_id=1, box=pb.Box(x=0, y=2, width=4, height=3), box_clipped=True,
                        mask_png=encode_mask(returned).png,
                        hypotheses=[pb.Hypothesis(pose=pb.Pose(rotation=np.eye(3).ravel(), translation=[0, 0, 1]),
                                                  rank=1)]),
        pb.ObjectResult(object_id=2, status={"code": grpc.StatusCode.INVALID_ARGUMENT.value[0],
                                             "message": "objects[1]: set mask or box"}),
    ])
    result: FrameResult = frame_result_from_proto(msg)
    by_box, failed = result.objects
    assert by_box.box == Box(0, 2, 4, 3) and by_box.box_clipped
    assert by_box.mask.dtype == bool
    np.testing.assert_array_equal(by_box.mask, returned)
    assert failed.box is None and not failed.box_clipped and failed.mask is None
    doc = json.loads(json.dumps(result_to_dict(result)))
    first, second = doc["objects"]
    assert (first["box"], first["box_clipped"], first["mask_returned"]) == ([0, 2, 4, 3], True, True)
    assert (second["box"], second["box_clipped"], second["mask_returned"]) == (None, False, False)
    assert second["status"]["code"] == "INVALID_ARGUMENT"


ESTIMATE = ["estimate", "--depth", "d.png", "--intrinsics", "150,150,80,60"]


def test_estimate_takes_boxes_in_place_of_masks():
    # A negative corner goes with "=": argparse would read "-5,..." as an option.
    args = build_parser().parse_args([*ESTIMATE, "--box", "10,20,30,40", "--object", "1", "--box=-5,0,9,9",
                                      "--object", "2", "--return-mask", "a.png", "--return-mask", "b.png"])
    assert args.box == [Box(10, 20, 30, 40), Box(-5, 0, 9, 9)] and args.mask is None
    assert [str(p) for p in args.return_mask] == ["a.png", "b.png"]
    assert build_parser().parse_args([*ESTIMATE, "--mask", "m.png", "--object", "1"]).box is None


@pytest.mark.parametrize("extra, words", [
    (["--mask", "m.png", "--box", "1,2,3,4", "--object", "1"], "not allowed with"),
    (["--object", "1"], "one of the arguments --mask --box is required"),
    (["--box", "1,2,3", "--object", "1"], "expected 'x,y,width,height'"),
    (["--box", "1,2,0,4", "--object", "1"], "width and height must be > 0"),
])
def test_estimate_refuses_a_mask_and_a_box_together_and_bad_boxes(capsys, extra, words):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([*ESTIMATE, *extra])
    assert e.value.code == 2 and words in capsys.readouterr().err
