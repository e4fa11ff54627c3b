"""Every BOP file type survives a write -> read round trip; bad fields are named."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from model.data import bop
from model.data.pointcloud import CameraIntrinsics


def random_pose(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.2])


def test_scene_camera_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    R, t = random_pose(rng)
    cameras = {0: bop.SceneCamera(K=CameraIntrinsics.linemod().K, depth_scale=1.0, R_w2c=R, t_w2c=t),
               7: bop.SceneCamera(K=CameraIntrinsics.linemod().K, depth_scale=0.1)}
    bop.write_scene_camera(tmp_path / "scene_camera.json", cameras)
    raw = json.loads((tmp_path / "scene_camera.json").read_text())
    assert set(raw) == {"0", "7"} and set(raw["0"]) == {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"}
    np.testing.assert_allclose(raw["0"]["cam_t_w2c"], t * 1000.0)  # mm in the file
    loaded = bop.read_scene_camera(tmp_path / "scene_camera.json")
    np.testing.assert_array_equal(loaded[0].K, cameras[0].K)
    np.testing.assert_allclose(loaded[0].R_w2c, R, atol=1e-15)
    np.testing.assert_allclose(loaded[0].t_w2c, t, atol=1e-15)
    assert loaded[7].depth_scale == 0.1 and loaded[7].R_w2c is None
    assert loaded[7].intrinsics(640, 480) == CameraIntrinsics.linemod()


def test_scene_gt_round_trip_in_mm(tmp_path):
    rng = np.random.default_rng(1)
    gts = {0: [bop.GtInstance(3, *random_pose(rng)), bop.GtInstance(5, *random_pose(rng))], 12: []}
    bop.write_scene_gt(tmp_path / "scene_gt.json", gts)
    raw = json.loads((tmp_path / "scene_gt.json").read_text())
    assert raw["0"][1]["obj_id"] == 5 and len(raw["0"][1]["cam_R_m2c"]) == 9
    np.testing.assert_allclose(raw["0"][0]["cam_t_m2c"], gts[0][0].t * 1000.0)
    loaded = bop.read_scene_gt(tmp_path / "scene_gt.json")
    assert list(loaded) == [0, 12] and loaded[12] == []
    for a, b in zip(loaded[0], gts[0]):
        assert a.obj_id == b.obj_id
        np.testing.assert_allclose(a.R, b.R, atol=1e-15)
        np.testing.assert_allclose(a.t, b.t, atol=1e-15)


def test_scene_gt_info_round_trip(tmp_path):
    infos = {4: [bop.GtInfo((-3, 10, 50, 60), (0, 10, 47, 40), 3000, 1800, 2000, 2000 / 3000),
                 bop.GtInfo((1, 2, 3, 4), (-1, -1, -1, -1), 10, 0, 0, 0.0)]}
    bop.write_scene_gt_info(tmp_path / "scene_gt_info.json", infos)
    assert bop.read_scene_gt_info(tmp_path / "scene_gt_info.json") == infos


def test_json_layout_is_one_image_per_line_in_numeric_order(tmp_path):
    bop.write_scene_gt(tmp_path / "gt.json", {10: [], 2: [], 1: []})
    lines = (tmp_path / "gt.json").read_text().splitlines()
    assert lines == ["{", '  "1": [],', '  "2": [],', '  "10": []', "}"]


@pytest.mark.parametrize("depth_scale", [1.0, 0.1])
def test_depth_png_round_trip(tmp_path, depth_scale):
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.4, 2.0, (48, 64))
    depth[rng.random(depth.shape) < 0.1] = 0.0
    bop.write_depth(tmp_path / "d.png", depth, depth_scale)
    from PIL import Image

    with Image.open(tmp_path / "d.png") as image:
        raw = np.asarray(image)
    assert raw.dtype == np.uint16  # a 16-bit single-channel PNG, as BOP's
    loaded = bop.read_depth(tmp_path / "d.png", depth_scale)
    assert loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded == 0, depth == 0)
    np.testing.assert_allclose(loaded, depth, atol=depth_scale / 2000.0 + 1e-6)  # half a PNG unit


def test_depth_png_rejects_unrepresentable_values(tmp_path):
    with pytest.raises(ValueError, match="does not fit"):
        bop.write_depth(tmp_path / "d.png", np.full((2, 2), 70.0), 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        bop.write_depth(tmp_path / "d.png", np.full((2, 2), -1.0), 1.0)


def test_mask_and_camera_json_round_trip(tmp_path):
    mask = np.random.default_rng(3).random((30, 40)) < 0.3
    bop.write_mask(tmp_path / "m.png", mask)
    np.testing.assert_array_equal(bop.read_mask(tmp_path / "m.png"), mask)
    from PIL import Image

    with Image.open(tmp_path / "m.png") as image:
        assert image.mode == "L" and set(np.unique(np.asarray(image))) <= {0, 255}
    cam = CameraIntrinsics.linemod()
    bop.write_camera_json(tmp_path / "camera.json", cam, 1.0)
    assert json.loads((tmp_path / "camera.json").read_text()) == {
        "cx": 325.2611, "cy": 242.04899, "depth_scale": 1.0, "fx": 572.4114, "fy": 573.57043, "height": 480, "width": 640}
    assert bop.read_camera_json(tmp_path / "camera.json") == (cam, 1.0)


def test_readers_name_the_bad_field(tmp_path):
    path = tmp_path / "scene_camera.json"
    path.write_text(json.dumps({"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0], "depth_scale": 1.0}}))
    with pytest.raises(ValueError, match="cam_K"):
        bop.read_scene_camera(path)
    path.write_text(json.dumps({"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}))
    with pytest.raises(ValueError, match="depth_scale"):
        bop.read_scene_camera(path)
    path = tmp_path / "scene_gt.json"
    path.write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}]}))
    with pytest.raises(ValueError, match="cam_t_m2c"):
        bop.read_scene_gt(path)


def write_tiny_split(root):
    """Two images of scene 1: image 0 with objects 1 and 2, image 1 with object 2 only."""
    rng = np.random.default_rng(4)
    cam = CameraIntrinsics(100.0, 110.0, 16.0, 12.0, 32, 24)
    writer = bop.SceneWriter(bop.scene_dir(root, "test", 1))
    for im_id, obj_ids in ((0, (1, 2)), (1, (2,))):
        depth = rng.uniform(0.5, 1.0, (24, 32))
        masks = [rng.random((24, 32)) < 0.5 for _ in obj_ids]
        gts = [bop.GtInstance(i, *random_pose(rng)) for i in obj_ids]
        infos = [bop.GtInfo((0, 0, 31, 23), (0, 0, 31, 23), 768, 300, int(m.sum()), 0.05 + 0.5 * k)
                 for k, m in enumerate(masks)]
        writer.add_image(im_id, bop.SceneCamera(cam.K, 1.0), depth, gts, infos, masks, masks)
    writer.close()
    return cam


def test_iter_targets_reads_a_written_split(tmp_path):
    cam = write_tiny_split(tmp_path)
    targets = list(bop.iter_targets(tmp_path / "test"))
    assert [(t.scene_id, t.im_id, t.gt_index, t.obj_id) for t in targets] == [(1, 0, 0, 1), (1, 0, 1, 2), (1, 1, 0, 2)]
    assert targets[0].intrinsics == cam and targets[0].depth.shape == (24, 32)
    assert targets[1].mask.dtype == np.bool_ and targets[1].visib_fract == pytest.approx(0.55)
    assert [t.obj_id for t in bop.iter_targets(tmp_path / "test", obj_ids=[1])] == [1]
    assert [(t.im_id, t.gt_index) for t in bop.iter_targets(tmp_path / "test", min_visib_fract=0.1)] == [(0, 1)]
    (bop.mask_path(bop.scene_dir(tmp_path, "test", 1), 1, 0)).unlink()
    with pytest.raises(ValueError, match="mask .* is missing"):
        list(bop.iter_targets(tmp_path / "test"))


def test_scene_writer_checks_lengths(tmp_path):
    writer = bop.SceneWriter(tmp_path / "000001")
    with pytest.raises(ValueError, match="differ in length"):
        writer.add_image(0, bop.SceneCamera(np.eye(3), 1.0), np.zeros((2, 2)), [], [], [np.zeros((2, 2), bool)], [])
