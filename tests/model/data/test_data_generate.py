"""``particlepose make-dataset`` end to end: BOP layout, standard fields, exact geometry."""
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from particlepose import commands as cli
from model.data import bop
from model.data.generate import Randomization
from model.data.objects import load_models
from model.data.pointcloud import backproject

# Linemod intrinsics at half resolution keep the test fast.
SMALL_CAMERA = ["--fx", "286.2057", "--fy", "286.785215", "--cx", "162.63055", "--cy", "121.024495",
                "--width", "320", "--height", "240"]
GT_INFO_FIELDS = {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"}


def make_dataset(monkeypatch, *args):
    # particlepose.commands imports every registered command; only this one is under test here.
    monkeypatch.setattr(cli, "COMMANDS", {"make-dataset": cli.COMMANDS["make-dataset"]})
    assert cli.main(["make-dataset", *args]) == 0


@pytest.fixture(scope="module")
def noisy_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("noisy")
    with pytest.MonkeyPatch.context() as monkeypatch:
        make_dataset(monkeypatch, "--out", str(root), "--split", "test", "--images-per-object", "2",
                     "--obj-ids", "1", "5", "--seed", "3", *SMALL_CAMERA)
    return root


def test_cli_registers_make_dataset():
    assert cli.COMMANDS["make-dataset"][0] == "model.data.generate"


def test_third_party_reader_loads_the_dataset(noisy_dataset):
    """Reads the files with json and PIL only, by BOP's standard names and layout."""
    root = noisy_dataset
    camera = json.loads((root / "camera.json").read_text())
    assert {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} <= set(camera)
    models_info = json.loads((root / "models" / "models_info.json").read_text())
    assert (root / "models" / "LICENSES.md").is_file()
    models = load_models(root / "models")
    scenes = sorted(p.name for p in (root / "test").iterdir())
    assert scenes == ["000001", "000005"]
    for scene in scenes:
        folder = root / "test" / scene
        scene_camera = json.loads((folder / "scene_camera.json").read_text())
        scene_gt = json.loads((folder / "scene_gt.json").read_text())
        scene_gt_info = json.loads((folder / "scene_gt_info.json").read_text())
        assert sorted(scene_camera) == sorted(scene_gt) == sorted(scene_gt_info) == ["0", "1"]
        for im in scene_gt:
            K = np.array(scene_camera[im]["cam_K"]).reshape(3, 3)
            with Image.open(folder / "depth" / f"{int(im):06d}.png") as image:
                depth_mm = np.asarray(image).astype(np.float64) * scene_camera[im]["depth_scale"]
            assert depth_mm.shape == (camera["height"], camera["width"])
            assert 400 < np.median(depth_mm[depth_mm > 0]) < 2000  # a Linemod-like range, in mm
            assert scene_gt[im][0]["obj_id"] == int(scene)  # lm layout: scene id = target object id
            assert len(scene_gt[im]) == len(scene_gt_info[im])
            for gt_id, (gt, info) in enumerate(zip(scene_gt[im], scene_gt_info[im])):
                assert set(info) == GT_INFO_FIELDS and str(gt["obj_id"]) in models_info
                R = np.array(gt["cam_R_m2c"]).reshape(3, 3)
                t = np.array(gt["cam_t_m2c"]).reshape(3, 1)
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
                with Image.open(folder / "mask" / f"{int(im):06d}_{gt_id:06d}.png") as image:
                    mask = np.asarray(image) == 255
                with Image.open(folder / "mask_visib" / f"{int(im):06d}_{gt_id:06d}.png") as image:
                    mask_visib = np.asarray(image) == 255
                assert not (mask_visib & ~mask).any()
                assert info["px_count_visib"] == mask_visib.sum() > 0
                assert info["px_count_valid"] == (mask & (depth_mm > 0)).sum()
                assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
                # The mm pose projects the mm model onto its box: the conventions agree.
                vertices_mm = models[gt["obj_id"]].vertices * 1000.0
                uvw = K @ (R @ vertices_mm.T + t)
                u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
                x, y, w, h = info["bbox_obj"]
                assert abs(u.min() - x) < 1.5 and abs(u.max() - (x + w)) < 1.5
                assert abs(v.min() - y) < 1.5 and abs(v.max() - (y + h)) < 1.5
                ys, xs = np.nonzero(mask_visib)
                assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]


def point_to_mesh_distance(points, vertices, faces, candidates=24):
    """Upper bound on each point's distance to the mesh: the exact distance to the nearest of
    the faces whose centroids are closest (the true nearest face is almost always among them)."""
    tri = vertices[faces]
    _, index = cKDTree(tri.mean(axis=1)).query(points, k=candidates)
    a, b, c = (tri[index, i] for i in range(3))  # (P, k, 3)
    p = points[:, None, :]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    plane = np.einsum("pkc,pkc->pk", p - a, n)
    foot = p - plane[..., None] * n
    inside = np.ones(plane.shape, dtype=bool)
    for e0, e1 in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("pkc,pkc->pk", np.cross(e1 - e0, foot - e0), n) >= 0
    best = np.where(inside, np.abs(plane), np.inf)
    for e0, e1 in ((a, b), (b, c), (c, a)):
        d = e1 - e0
        s = np.clip(np.einsum("pkc,pkc->pk", p - e0, d) / np.einsum("pkc,pkc->pk", d, d), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (e0 + s[..., None] * d), axis=-1))
    return best.min(axis=1)


