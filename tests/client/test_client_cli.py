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
from client.cli import main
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


def test_objects_and_info_commands(server, capsys):
    assert main(["--target", f"127.0.0.1:{server.port}", "objects"]) == 0
    assert [o["name"] for o in json.loads(capsys.readouterr().out)] == ["box", "cylinder"]
    assert main(["--target", f"127.0.0.1:{server.port}", "info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["model"] == "tiny" and info["limits"]["max_particles"] == 256
    assert info["protocol_revision"] == 6 and info["mode_tolerances"]["residual"] == server.config.mode_residual
    # Strict JSON: the default score ratio, infinite (never lost by the score), is null.
    assert info["tracking_defaults"]["lost_score_ratio"] is None
    assert info["tracking_defaults"]["lost_fit_ratio"] == server.config.tracking_lost_fit_ratio
