"""BOP19's errors and average recall (model.evaluation.bop19) on crafted scenes whose scores are
known by hand: a 160 × 120 camera, a box, a flat plate and a cylinder, in millimetres."""
import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from model.data.bop import GtInfo, GtInstance, SceneCamera, write_depth, write_scene_camera, write_scene_gt, \
    write_scene_gt_info
from model.data.depth_render import PosedMesh, render
from model.data.objects import write_ply
from model.data.pointcloud import CameraIntrinsics
from model.evaluation import bop19
from model.evaluation.raster import render_depths, window_of

W, H = 160, 120
# Principal point on a half pixel: the plate's edges then fall between pixel centres.
K = np.array([[300.0, 0, 80.5], [0, 300.0, 60.5], [0, 0, 1]])
CAMERA = CameraIntrinsics(fx=300.0, fy=300.0, cx=80.5, cy=60.5, width=W, height=H)
I3 = np.eye(3)
# A box long along x (120 × 80 × 40 mm): a half turn about x moves its corners by the diagonal of
# the 80 × 40 section, 89.4 mm = 0.597 of its diameter, more than every MSSD threshold.
BOX = trimesh.creation.box((120.0, 80.0, 40.0))
PLATE_V = np.array([[-40.0, -40, 0], [40, -40, 0], [40, 40, 0], [-40, 40, 0]])  # 80 mm square, diameter 113 mm
PLATE_F = np.array([[0, 1, 2], [0, 2, 3]])
# Model x (the box's long axis) along the optical axis: the camera sees only the near end face.
ALONG_X = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])
HALF_TURN_X = np.diag([1.0, -1, -1])


def diameter(vertices):
    v = np.asarray(vertices)
    return float(np.linalg.norm(v[:, None] - v[None], axis=-1).max())


def write_dataset(root: Path, objects: dict, images: list, targets=None, gt_info=True, occluders=(), K=K):
    """A BOP dataset of one scene. objects: obj_id -> (vertices mm, faces, extra models_info);
    images: per image a list of (obj_id, R, t mm) ground-truth instances. The test depth is the
    instances (and ``occluders``, (vertices, faces, R, t) not in the ground truth) rendered together
    by model.data.depth_render, an independent renderer; targets default to every instance."""
    (root / "models").mkdir(parents=True)
    info = {}
    for obj_id, (v, f, extra) in objects.items():
        write_ply(root / "models" / f"obj_{obj_id:06d}.ply", v, f)
        info[str(obj_id)] = {"diameter": diameter(v), **extra}
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    scene = root / "test" / "000000"
    (scene / "depth").mkdir(parents=True)
    cameras, gts, infos = {}, {}, {}
    for im_id, instances in enumerate(images):
        meshes = [PosedMesh.from_pose(np.asarray(objects[o][0]) / 1000, objects[o][1], R, np.asarray(t) / 1000)
                  for o, R, t in instances]
        meshes += [PosedMesh.from_pose(np.asarray(v) / 1000, f, R, np.asarray(t) / 1000) for v, f, R, t in occluders]
        write_depth(scene / "depth" / f"{im_id:06d}.png", render(meshes, CameraIntrinsics.from_K(K, W, H)).depth, 0.1)
        cameras[im_id] = SceneCamera(K=K, depth_scale=0.1)
        gts[im_id] = [GtInstance(o, np.asarray(R, float), np.asarray(t, float) / 1000) for o, R, t in instances]
        infos[im_id] = [GtInfo((0, 0, 1, 1), (0, 0, 1, 1), 1, 1, 1, 1.0) for _ in instances]
    write_scene_camera(scene / "scene_camera.json", cameras)
    write_scene_gt(scene / "scene_gt.json", gts)
    if gt_info:
        write_scene_gt_info(scene / "scene_gt_info.json", infos)
    if targets is None:
        targets = []
        for im_id, instances in enumerate(images):
            objs = [o for o, _, _ in instances]
            targets += [{"scene_id": 0, "im_id": im_id, "obj_id": o, "inst_count": objs.count(o)}
                        for o in sorted(set(objs))]
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    return root


def est(R, t, score=1.0, im_id=0, obj_id=1):
    return bop19.Estimate(0, im_id, obj_id, score, np.asarray(R, float), np.asarray(t, float))


def ars(scores):
    return bop19.Scores.average(scores.recalls)


@pytest.fixture
def box_split(tmp_path):
    return write_dataset(tmp_path / "box", {1: (BOX.vertices, BOX.faces, {})}, [[(1, ALONG_X, [0, 0, 500.0])]])


def test_the_ground_truth_scores_one_on_all_three(box_split):
    scores = bop19.score(box_split, "test", [est(ALONG_X, [0, 0, 500.0])])
    assert ars(scores) == {"ar": 1.0, "ar_vsd": 1.0, "ar_mssd": 1.0, "ar_mspd": 1.0}
    assert scores.instances == 1 and scores.per_object[1]["vsd"].shape == (100,)


