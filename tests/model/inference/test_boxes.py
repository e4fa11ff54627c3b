"""The box segmentation (model.inference.boxes) on depth images ray-cast from spheres on a table."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from model.data.pointcloud import CameraIntrinsics
from model.inference.boxes import Box, BoxConfig, _occluders, segment_boxes, segment_boxes_in_detail, within_reach

K = CameraIntrinsics(500.0, 500.0, 160.0, 120.0, 320, 240)
# The table: the plane through TABLE_POINT with unit normal TABLE_UP (towards the camera and up).
TABLE_UP = np.array([0.0, -1.0, -0.6]) / np.linalg.norm([0.0, -1.0, -0.6])
TABLE_POINT = np.array([0.0, 0.08, 0.7])


def rays() -> np.ndarray:
    """(H, W, 3) each pixel's ray, z = 1."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    return np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)


def on_table(x: float, z: float, radius: float) -> np.ndarray:
    """The centre of a sphere of ``radius`` resting on the table near (x, ·, z)."""
    # The table's point straight below (x, z) along its normal, lifted by the radius.
    y = TABLE_POINT[1] - ((x - TABLE_POINT[0]) * TABLE_UP[0] + (z - TABLE_POINT[2]) * TABLE_UP[2]) / TABLE_UP[1]
    return np.array([x, y, z]) + radius * TABLE_UP


