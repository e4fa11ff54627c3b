"""Mask cleaning on crafted masks over a rendered scene: a box standing on a table, a neighbour
in front of it, the camera looking down at 50°."""
import math

import numpy as np
import pytest
import trimesh

from model.inference.clean import RULES, CleanConfig, EmptyAfterCleaning, clean_mask
from model.data.depth_render import Plane, PosedMesh, render
from model.data.masks import grow
from model.data.pointcloud import CameraIntrinsics, backproject
from model.data.scene import look_at

CAM = CameraIntrinsics(300.0, 300.0, 79.5, 59.5, 160, 120)
BOX = (0.08, 0.06, 0.10)


@pytest.fixture(scope="module")
def scene():
    return render_scene()


def render_scene():
    """Rendering of [box, neighbour] on a table; the neighbour stands nearer the camera, half in front."""
    elevation = math.radians(50.0)
    eye = 0.7 * np.array([math.cos(elevation), 0.0, math.sin(elevation)]) + np.array([0, 0, 0.05])
    R, t = look_at(eye, np.array([0.0, 0.0, 0.05]))
    box = trimesh.creation.box(BOX)
    neighbour = trimesh.creation.box((0.04, 0.04, 0.05))
    meshes = [PosedMesh.from_pose(box.vertices, box.faces, R, R @ np.array([0, 0, BOX[2] / 2]) + t),
              PosedMesh.from_pose(neighbour.vertices, neighbour.faces, R, R @ np.array([0.1, 0.05, 0.025]) + t)]
    plane = Plane(normal=R[:, 2].copy(), centre=t.copy(), radius=1.0)
    return render(meshes, CAM, plane=plane)


def diameter():
    return float(np.linalg.norm(BOX))


def test_the_objects_foot_on_the_table_is_kept(scene):
    """The box's sides meet the table: near the plane, but facing sideways."""
    mask = scene.visible_mask(0)
    foot = mask & (scene.depth > 0)
    rows = np.flatnonzero(foot.any(axis=1))
    bottom = foot & (np.arange(CAM.height)[:, None] >= rows.max() - 3)  # the lowest 4 rows of the box
    result = clean_mask(scene.depth, mask, CAM, diameter())
    assert (result.mask & bottom).sum() >= 0.75 * bottom.sum()


def test_a_true_mask_keeps_almost_all_of_the_object(scene):
    mask = scene.visible_mask(0)
    result = clean_mask(scene.depth, mask, CAM, diameter())
    assert result.valid == int((mask & (scene.depth > 0)).sum())
    assert result.mask.sum() >= 0.95 * result.valid
    assert not (result.mask & ~mask).any()
    assert set(result.dropped) == set(RULES)


def test_a_grown_mask_loses_most_of_the_table_it_brought_in(scene):
    truth = scene.visible_mask(0)
    grown = grow(truth, 6) & ~scene.visible_mask(1)
    extra = grown & ~truth & (scene.depth > 0)
    assert extra.sum() > 0.3 * truth.sum()  # the error is large
    result = clean_mask(scene.depth, grown, CAM, diameter())
    # Right beside the outline too: a table pixel's normal is taken on the table's side of the edge.
    assert (result.mask & extra).sum() <= 0.1 * extra.sum()
    assert (result.mask & truth).sum() >= 0.9 * truth.sum()
    assert result.dropped["plane"] > 0


def test_a_neighbour_beyond_a_depth_edge_is_dropped(scene):
    truth, neighbour = scene.visible_mask(0), scene.visible_mask(1)
    assert neighbour.sum() > 50
    result = clean_mask(scene.depth, truth | neighbour, CAM, diameter())
    assert not (result.mask & neighbour).any()
    assert result.dropped["discontinuity"] >= 0.9 * neighbour.sum()
    assert (result.mask & truth).sum() >= 0.9 * truth.sum()