def test_a_half_turn_seen_along_its_axis_passes_vsd_and_fails_mssd_and_mspd(box_split):
    turned = ALONG_X @ HALF_TURN_X
    scores = bop19.score(box_split, "test", [est(turned, [0, 0, 500.0])], keep_errors=True)
    err = scores.errors[0]
    assert err["vsd"].max() < 0.01  # the end face casts the same depth
    assert err["mssd"][0, 0, 0] == pytest.approx(np.sqrt(80.0 ** 2 + 40 ** 2) / diameter(BOX.vertices))
    # The near face's corners (z = 440 mm) move 89.4 mm across the image: 61 px, × 640 / 160.
    assert err["mspd"][0, 0, 0] == pytest.approx(300 * np.sqrt(80.0 ** 2 + 40 ** 2) / 440 * 4)
    assert ars(scores) == {"ar": pytest.approx(1 / 3), "ar_vsd": 1.0, "ar_mssd": 0.0, "ar_mspd": 0.0}


def test_a_sideways_shift_fails_each_metric_below_its_known_error(tmp_path):
    # The plate faces the camera 500 mm away: 48 px wide, edges between pixel centres. Shifted by
    # 18.3 mm = 11 px: it keeps 37 of 59 columns of the union, VSD 22/59 = 0.373 at every tau
    # (the overlap is at the same depth); MSSD 18.3 / 113.1 = 0.162 of the diameter; MSPD 11 × 4 = 44 px.
    root = write_dataset(tmp_path / "plate", {1: (PLATE_V, PLATE_F, {})}, [[(1, I3, [0, 0, 500.0])]])
    shift = 500 * 11 / 300
    scores = bop19.score(root, "test", [est(I3, [shift, 0, 500.0])], keep_errors=True)
    err = scores.errors[0]
    assert err["vsd"][0, :, 0] == pytest.approx(np.full(10, 22 / 59))
    assert err["mssd"][0, 0, 0] == pytest.approx(shift / diameter(PLATE_V))
    assert err["mspd"][0, 0, 0] == pytest.approx(44.0)
    assert scores.recalls["vsd"] == pytest.approx(np.tile((bop19.VSD_THRESHOLDS > 22 / 59).astype(float), 10))
    assert ars(scores) == {"ar": pytest.approx((0.3 + 0.7 + 0.2) / 3), "ar_vsd": pytest.approx(0.3),
                           "ar_mssd": pytest.approx(0.7), "ar_mspd": pytest.approx(0.2)}


def test_vsd_compares_distances_along_the_ray_not_z():
    # At a pixel 160 px off axis (300 px focal) a surface 20 mm farther in z is 22.7 mm farther
    # along the ray: past a tolerance of 21 mm, within one of 23 mm (diameter 100 mm).
    rays = bop19.ray_lengths((240, 60, 241, 61), np.array([[300.0, 0, 80], [0, 300, 60], [0, 0, 1]]))
    assert rays[0, 0] == pytest.approx(np.sqrt(1 + (160 / 300) ** 2))
    test = np.full((1, 1), 500.0) * rays
    e = bop19.vsd(test, np.full((1, 1), 520.0) * rays, np.full((1, 1), 500.0) * rays, 100.0, np.array([0.21, 0.23]))
    assert e.tolist() == [1.0, 0.0]


def test_visibility_is_judged_on_distances_along_the_ray_too(tmp_path):
    # A wide camera (100 px focal) and a plate far off axis (rays ~0.6 off the optical axis): a
    # surface 13.5 mm in front of it in z is 15.6 mm in front along the rays, so the plate is
    # hidden (δ = 15 mm) and even the true pose has no visible surface: VSD 1, AR_VSD 0.
    wide = np.array([[100.0, 0, 80.5], [0, 100.0, 60.5], [0, 0, 1]])
    occluder = (PLATE_V * 2.5, PLATE_F, I3, [321.0, 0, 486.5])
    root = write_dataset(tmp_path / "wide", {1: (PLATE_V / 2, PLATE_F, {})}, [[(1, I3, [330.0, 0, 500.0])]],
                         occluders=[occluder], K=wide)
    assert ars(bop19.score(root, "test", [est(I3, [330.0, 0, 500.0])])) == {
        "ar": pytest.approx(2 / 3), "ar_vsd": 0.0, "ar_mssd": 1.0, "ar_mspd": 1.0}


def test_visibility_follows_the_bop19_rule():
    # Hidden by a test surface more than 15 mm in front, visible where the test depth is missing.
    test = np.array([[450.0, 0.0, 490.0, 450.0]])
    model = np.array([[500.0, 500.0, 500.0, 0.0]])
    assert bop19.visible(test, model).tolist() == [[False, True, True, False]]


