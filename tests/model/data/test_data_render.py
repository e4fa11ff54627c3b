"""The z-buffer renderer against an analytic case and against brute-force ray casting."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from model.data.depth_render import NO_SURFACE, PLANE, Plane, PosedMesh, render
from model.data.pointcloud import CameraIntrinsics

# Principal point off the pixel grid, so no square edge runs through a pixel centre.
CAM = CameraIntrinsics(fx=150.0, fy=170.0, cx=80.37, cy=60.21, width=160, height=120)


def square(half: float, centre_xy, z: float) -> PosedMesh:
    """A fronto-parallel square of side 2 * half at depth z."""
    x, y = centre_xy
    v = np.array([[x - half, y - half, z], [x + half, y - half, z], [x + half, y + half, z], [x - half, y + half, z]])
    return PosedMesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def analytic_square_mask(half, centre_xy, z, cols, rows):
    """Pixels whose centres project inside the square (cols, rows may reach outside the image)."""
    x, y = centre_xy
    u0, u1 = CAM.fx * (x - half) / z + CAM.cx, CAM.fx * (x + half) / z + CAM.cx
    v0, v1 = CAM.fy * (y - half) / z + CAM.cy, CAM.fy * (y + half) / z + CAM.cy
    return (cols >= u0) & (cols <= u1) & (rows >= v0) & (rows <= v1)


def test_occluding_squares_match_analytic_projection():
    back, front = (0.1, (0.0, 0.0), 0.8), (0.05, (0.04, 0.02), 0.5)
    view = render([square(*back), square(*front)], CAM)
    rows, cols = np.mgrid[0:CAM.height, 0:CAM.width]
    in_back = analytic_square_mask(*back, cols, rows)
    in_front = analytic_square_mask(*front, cols, rows)
    np.testing.assert_array_equal(view.visible_mask(1), in_front)
    np.testing.assert_array_equal(view.visible_mask(0), in_back & ~in_front)
    np.testing.assert_array_equal(view.instance == NO_SURFACE, ~in_back & ~in_front)
    np.testing.assert_allclose(view.depth[in_front], 0.5, atol=1e-6)
    np.testing.assert_allclose(view.depth[in_back & ~in_front], 0.8, atol=1e-6)
    # Full silhouettes ignore occlusion.
    np.testing.assert_array_equal(view.coverage[0].mask, in_back)
    np.testing.assert_allclose(np.abs(view.normal[in_back][:, 2]), 1.0, atol=1e-6)


def test_silhouette_counts_pixels_outside_the_image():
    half, centre, z = 0.1, (-0.5, 0.0), 1.0  # reaches past the left border
    view = render([square(half, centre, z)], CAM)
    rows, cols = np.mgrid[-CAM.height:2 * CAM.height, -CAM.width:2 * CAM.width]
    full = analytic_square_mask(half, centre, z, cols, rows)
    coverage = view.coverage[0]
    assert coverage.px_count_all == full.sum() > coverage.mask.sum() > 0
    ys, xs = rows[full], cols[full]
    assert coverage.bbox == (xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min())
    assert coverage.bbox[0] < 0


def raycast(meshes, cam):
    """Brute-force Moller-Trumbore: (depth, instance) of the nearest hit per pixel centre."""
    rays = cam.pixel_rays().reshape(-1, 3)  # z = 1, so the ray parameter is the Z-depth
    depth = np.full(len(rays), np.inf)
    instance = np.full(len(rays), NO_SURFACE)
    for index, mesh in enumerate(meshes):
        tri = mesh.vertices[mesh.faces]
        a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        for start in range(0, len(rays), 2048):
            d = rays[start:start + 2048]
            p = np.cross(d[:, None, :], e2[None])  # (R, F, 3)
            det = np.einsum("rfk,fk->rf", p, e1)
            s = -a  # ray origin (camera centre) minus first vertex
            q = np.cross(s, e1)  # (F, 3)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / det
                u = np.einsum("fk,rfk->rf", s, p) * inv
                v = (d @ q.T) * inv
                t = np.einsum("fk,fk->f", e2, q)[None] * inv
            hit = (np.abs(det) > 1e-15) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
            t = np.where(hit, t, np.inf).min(axis=1)
            closer = t < depth[start:start + 2048]
            depth[start:start + 2048][closer] = t[closer]
            instance[start:start + 2048][closer] = index
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(cam.height, cam.width), instance.reshape(cam.height, cam.width)


def test_zbuffer_agrees_with_ray_casting_under_occlusion():
    rng = np.random.default_rng(3)
    box = trimesh.creation.box((0.12, 0.08, 0.1))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.2, sections=24)
    meshes = [
        PosedMesh.from_pose(box.vertices, box.faces, Rotation.random(random_state=rng).as_matrix(), [0.0, 0.0, 0.7]),
        PosedMesh.from_pose(ball.vertices, ball.faces, np.eye(3), [0.04, 0.03, 0.6]),
        PosedMesh.from_pose(cyl.vertices, cyl.faces, Rotation.random(random_state=rng).as_matrix(), [-0.05, 0.0, 0.5]),
    ]
    view = render(meshes, CAM)
    depth, instance = raycast(meshes, CAM)
    for index in range(3):
        assert view.visible_mask(index).sum() > 200  # every mesh is partly visible
    disagree = view.instance != instance
    assert disagree.mean() < 0.002  # only pixel centres that lie on an edge may differ
    agree = ~disagree & (instance != NO_SURFACE)
    np.testing.assert_allclose(view.depth[agree], depth[agree], rtol=1e-5)


def test_plane_depth_and_occlusion():
    # The plane y = 0.05 seen from above-ish: a floor under a square.
    normal = np.array([0.0, 1.0, 0.0])
    plane = Plane(normal=normal, centre=np.array([0.0, 0.05, 1.0]), radius=1e4)
    view = render([square(0.02, (0.0, 0.0), 0.6)], CAM, plane=plane)
    rows, cols = np.mgrid[0:CAM.height, 0:CAM.width]
    ray_y = (rows - CAM.cy) / CAM.fy
    floor = (ray_y > 0) & (view.instance == PLANE)
    np.testing.assert_allclose(view.depth[floor], 0.05 / ray_y[floor], rtol=1e-5)
    assert floor.sum() == (ray_y > 0).sum() - (view.visible_mask(0) & (ray_y > 0)).sum()
    assert not (view.instance[ray_y < 0] == PLANE).any()


def test_rejects_mesh_behind_near_plane():
    with pytest.raises(ValueError, match="mesh 1"):
        render([square(0.1, (0, 0), 1.0), square(0.1, (0, 0), 0.005)], CAM)