def cast(spheres: list[tuple[np.ndarray, float]], table: bool = True, wall_m: float | None = None
         ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Depth (H, W) m of the scene and each sphere's visible pixels (H, W) bool."""
    d = rays()
    depth = np.full(d.shape[:2], np.inf)
    if table:
        t = (TABLE_POINT @ TABLE_UP) / (d @ TABLE_UP)
        depth = np.where(t > 0, t, depth)
    if wall_m is not None:
        depth = np.minimum(depth, wall_m)
    hits = []
    for centre, radius in spheres:
        b = d @ centre
        a = (d * d).sum(-1)
        disc = b * b - a * (centre @ centre - radius ** 2)
        t = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        hits.append(t)
    for i, t in enumerate(hits):
        depth = np.minimum(depth, t)
    visible = [np.isfinite(t) & (t <= depth + 1e-12) for t in hits]
    depth = np.where(np.isfinite(depth) & (depth < 5.0), depth, 0.0)
    return depth, visible


def tight_box(mask: np.ndarray) -> Box:
    rows, cols = np.nonzero(mask)
    return Box(int(cols.min()), int(rows.min()), int(cols.max() - cols.min() + 1), int(rows.max() - rows.min() + 1))


def precision_recall(mask: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    hit = np.count_nonzero(mask & truth)
    return hit / max(np.count_nonzero(mask), 1), hit / np.count_nonzero(truth)


def test_a_box_on_a_table_keeps_the_object_and_drops_the_table():
    depth, (ball,) = cast([(on_table(0.0, 0.7, 0.05), 0.05)])
    box = tight_box(ball)
    segment, = segment_boxes_in_detail(depth, K, [box], [0.1])
    precision, recall = precision_recall(segment.mask, ball)
    assert precision > 0.97 and recall > 0.9
    assert segment.dropped["plane"] > 0.5 * np.count_nonzero(box.mask(depth.shape) & ~ball)
    # The box as it is holds far more than the object: the segmentation is what made the difference.
    assert precision_recall(box.mask(depth.shape) & (depth > 0), ball)[0] < 0.85


def test_background_deeper_than_the_object_can_be_is_dropped():
    # No table: a sphere 0.6 m away before a wall at 2.5 m, which fills the rest of its box.
    depth, (ball,) = cast([(np.array([0.0, 0.0, 0.6]), 0.05)], table=False, wall_m=2.5)
    segment, = segment_boxes_in_detail(depth, K, [tight_box(ball)], [0.1])
    assert not (segment.mask & ~ball).any()
    assert precision_recall(segment.mask, ball)[1] > 0.9


def test_overlapping_boxes_share_their_pixels_out():
    front = (on_table(0.0, 0.6, 0.04), 0.04)
    back = (on_table(0.04, 0.66, 0.05), 0.05)
    depth, (near, far) = cast([front, back])
    boxes = [tight_box(near), tight_box(far)]
    assert boxes[0].iou(boxes[1]) > 0.1  # the boxes overlap
    masks = segment_boxes(depth, K, boxes, [0.08, 0.1])
    assert not (masks[0] & masks[1]).any()
    for mask, truth in zip(masks, (near, far)):
        precision, recall = precision_recall(mask, truth)
        assert precision > 0.9 and recall > 0.8


def test_an_occluder_in_front_of_the_object_inside_its_box_is_dropped():
    # A small ball that is no query floats 8 cm in front of the object, within a diameter of it, and
    # covers part of the object's visible box: only the depth jump along their edge tells them apart.
    ball = on_table(0.0, 0.75, 0.05)
    depth, (seen, occluder) = cast([(ball, 0.05), (ball + np.array([0.035, -0.01, -0.08]), 0.02)])
    box = tight_box(seen)
    assert np.count_nonzero(occluder[box.slices]) > 300
    kept = segment_boxes(depth, K, [box], [0.1], config=BoxConfig(drop_occluders=False, reach_margin=None))[0]
    assert np.count_nonzero(kept & occluder) > 300  # the main surface's diameter keeps it
    mask = segment_boxes(depth, K, [box], [0.1])[0]
    assert not (mask & occluder).any()
    assert precision_recall(mask, seen) == (1.0, 1.0)


def test_an_occluder_apart_from_the_object_in_the_image_is_dropped():
    # A bead 10 cm in front of the object, in a corner of its box where the table shows between
    # the two: no edge joins them, so only its depth against the whole object's tells it apart.
    ball = on_table(0.0, 0.7, 0.08)
    box = tight_box(cast([(ball, 0.08)])[1][0])
    z = ball[2] - 0.1
    bead = np.array([(box.x + 6 - K.cx) / K.fx * z, (box.y + 6 - K.cy) / K.fy * z, z])
    depth, (seen, occluder) = cast([(ball, 0.08), (bead, 0.01)])
    assert tight_box(seen) == box and np.count_nonzero(occluder[box.slices]) > 150
    assert distance_transform_edt(~seen)[occluder].min() > 6  # farther apart than the edge rule looks
    kept = segment_boxes(depth, K, [box], [0.16], config=BoxConfig(drop_occluders=False, reach_margin=None))[0]
    assert np.count_nonzero(kept & occluder) > 150
    mask = segment_boxes(depth, K, [box], [0.16])[0]
    assert not (mask & occluder).any()
    assert precision_recall(mask, seen) == (1.0, 1.0)


def test_a_surface_apart_from_the_main_one_goes_only_where_it_is_smaller_and_in_front():
    # The main surface 1 m away; apart from it in the image, two surfaces 20 cm nearer: a small one
    # (an occluder) and one larger than the main surface (more likely the object, the main one a
    # fragment beside it); and a small one as deep as the main surface.
    depth = np.zeros((40, 60))
    labels = np.full(depth.shape, -1)
    for label, rows, cols, z in [(0, slice(0, 6), slice(0, 6), 1.0), (1, slice(20, 30), slice(20, 30), 0.8),
                                 (2, slice(0, 5), slice(30, 35), 0.8), (3, slice(30, 35), slice(50, 55), 1.0)]:
        depth[rows, cols], labels[rows, cols] = z, label
    rows, cols = np.nonzero(labels >= 0)
    dropped = _occluders(labels[rows, cols], rows, cols, 0, depth, BoxConfig())
    assert dropped.tolist() == [2]


def test_what_lies_farther_than_a_diameter_from_the_main_surface_s_far_edge_is_dropped():
    # A bead beside and behind the object, in a corner of its box, with only a far wall behind: within
    # a diameter of the main surface's median point, but not of the surface's far edge.
    ball = np.array([0.0, 0.0, 0.7])
    box = tight_box(cast([(ball, 0.05)], table=False, wall_m=2.5)[1][0])
    bead_centre = ball + np.array([0.045, -0.045, 0.035])
    depth, (seen, bead) = cast([(ball, 0.05), (bead_centre, 0.008)], table=False, wall_m=2.5)
    assert np.count_nonzero(bead[box.slices]) > 50
    kept = segment_boxes(depth, K, [box], [0.1], config=BoxConfig(reach_margin=None))[0]
    assert np.count_nonzero(kept & bead) > 50  # the median point's diameter keeps it
    mask = segment_boxes(depth, K, [box], [0.1])[0]
    assert not (mask & bead).any()
    assert precision_recall(mask, seen) == (1.0, 1.0)


def test_within_reach_bounds_a_body_by_its_diameter():
    rng = np.random.default_rng(0)
    surface = rng.uniform(-0.03, 0.03, size=(200, 3)) * [1, 1, 0.2]  # a 6 cm patch, 1.2 cm deep
    inside = rng.uniform(-0.02, 0.02, size=(50, 3)) + [0, 0, 0.02]  # behind the patch, within 0.1 m of it all
    outside = np.array([[0.09, 0.0, 0.0], [0.0, -0.08, 0.04]])  # within 0.1 m of its middle, not of its far edge
    points = np.concatenate([surface, inside, outside])
    on = np.arange(len(points)) < 200
    near = within_reach(points, on, 0.1)
    assert near[:250].all() and not near[250:].any()
    # A surface wider than the reach is no body's: every point passes.
    assert within_reach(points * [3, 1, 1], on, 0.1).all()


def test_pixels_another_query_s_mask_claims_stay_with_it():
    front = (on_table(-0.02, 0.62, 0.04), 0.04)
    back = (on_table(0.04, 0.72, 0.05), 0.05)
    depth, (near, far) = cast([front, back])
    segment, = segment_boxes_in_detail(depth, K, [tight_box(far)], [0.1], claimed=near)
    assert not (segment.mask & near).any()
    assert segment.dropped["claimed"] == np.count_nonzero(near & tight_box(far).mask(depth.shape))


def test_a_box_without_depth_keeps_nothing():
    depth = np.zeros((K.height, K.width))
    segment, = segment_boxes_in_detail(depth, K, [Box(10, 10, 30, 20)], [0.1])
    assert segment.valid == 0 and not segment.mask.any()


def test_a_box_is_filled_and_clipped_to_the_image():
    m = Box(90, 70, 20, 20).clipped(100, 80).mask((80, 100))
    assert m.sum() == 10 * 10 and m[70:, 90:].all()
    assert Box(10, 10, 0, 5).clipped(100, 80) is None


def test_box_clipping_and_overlap():
    assert Box(-5, 10, 20, 20).clipped(100, 50) == Box(0, 10, 15, 20)
    assert Box(90, 40, 20, 20).clipped(100, 50) == Box(90, 40, 10, 10)
    assert Box(100, 0, 5, 5).clipped(100, 50) is None
    assert Box(0, 0, 10, 10).iou(Box(0, 0, 10, 10)) == 1.0
    assert Box(0, 0, 10, 10).iou(Box(5, 0, 10, 10)) == pytest.approx(50 / 150)
    assert Box(0, 0, 10, 10).iou(Box(20, 20, 5, 5)) == 0.0


@pytest.mark.parametrize("field", ["depth_margin", "diameter_margin", "centre_sigma", "plane_reach"])
def test_box_config_refuses_non_positive_margins(field):
    with pytest.raises(ValueError, match=field):
        BoxConfig(**{field: 0.0})


def test_box_config_refuses_a_negative_reach_margin():
    with pytest.raises(ValueError, match="reach_margin"):
        BoxConfig(reach_margin=-0.1)
    assert BoxConfig(reach_margin=0.0).reach_margin == 0.0 and BoxConfig(reach_margin=None).reach_margin is None