def test_an_object_split_by_an_occluder_keeps_both_parts():
    depth = np.full((CAM.height, CAM.width), 1.0)  # a wall
    depth[30:90, 30:130] = 0.8  # the object
    depth[:, 70:80] = 0.6  # a pole in front of it, not in the mask
    mask = np.zeros_like(depth, dtype=bool)
    mask[30:90, 30:130] = True
    mask[:, 70:80] = False
    result = clean_mask(depth, mask, CAM, diameter_m=0.3, config=CleanConfig(plane_min_inliers=1.1))
    assert (result.mask == mask).all()


def square_before_a_wall(part_depth: float | None = None):
    """A 40 px square at 0.8 m before a wall at 1.0 m, and, with ``part_depth``, a 3 px wide part
    beside it at that depth (a handle peeking out behind the body)."""
    depth = np.full((CAM.height, CAM.width), 1.0)
    depth[40:80, 60:100] = 0.8
    truth = depth < 1.0
    if part_depth is not None:
        depth[50:70, 100:103] = part_depth
        truth = depth < 1.0
    return depth, truth


NO_PLANE = dict(plane_min_inliers=1.1)  # the wall is a plane: leave it to the rule under test


def test_the_background_band_a_grown_mask_sees_past_the_silhouette_is_dropped():
    depth, truth = square_before_a_wall()
    grown = grow(truth, 4)
    # A large object: the wall 20 cm behind is within its diameter, which the diameter rule allows.
    result = clean_mask(depth, grown, CAM, diameter_m=0.3, config=CleanConfig(**NO_PLANE))
    assert (result.mask == truth).all()
    assert result.dropped["rim"] == (grown & ~truth).sum()
    # The rule is what drops it: without it, the band touching the object stays.
    kept = clean_mask(depth, grown, CAM, diameter_m=0.3, config=CleanConfig(**NO_PLANE, rim_ratio=0.0)).mask
    assert (kept & ~truth).sum() == (grown & ~truth).sum()


@pytest.mark.parametrize("part_depth", [0.83, 0.9], ids=["nearer_than_the_gap", "beyond_the_gap"])
def test_a_handle_peeking_out_behind_the_body_stays(part_depth):
    """3 or 10 cm behind the body, across a depth edge, thin: the background band's look, but the
    wall beyond it lies deeper still, where background would go on into the rest of the scene."""
    depth, truth = square_before_a_wall(part_depth)
    diameter = 0.15  # the part lies within it of the body, so the diameter rule keeps it too
    for mask in (truth, grow(truth, 2)):
        result = clean_mask(depth, mask, CAM, diameter_m=diameter, config=CleanConfig(**NO_PLANE))
        assert (result.mask & truth).sum() == truth.sum()


def test_flying_pixels_do_not_join_the_background_to_the_object():
    """A run of mixed depths along the square's edge, from the object's depth to the wall's in
    steps each within the jump: the chain a sensor's flying pixels make somewhere along an outline.
    It would make the band a grown mask brings in one surface with the object."""
    depth, truth = square_before_a_wall()
    ramp = np.arange(1, 14)
    depth[44 + ramp, 100] = 0.8 + 0.015 * ramp  # 0.815 ... 0.995 m, beside the square's right edge
    grown = grow(truth, 4)
    result = clean_mask(depth, grown, CAM, diameter_m=0.3, config=CleanConfig(**NO_PLANE))
    assert (result.mask & truth).sum() == truth.sum()
    assert (result.mask & ~truth).sum() <= 2  # the first mixed pixels, within a jump of the object
    assert result.dropped["flying"] >= 9 and result.dropped["rim"] > 0.9 * (grown & ~truth).sum()
    # The rule is what cuts the chain: without it, all of the band stays.
    kept = clean_mask(depth, grown, CAM, diameter_m=0.3, config=CleanConfig(**NO_PLANE, flying_px=0)).mask
    assert (kept & ~truth).sum() == (grown & ~truth & (depth > 0)).sum()