def test_noise_free_depth_lies_on_the_posed_mesh(tmp_path, monkeypatch):
    make_dataset(monkeypatch, "--out", str(tmp_path), "--split", "train", "--images-per-object", "2",
                 "--obj-ids", "2", "3", "--noise", "none", "--views", "sphere", *SMALL_CAMERA)
    models = load_models(tmp_path / "models")
    checked = 0
    for target in bop.iter_targets(tmp_path / "train"):
        points = backproject(target.depth, target.mask, target.intrinsics)
        assert len(points) == target.mask.sum()  # no noise: every visible pixel has depth
        model_frame = (points - target.t) @ target.R  # R^T (x - t), row-wise
        obj = models[target.obj_id]
        distance = point_to_mesh_distance(model_frame, obj.vertices, obj.faces)
        assert distance.max() < 0.001, (target.scene_id, target.im_id, target.obj_id, distance.max())
        checked += 1
    assert checked >= 4


def test_same_seed_same_images(tmp_path, monkeypatch):
    for name in ("a", "b"):
        make_dataset(monkeypatch, "--out", str(tmp_path / name), "--split", "test", "--images-per-object", "1",
                     "--obj-ids", "4", "--seed", "11", *SMALL_CAMERA)
    scene_a, scene_b = (tmp_path / n / "test" / "000004" for n in ("a", "b"))
    assert (scene_a / "scene_gt.json").read_text() == (scene_b / "scene_gt.json").read_text()
    assert (scene_a / "depth" / "000000.png").read_bytes() == (scene_b / "depth" / "000000.png").read_bytes()


def test_worker_processes_write_the_same_files_as_one(tmp_path, monkeypatch):
    for name, workers in (("one", "1"), ("two", "2")):
        make_dataset(monkeypatch, "--out", str(tmp_path / name), "--split", "test", "--images-per-object", "2",
                     "--obj-ids", "2", "6", "--seed", "8", "--workers", workers, *SMALL_CAMERA)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one" / "test").rglob("*") if p.is_file())
    assert len(files) >= 2 * (3 + 2 * 3)  # per scene: 3 json files; per image: depth, mask, mask_visib
    for rel in files:
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "two" / rel).read_bytes(), rel


def test_refuses_to_overwrite_and_checks_arguments(noisy_dataset, monkeypatch):
    with pytest.raises(ValueError, match="--overwrite"):
        make_dataset(monkeypatch, "--out", str(noisy_dataset), "--split", "test", "--images-per-object", "1",
                     "--obj-ids", "1", *SMALL_CAMERA)
    with pytest.raises(ValueError, match="another camera"):
        make_dataset(monkeypatch, "--out", str(noisy_dataset), "--split", "train", "--images-per-object", "1",
                     "--obj-ids", "1")
    with pytest.raises(ValueError, match="obj-ids"):
        make_dataset(monkeypatch, "--out", str(Path(noisy_dataset) / "x"), "--split", "test",
                     "--images-per-object", "1", "--obj-ids", "99")
    with pytest.raises(ValueError, match="--workers must be ≥ 1"):
        make_dataset(monkeypatch, "--out", str(Path(noisy_dataset) / "y"), "--split", "test",
                     "--images-per-object", "1", "--workers", "0")
    with pytest.raises(ValueError, match="--occluder-range must be 0 ≤ MIN ≤ MAX, got 3 1"):
        make_dataset(monkeypatch, "--out", str(Path(noisy_dataset) / "z"), "--split", "test",
                     "--images-per-object", "1", "--randomize", "--occluder-range", "3", "1")


def test_randomize_draws_the_occluder_count_from_its_range():
    rng = np.random.default_rng(0)
    counts = {Randomization(occluders=(2, 4)).draw(rng)[0].occluders for _ in range(60)}
    assert counts == {2, 3, 4}


def test_randomize_draws_camera_sensor_and_backdrop_per_image(monkeypatch, tmp_path):
    make_dataset(monkeypatch, "--out", str(tmp_path), "--split", "train", "--images-per-object", "3",
                 "--obj-ids", "1", "--seed", "5", "--randomize", "--sensors", "tof", "--backdrops", "bin")
    cameras = bop.read_scene_camera(tmp_path / "train" / "000001" / "scene_camera.json")
    fxs = {round(float(c.K[0, 0])) for c in cameras.values()}
    assert len(fxs) == 3 and all(450 <= fx <= 1400 for fx in fxs)
    targets = list(bop.iter_targets(tmp_path / "train"))
    sizes = {t.depth.shape for t in targets}
    assert all(t.intrinsics.width == t.depth.shape[1] for t in targets)
    assert sizes <= {(480, 640), (480, 848), (540, 960), (720, 1280)}
    for t in targets:  # the per-image camera back-projects the target near its true position
        if t.obj_id == 1 and t.visib_fract > 0.5:
            cloud = backproject(t.depth, t.mask, t.intrinsics)
            assert np.linalg.norm(np.median(cloud, axis=0) - t.t) < 0.1
