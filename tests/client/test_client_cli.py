"""``particlepose-client``: estimate from files to JSON and an overlay, stream a BOP scene to a
BOP CSV, and the information commands."""
from __future__ import annotations

import argparse
import csv
import json

import numpy as np
import pytest
from PIL import Image

from client import Hypothesis, ObjectInfo
from client.bop import read_scene
from client.cli import main, modes_text
from client.convert import object_result_from_proto
from client.stubs import pose_estimator_pb2 as pb
from client.overlay import draw_overlay
from model.data import generate
from service_helpers import BOX, INTRINSICS, box_pose, render


def test_estimate_writes_json_and_an_overlay(server, tmp_path, capsys):
    view = render(server)
    Image.fromarray(view.depth_mm).save(tmp_path / "depth.png")
    Image.fromarray(view.mask.astype(np.uint8) * 255).save(tmp_path / "mask.png")
    code = main(["--target", f"127.0.0.1:{server.port}", "estimate", "--depth", str(tmp_path / "depth.png"),
                 "--mask", str(tmp_path / "mask.png"), "--object", str(BOX), "--intrinsics", "150,150,80,60",
                 "--output", str(tmp_path / "out.json"), "--overlay", str(tmp_path / "overlay.png"),
                 "--particles", "5", "--steps", "3", "--seed", "4", "--request-id", "cli", "--modes", "2"])
    assert code == 0
    doc = json.loads((tmp_path / "out.json").read_text())
    assert doc["request_id"] == "cli" and doc["params"]["seed"] == 4
    (obj,) = doc["objects"]
    assert obj["object_id"] == BOX and obj["status"]["code"] == "OK"
    assert [h["rank"] for h in obj["hypotheses"]] == [1, 2, 3, 4, 5]
    assert obj["selected"] == obj["hypotheses"][0] and len(obj["selected"]["R"]) == 9
    assert 1 <= len(obj["modes"]) <= 2 and doc["params"]["max_modes"] == 2
    assert obj["modes"][0]["R"] == obj["selected"]["R"] and obj["modes"][0]["rank"] == 1
    overlay = Image.open(tmp_path / "overlay.png")
    assert overlay.size == (160, 120) and overlay.mode == "RGB"


def test_estimate_show_modes_prints_the_first_set_and_still_writes_the_json(server, tmp_path, capsys):
    view = render(server)
    Image.fromarray(view.depth_mm).save(tmp_path / "depth.png")
    Image.fromarray(view.mask.astype(np.uint8) * 255).save(tmp_path / "mask.png")
    args = ["--target", f"127.0.0.1:{server.port}", "estimate", "--depth", str(tmp_path / "depth.png"),
            "--mask", str(tmp_path / "mask.png"), "--object", str(BOX), "--intrinsics", "150,150,80,60",
            "--particles", "5", "--steps", "3", "--seed", "4", "--show-modes"]
    assert main([*args, "--output", str(tmp_path / "out.json")]) == 0
    lines = capsys.readouterr().out.splitlines()
    (obj,) = json.loads((tmp_path / "out.json").read_text())["objects"]
    chosen = [1, *obj["modes"][0]["indistinguishable_from"]]
    assert lines[0].startswith(f"object {BOX} instance 0: act on ")
    assert [int(line.split()[1].rstrip(":")) for line in lines if line.startswith("  mode ")] == chosen
    first = obj["modes"][0]
    assert f"support {first['support']}, fit residual {first['fit_residual'] * 1000:.2f} mm" in lines[1]
    assert main(args) == 0  # without --output, the text alone
    assert capsys.readouterr().out.splitlines() == lines


def test_estimate_from_a_box_writes_the_mask_the_server_used(server, tmp_path, capsys):
    view = render(server)
    depth = view.depth_mm.copy()
    depth[depth == 0] = 500  # a wall behind the object, which the box takes in
    Image.fromarray(depth).save(tmp_path / "depth.png")
    rows, cols = np.nonzero(view.mask)
    x, y, w, h = int(cols.min()) - 3, int(rows.min()) - 3, int(np.ptp(cols)) + 7, int(np.ptp(rows)) + 7
    code = main(["--target", f"127.0.0.1:{server.port}", "estimate", "--depth", str(tmp_path / "depth.png"),
                 f"--box={x},{y},{w},{h}", "--object", str(BOX), "--intrinsics", "150,150,80,60",
                 "--return-mask", str(tmp_path / "used.png"), "--seed", "2"])
    assert code == 0
    (obj,) = json.loads(capsys.readouterr().out)["objects"]
    assert obj["status"]["code"] == "OK" and obj["box"] == [x, y, w, h]
    assert obj["box_clipped"] is False and obj["mask_returned"] is True
    used = np.asarray(Image.open(tmp_path / "used.png")) != 0
    assert used.shape == (120, 160) and used.sum() == obj["scene_points"] > 0
    assert not used[:y].any() and not used[y + h:].any() and not used[:, :x].any() and not used[:, x + w:].any()
    assert (used & view.mask).sum() >= 0.95 * used.sum()  # the object's pixels, not the wall's