def test_lone_outliers_are_dropped_and_leave_the_surface_whole():
    depth, truth = square_before_a_wall()
    rows, cols = np.nonzero(truth)
    pick = np.random.default_rng(0).choice(len(rows), 40, replace=False)
    outliers = np.zeros_like(truth)
    outliers[rows[pick], cols[pick]] = True
    depth[outliers] = 0.9  # 10 cm off the surface, each alone
    result = clean_mask(depth, truth, CAM, diameter_m=0.3, config=CleanConfig(**NO_PLANE))
    assert (result.mask == (truth & ~outliers)).all()
    assert result.dropped["flying"] == 40
    # Without the rule they touch the object across a depth edge and stay as its own.
    kept = clean_mask(depth, truth, CAM, diameter_m=0.3, config=CleanConfig(**NO_PLANE, flying_px=0)).mask
    assert (kept & outliers).sum() == 40


def test_a_thick_surface_behind_the_object_stays():
    """A cup seen from above: its inside, behind the rim, fills the middle of the mask."""
    depth, _ = square_before_a_wall()
    depth[50:70, 70:90] = 0.95  # the inside, 15 cm behind the rim: more than the gap test allows
    mask = depth < 1.0
    result = clean_mask(depth, mask, CAM, diameter_m=0.2, config=CleanConfig(**NO_PLANE))
    assert result.dropped["rim"] == 0 and (result.mask == mask).all()


def test_points_beyond_the_diameter_and_specks_are_dropped():
    depth = np.zeros((CAM.height, CAM.width))
    depth[40:80, 40:80] = 0.8  # the object: a 4.3 cm square at 0.8 m
    depth[10:14, 140:150] = 0.8  # same depth, 27 cm away: not the object
    depth[60, 110] = 0.8  # a speck 8 cm away
    depth[60, 81] = 0.8  # a speck beside the object: attached, the object's own as far as the rules can tell
    mask = depth > 0
    result = clean_mask(depth, mask, CAM, diameter_m=0.1, config=CleanConfig(plane_min_inliers=1.1,
                                                                          min_component_fraction=0.0))
    assert result.mask[40:80, 40:80].all()
    assert not result.mask[10:14, 140:150].any() and result.dropped["diameter"] == 40
    result = clean_mask(depth, mask, CAM, diameter_m=1.0, config=CleanConfig(plane_min_inliers=1.1))
    assert not result.mask[60, 110] and result.dropped["small"] >= 1
    assert result.mask[60, 81]


def test_a_mask_of_specks_only_is_emptied_and_names_the_rule():
    depth = np.zeros((CAM.height, CAM.width))
    depth[::20, ::20] = 0.8  # isolated pixels 5 cm apart, none a surface
    depth[60, 100] = 0.0
    result = clean_mask(depth, depth > 0, CAM, diameter_m=1.0)
    assert not result.mask.any() and result.emptied_by == "small"
    with pytest.raises(EmptyAfterCleaning, match="'small' rule"):
        raise EmptyAfterCleaning(result)


def test_nothing_to_clean_is_not_an_error():
    depth = np.zeros((CAM.height, CAM.width))
    result = clean_mask(depth, np.zeros_like(depth, dtype=bool), CAM, 0.1)
    assert result.valid == 0 and result.emptied_by is None
    mask = np.zeros_like(depth, dtype=bool)
    mask[5:9, 5:9] = True  # pixels without depth
    assert clean_mask(depth, mask, CAM, 0.1).emptied_by is None


def test_cleaning_works_on_a_window_but_answers_for_the_image(scene):
    mask = grow(scene.visible_mask(0), 3)
    result = clean_mask(scene.depth, mask, CAM, diameter())
    assert result.mask.shape == mask.shape
    cloud = backproject(scene.depth, result.mask, CAM)
    assert len(cloud) == result.mask.sum()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="jump_m"):
        CleanConfig(jump_m=-1)
    with pytest.raises(ValueError, match="rim_gap"):
        CleanConfig(rim_gap=-0.1)
    with pytest.raises(ValueError, match="plane_ring_px"):
        CleanConfig(plane_ring_px=(5, 2))
    with pytest.raises(ValueError, match="flying_px"):
        CleanConfig(flying_px=-1)