def test_the_estimate_counts_as_visible_wherever_the_ground_truth_is():
    # The estimate lies 30 mm behind the measured (and true) surface, hidden by its own test; as
    # the truth is visible there, the two are compared: 0.3 of the diameter apart.
    one = np.ones((1, 1))
    assert bop19.vsd(500 * one, 530 * one, 500 * one, 100.0, np.array([0.25, 0.35])).tolist() == [1.0, 0.0]


def test_a_listed_discrete_symmetry_makes_the_half_turn_correct(tmp_path):
    sym = np.eye(4)
    sym[:3, :3] = HALF_TURN_X
    listed = {"symmetries_discrete": [sym.ravel().tolist()]}
    root = write_dataset(tmp_path / "sym", {1: (BOX.vertices, BOX.faces, listed)}, [[(1, ALONG_X, [0, 0, 500.0])]])
    scores = bop19.score(root, "test", [est(ALONG_X @ HALF_TURN_X, [0, 0, 500.0])], keep_errors=True)
    assert scores.errors[0]["mssd"][0, 0, 0] == pytest.approx(0.0, abs=1e-9)
    assert scores.errors[0]["mspd"][0, 0, 0] == pytest.approx(0.0, abs=1e-6)
    assert ars(scores)["ar"] == 1.0