def test_estimate_says_which_returned_mask_it_could_not_write(server, tmp_path, capsys):
    Image.fromarray(np.full((120, 160), 500, np.uint16)).save(tmp_path / "depth.png")
    code = main(["--target", f"127.0.0.1:{server.port}", "estimate", "--depth", str(tmp_path / "depth.png"),
                 "--box", "170,0,5,5", "--object", str(BOX), "--intrinsics", "150,150,80,60",
                 "--return-mask", str(tmp_path / "used.png")])
    assert code == 3 and not (tmp_path / "used.png").exists()
    err = capsys.readouterr().err
    assert f"object {BOX} instance 0: no mask came back (INVALID_ARGUMENT)" in err
    with pytest.raises(SystemExit, match="one --return-mask per --object"):
        main(["--target", f"127.0.0.1:{server.port}", "estimate", "--depth", str(tmp_path / "depth.png"),
              "--box", "0,0,5,5", "--object", str(BOX), "--object", str(BOX), "--box", "5,5,5,5",
              "--intrinsics", "150,150,80,60", "--return-mask", str(tmp_path / "used.png")])


def _pose(t: list[float]) -> pb.Pose:
    return pb.Pose(rotation=[1, 0, 0, 0, 1, 0, 0, 0, 1], translation=t)


def test_show_modes_lists_the_first_set_its_free_axis_and_what_max_modes_left_out():
    msg = pb.ObjectResult(object_id=2, instance=1, modes=[
        pb.Mode(pose=_pose([0.01, 0.0, 0.4]), rank=1, support=7, fit_residual=0.0012, indistinguishable_from=[3],
                free_axis=pb.Axis(direction=[0, 0, 1], point=[0.0, 0.005, 0.0]), indistinguishable_left_out=2),
        pb.Mode(pose=_pose([0.2, 0.0, 0.4]), rank=2, support=2, fit_residual=0.009),
        pb.Mode(pose=_pose([0.01, 0.0, 0.41]), rank=3, support=1, fit_residual=0.00125, indistinguishable_from=[1]),
    ])
    assert modes_text(object_result_from_proto(msg)) == [
        "object 2 instance 1: act on 2 of 3 modes, which the depth cannot tell apart",
        "  mode 1: support 7, fit residual 1.20 mm, t = [10.0 0.0 400.0] mm, "
        "R = [+1.0000 +0.0000 +0.0000; +0.0000 +1.0000 +0.0000; +0.0000 +0.0000 +1.0000]",
        "    every turn about the axis along [+0.000 +0.000 +1.000] through [0.0 5.0 0.0] mm (object frame) "
        "fits as well",
        "  mode 3: support 1, fit residual 1.25 mm, t = [10.0 0.0 410.0] mm, "
        "R = [+1.0000 +0.0000 +0.0000; +0.0000 +1.0000 +0.0000; +0.0000 +0.0000 +1.0000]",
        "  2 more indistinguishable modes left out by max_modes",
    ]
    msg.modes[0].ClearField("indistinguishable_from")
    msg.modes[0].ClearField("free_axis")
    msg.modes[0].indistinguishable_left_out = 1
    lines = modes_text(object_result_from_proto(msg))
    assert lines[0] == "object 2 instance 1: act on mode 1 of 3"
    assert len(lines) == 3 and lines[2] == "  1 more indistinguishable mode left out by max_modes"


def test_show_modes_says_why_an_object_has_none():
    failed = pb.ObjectResult(object_id=9, status={"code": 5, "message": "unknown object 9"})
    assert modes_text(object_result_from_proto(failed)) == ["object 9 instance 0: NOT_FOUND: unknown object 9"]
    old = pb.ObjectResult(object_id=1, hypotheses=[pb.Hypothesis(pose=_pose([0, 0, 0.4]), rank=1)])
    assert modes_text(object_result_from_proto(old)) == [
        "object 1 instance 0: no modes (a server before protocol revision 5)"]


def test_estimate_reports_a_refused_frame(server, tmp_path, capsys):
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(tmp_path / "depth.png")
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(tmp_path / "mask.png")
    code = main(["--target", f"127.0.0.1:{server.port}", "estimate", "--depth", str(tmp_path / "depth.png"),
                 "--mask", str(tmp_path / "mask.png"), "--object", "1", "--intrinsics", "0,150,5,5"])
    assert code == 1
    assert "intrinsics.fx" in capsys.readouterr().err


def test_overlay_draws_the_box_where_the_object_is():
    view_R, view_t = box_pose()
    info = ObjectInfo(BOX, "box", 0.08, False, np.array([-0.03, -0.02, -0.015]), np.array([0.06, 0.04, 0.03]), 12)
    image = np.asarray(draw_overlay(np.full((120, 160), 0.4), INTRINSICS, [(info, Hypothesis(view_R, view_t, 0, 0, 1))]))
    yellow = (image[..., 0] > 200) & (image[..., 1] > 150) & (image[..., 2] < 50)
    rows, cols = np.nonzero(yellow)
    assert len(rows) > 50
    # The box's projection is centred on the principal point, where the object sits.
    assert abs(cols.mean() - 80) < 10 and abs(rows.mean() - 60) < 10