def test_a_floor_walled_in_by_the_object_stays_while_the_table_around_it_goes():
    """A mug seen from above: a ring wall at 0.9 m around its floor, 5 mm above a table at 1.0 m."""
    depth = np.full((CAM.height, CAM.width), 1.0)
    rows, cols = np.ogrid[: CAM.height, : CAM.width]
    r = np.hypot(rows - 60, cols - 80)
    depth[r <= 30] = 0.9
    depth[r <= 22] = 0.995
    truth = r <= 30
    grown = r <= 34  # four pixels of table brought in
    result = clean_mask(depth, grown, CAM, diameter_m=0.2)
    assert result.mask[r <= 22].all()  # the floor is the object's
    # The table ring is not, but for the pixels whose normal's window reaches over the wall.
    assert not result.mask[(r > 32.5) & (r <= 34)].any()
    assert result.dropped["plane"] >= ((r > 32.5) & (r <= 34)).sum()
    assert (result.mask & truth).sum() >= 0.97 * truth.sum()


def test_a_handle_beside_the_body_stays_and_a_blob_farther_off_goes():
    """A mug side-on: its handle is apart from the body in the image, wall seen between."""
    depth = np.full((CAM.height, CAM.width), 1.0)
    depth[40:80, 40:80] = 0.8  # the body
    depth[55:61, 83:89] = 0.8  # the handle, 3 px (8 mm) off the body
    depth[55:61, 110:116] = 0.8  # a blob 30 px (8 cm) off: a neighbour's piece
    mask = depth < 0.9
    result = clean_mask(depth, mask, CAM, diameter_m=0.3, config=CleanConfig(plane_min_inliers=1.1))
    assert result.mask[55:61, 83:89].all()
    assert not result.mask[55:61, 110:116].any()


def test_the_support_planes_ransac_is_the_loop_it_replaces():
    """All hypotheses are counted at once; a loop over the same draws, keeping only a strictly
    better plane, must find the same one. The crafted ring: a floor of grid points (its hypotheses
    all tie: the first of them wins), a wall with fewer, and more points exactly at their tolerance
    of it (not within it: the wall would win if they were), a repeated point (degenerate triples)
    and outliers."""
    from model.inference.clean.plane import ransac

    def loop(points, tolerance, rng, iterations):
        best, best_count = None, 0
        for _ in range(iterations):
            p = points[rng.choice(len(points), 3, replace=False)]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            norm = np.linalg.norm(n)
            if norm < 1e-12:
                continue
            n /= norm
            inliers = int((np.abs((points - p[0]) @ n) < tolerance).sum())
            if inliers > best_count:
                best, best_count = (n, p[0]), inliers
        return best

    rng = np.random.default_rng(1)
    u, v = np.meshgrid(np.linspace(-0.2, 0.2, 15), np.linspace(-0.1, 0.1, 10))
    floor = np.column_stack([u.ravel(), v.ravel(), np.full(u.size, 0.75)])  # 150 points
    wall = np.column_stack([np.full(130, 0.5), rng.uniform(-0.1, 0.1, 130), rng.uniform(0.8, 1.0, 130)])
    edge = wall[:40].copy()
    edge[:, 0] += rng.uniform(0.001, 0.004, len(edge))
    outliers = rng.uniform([-0.2, -0.1, 0.5], [0.2, 0.1, 1.0], (40, 3))
    points = np.concatenate([floor, wall, edge, np.repeat(outliers[:1], 20, axis=0), outliers])
    tolerance = np.full(len(points), 0.005)
    tolerance[len(floor) + len(wall):][:len(edge)] = edge[:, 0] - 0.5  # the wall's distance, exactly
    for seed in range(20):
        got = ransac(points, tolerance, np.random.default_rng(seed), 64)
        want = loop(points, tolerance, np.random.default_rng(seed), 64)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