def test_a_continuous_symmetry_is_sampled_finely_enough():
    cylinder = trimesh.creation.cylinder(radius=30.0, height=100.0, sections=48)
    d = diameter(cylinder.vertices)
    info = {"diameter": d, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = bop19.symmetries(info, obj_id=3)
    # bop_toolkit's sampling: a point half the diameter from the axis travels at most 1% of it.
    assert len(syms) == int(np.ceil(np.pi / 0.01)) and np.allclose(syms[0], np.eye(4))
    turned = Rotation.from_rotvec([0, 0, 0.7]).as_matrix()
    t = np.array([0, 0, 600.0])
    assert bop19.mssd(turned, t, I3, t, cylinder.vertices, syms) < 0.005 * d
    assert bop19.mssd(turned, t, I3, t, cylinder.vertices, np.eye(4)[None]) > 0.15 * d  # the rim moves 20.6 mm


@pytest.mark.parametrize("T, field, words", [
    (np.diag([1.0, -1, -0.5, 1]), "symmetries_discrete[1]", "rotation not orthonormal"),
    (np.diag([1.0, 1, -1, 1]), "symmetries_discrete[1]", "reflection"),
    (np.block([[np.eye(3), np.array([[500.0], [0], [0]])], [np.zeros((1, 3)), np.ones((1, 1))]]),
     "symmetries_discrete[1]", "larger than the diameter"),
])
def test_a_symmetry_that_is_not_rigid_is_refused_naming_the_object_and_field(T, field, words):
    good = np.diag([1.0, -1, -1, 1]).ravel().tolist()
    info = {"diameter": 150.0, "symmetries_discrete": [good, T.ravel().tolist()]}
    with pytest.raises(ValueError, match=re.escape(f"obj 5: {field}: ") + f".*{words}"):
        bop19.symmetries(info, obj_id=5)


def test_a_bad_continuous_axis_is_refused_and_so_is_scoring_with_it(tmp_path):
    with pytest.raises(ValueError, match=r"obj 2: symmetries_continuous\[0\]: axis"):
        bop19.symmetries({"diameter": 1.0, "symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]},
                         obj_id=2)
    bad = {"symmetries_discrete": [np.diag([2.0, 1, 1, 1]).ravel().tolist()]}
    root = write_dataset(tmp_path / "bad", {1: (BOX.vertices, BOX.faces, bad)}, [[(1, ALONG_X, [0, 0, 500.0])]])
    with pytest.raises(ValueError, match=r"obj 1: symmetries_discrete\[0\]: rotation not orthonormal"):
        bop19.score(root, "test", [est(ALONG_X, [0, 0, 500.0])])


def two_boxes(tmp_path, gt_info):
    """Two instances of the box, one target of inst_count 1: instance 0 half hidden behind a plate
    20 mm in front of it, instance 1 in full view."""
    hidden, seen = (I3, [-60.0, 0, 600.0]), (I3, [60.0, 0, 600.0])
    occluder = (PLATE_V, PLATE_F, I3, [-90.0, 0, 520.0])
    target = {"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1}
    return write_dataset(tmp_path / f"two{gt_info}", {1: (BOX.vertices, BOX.faces, {})}, [[(1, *hidden), (1, *seen)]],
                         targets=[target], gt_info=gt_info, occluders=[occluder]), hidden, seen


def test_without_scene_gt_info_the_visibility_is_measured_and_picks_the_instance_in_view(tmp_path):
    root, hidden, seen = two_boxes(tmp_path, gt_info=False)
    image = bop19.Split(root, "test").image(0, 0)
    assert image.visib[1] == pytest.approx(1.0) and 0.2 < image.visib[0] < 0.7
    assert ars(bop19.score(root, "test", [est(*seen)]))["ar"] == 1.0
    assert ars(bop19.score(root, "test", [est(*hidden)]))["ar"] == 0.0  # the valid instance is the other


def test_scene_gt_info_is_read_where_it_is_and_a_missing_depth_is_named(tmp_path):
    root, hidden, seen = two_boxes(tmp_path, gt_info=True)
    path = root / "test" / "000000" / "scene_gt_info.json"
    info = json.loads(path.read_text())
    info["0"][0]["visib_fract"], info["0"][1]["visib_fract"] = 0.9, 0.1  # the file says the other way round
    path.write_text(json.dumps(info))
    assert ars(bop19.score(root, "test", [est(*hidden)]))["ar"] == 1.0
    path.unlink()
    (root / "test" / "000000" / "depth" / "000000.png").unlink()
    with pytest.raises(ValueError, match=r"depth image .*000000[/\\]depth[/\\]000000\.png is missing"):
        bop19.score(root, "test", [est(*seen)])


def test_only_the_best_scored_estimates_of_a_target_count(box_split):
    right, wrong = est(ALONG_X, [0, 0, 500.0], score=0.5), est(ALONG_X, [300.0, 0, 500.0], score=0.9)
    assert ars(bop19.score(box_split, "test", [right, wrong]))["ar"] == 0.0
    assert ars(bop19.score(box_split, "test", [est(ALONG_X, [0, 0, 500.0], score=0.95), wrong]))["ar"] == 1.0


def test_recall_counts_instances_of_the_whole_dataset_and_per_object(tmp_path):
    objects = {1: (BOX.vertices, BOX.faces, {}), 2: (PLATE_V, PLATE_F, {})}
    root = write_dataset(tmp_path / "two_objects", objects,
                         [[(1, ALONG_X, [-50.0, 0, 500.0]), (2, I3, [60.0, 0, 500.0])], [(2, I3, [0, 0, 450.0])]])
    found = [est(ALONG_X, [-50.0, 0, 500.0]), est(I3, [0, 0, 450.0], im_id=1, obj_id=2)]
    scores = bop19.score(root, "test", found)
    assert scores.instances == 3 and ars(scores)["ar"] == pytest.approx(2 / 3)
    assert scores.as_dict()["per_object"] == {
        "1": {"ar": 1.0, "ar_vsd": 1.0, "ar_mssd": 1.0, "ar_mspd": 1.0, "instances": 1},
        "2": {"ar": 0.5, "ar_vsd": 0.5, "ar_mssd": 0.5, "ar_mspd": 0.5, "instances": 2}}


def test_greedy_matching_takes_estimates_by_score_and_instances_once():
    errors = np.array([[[0.1, 0.2]], [[0.15, 0.5]]])  # two estimates (best first), two instances
    thresholds = np.array([0.3, 0.6])
    matched = bop19.greedy_match(np.repeat(errors, 2, axis=1), thresholds)
    assert matched.tolist() == [[True, False], [True, True]]  # the second cannot take the first's
    assert bop19.greedy_match(np.array([[[0.1, 0.1]]]), np.array([0.2])).tolist() == [[True, False]]  # a tie: the first


def test_the_rasteriser_draws_what_the_dataset_renderer_draws():
    R = Rotation.from_rotvec([0.4, -0.3, 0.2]).as_matrix()
    t = np.array([10.0, -5, 400])
    posed = BOX.vertices @ R.T + t
    expected = render([PosedMesh.from_pose(BOX.vertices / 1000, BOX.faces, R, t / 1000)], CAMERA).depth * 1000
    window = window_of(posed, K, (0, 0, W, H))
    for closed in (None, np.ones(len(BOX.faces), bool)):  # culling back faces changes nothing on a closed box
        depth = render_depths(posed, BOX.faces, np.zeros(len(BOX.faces), int), window[None], K, closed=closed)[0]
        x0, y0, x1, y1 = window
        full = np.zeros((H, W), np.float32)
        full[y0:y1, x0:x1] = depth
        # A pixel centre within ~1e-3 px of an edge may fall either way (the two renderers' edge
        # tolerances differ): one silhouette pixel here, and along the box's edges the depth of
        # the face on the other side, a few µm away.
        assert ((full > 0) != (expected > 0)).sum() <= 2 and (expected > 0).sum() > 6000
        gap = np.abs(full - expected)[(full > 0) & (expected > 0)]
        assert np.median(gap) < 1e-4 and gap.max() < 0.05