@pytest.fixture(scope="module")
def bop_scene(objects_dir, tmp_path_factory):
    """A two-image BOP test scene of the box, made by the project's own dataset generator."""
    root = tmp_path_factory.mktemp("bop")
    parser = argparse.ArgumentParser()
    generate.add_arguments(parser)
    args = parser.parse_args(["--objects", str(objects_dir), "--out", str(root), "--split", "test",
                              "--images-per-object", "2", "--obj-ids", str(BOX), "--clutter", "1",
                              "--occluders", "0", "--noise", "none", "--distance", "0.4", "0.5"])
    assert generate.run(args) == 0
    return root / "test" / f"{BOX:06d}"


def test_stream_a_bop_scene_to_a_bop_csv(server, bop_scene, tmp_path):
    out = tmp_path / "results.csv"
    code = main(["--target", f"127.0.0.1:{server.port}", "stream", "--bop-scene", str(bop_scene), "--output", str(out),
                 "--track", "--particles", "4", "--steps", "3", "--seed", "1"])  # unseeded, the tiny model's t varies
    assert code == 0
    gts = json.loads((bop_scene / "scene_gt.json").read_text())
    with open(out) as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    assert {int(r["im_id"]) for r in rows} == {0, 1}
    for r in rows:
        assert int(r["scene_id"]) == BOX
        assert int(r["obj_id"]) in {g["obj_id"] for g in gts[r["im_id"]]}
        R = np.array(r["R"].split(), dtype=float).reshape(3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
        t_mm = np.array(r["t"].split(), dtype=float)
        assert 100 < t_mm[2] < 1500  # millimetres
        assert 0 < float(r["score"]) <= 1 and float(r["time"]) > 0
    for im_id in ("0", "1"):  # BOP wants one time per image
        assert len({r["time"] for r in rows if r["im_id"] == im_id}) == 1
    assert any(int(r["obj_id"]) == BOX for r in rows)


def test_a_bop_scene_read_with_boxes_sends_each_objects_box(bop_scene):
    infos = json.loads((bop_scene / "scene_gt_info.json").read_text())
    gts = json.loads((bop_scene / "scene_gt.json").read_text())
    for field, boxes in (("bbox_visib", "visib"), ("bbox_obj", "obj")):
        scenes = list(read_scene(bop_scene, boxes=boxes))
        assert [s.im_id for s in scenes] == [0, 1]
        for scene in scenes:
            info = infos[str(scene.im_id)]
            # An instance out of sight (BOP's box [-1, -1, -1, -1]) is left out.
            seen = [(g["obj_id"], i) for i, g in enumerate(gts[str(scene.im_id)]) if info[i][field][2] > 0]
            queries = scene.frame.objects
            assert [q.object_id for q in queries] == [obj_id for obj_id, _ in seen] and queries
            assert all(q.mask is None for q in queries)
            assert [[q.box.x, q.box.y, q.box.width, q.box.height] for q in queries] == [info[i][field] for _, i in seen]
    with pytest.raises(ValueError, match="boxes: expected one of"):
        next(read_scene(bop_scene, boxes="amodal"))


def test_stream_a_bop_scene_from_its_boxes(server, bop_scene, tmp_path):
    out = tmp_path / "results.csv"
    code = main(["--target", f"127.0.0.1:{server.port}", "stream", "--bop-scene", str(bop_scene), "--output", str(out),
                 "--boxes", "visib", "--particles", "4", "--steps", "3", "--seed", "1"])
    assert code == 0
    with open(out) as fh:
        rows = list(csv.DictReader(fh))
    assert {int(r["im_id"]) for r in rows} == {0, 1} and any(int(r["obj_id"]) == BOX for r in rows)


def test_objects_and_info_commands(server, capsys):
    assert main(["--target", f"127.0.0.1:{server.port}", "objects"]) == 0
    objects = json.loads(capsys.readouterr().out)
    assert [o["name"] for o in objects] == ["box", "cylinder"]
    assert objects[0]["bbox_size"] == pytest.approx([0.06, 0.04, 0.03]) and all("near_symmetries" in o for o in objects)
    assert main(["--target", f"127.0.0.1:{server.port}", "info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["model"] == "tiny" and info["limits"]["max_particles"] == 256
    assert info["protocol_revision"] == 8 and info["mode_tolerances"]["residual"] == server.config.mode_residual
    assert isinstance(info["mode_tolerances"]["near_symmetric_only"], bool)
    # Strict JSON: the default score ratio, infinite (never lost by the score), is null.
    assert info["tracking_defaults"]["lost_score_ratio"] is None
    assert info["tracking_defaults"]["lost_fit_ratio"] == server.config.tracking_lost_fit_ratio
