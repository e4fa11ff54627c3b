"""CPU z-buffer renderer: Z-depth, per-pixel instance ids and full silhouettes of posed meshes.

A triangle covers a pixel when the pixel centre (u = col, v = row, as in ``backproject``) lies
inside its projection. Its depth there is exact for the plane of the triangle: 1/z is affine in
screen space for a planar triangle, so it is interpolated with the screen-space barycentrics.
Triangles are grouped by the power-of-two size of their pixel bounding box so that every
group is one vectorised pass over (triangles x box pixels); the nearest fragment per pixel is
kept with ``np.minimum.at`` on a packed (depth, face) key.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from model.data.pointcloud import CameraIntrinsics

NO_SURFACE = -1
"""Instance id of pixels that see nothing."""
PLANE = -2
"""Instance id of pixels that see the support plane."""

# A pixel centre that lies on a shared edge must be claimed by at least one triangle; the
# tolerance makes both claim it (the depth test then picks one), so there are no cracks.
_INSIDE_TOL = 1e-9
# Upper bound on (triangles x box pixels) evaluated at once, to cap memory (~100 MB); a single
# triangle whose box is larger still goes in one piece.
_CHUNK_FRAGMENTS = 2_000_000
# Depth quantum of the packed z-buffer key; depth itself is taken from the winning fragment.
_KEY_DEPTH_QUANTUM_M = 1e-7


@dataclass(frozen=True)
class PosedMesh:
    """A triangle mesh already placed in the camera frame.

    vertices: (V, 3) float, metres, camera frame; faces: (F, 3) int indices into vertices.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"faces index vertices outside [0, {len(v)})")

    @classmethod
    def from_pose(cls, vertices: np.ndarray, faces: np.ndarray, R: np.ndarray, t: np.ndarray) -> PosedMesh:
        """Model-frame vertices (V, 3) m posed by x_cam = R x + t (R (3, 3), t (3,) m)."""
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        if R.shape != (3, 3):
            raise ValueError(f"R must be 3x3, got {R.shape}")
        return cls(np.asarray(vertices, dtype=np.float64) @ R.T + t, np.asarray(faces))


@dataclass(frozen=True)
class Plane:
    """An analytic plane {x : normal . x = offset} in the camera frame, limited to a disc.

    Used for the table: a mesh would need clipping where the table passes behind the camera.
    normal: (3,) unit; centre: (3,) m, a point on the plane; radius: disc radius in m.
    """

    normal: np.ndarray
    centre: np.ndarray
    radius: float

    def depth(self, intrinsics: CameraIntrinsics, near: float) -> np.ndarray:
        """(H, W) Z-depth of the disc in metres, 0 where a ray misses it."""
        n = np.asarray(self.normal, dtype=np.float64)
        c = np.asarray(self.centre, dtype=np.float64)
        rays = intrinsics.pixel_rays()
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(np.abs(denom) > 1e-12, float(n @ c) / denom, 0.0)
        hit = rays * z[..., None]
        inside = (z > near) & (np.linalg.norm(hit - c, axis=-1) <= self.radius)
        return np.where(inside, z, 0.0)


@dataclass(frozen=True)
class Coverage:
    """The full silhouette of one mesh, as if alone in the scene (BOP ``mask`` and gt_info).

    mask: (H, W) bool inside the image. px_count_all and bbox are measured on a canvas three
    times the image size centred on it, so parts outside the image count, as BOP's
    calc_gt_info does; bbox is BOP's [x, y, w, h] (w = max x - min x) or [-1, -1, -1, -1].
    """

    mask: np.ndarray
    px_count_all: int
    bbox: tuple[int, int, int, int]


@dataclass(frozen=True)
class Rendering:
    """Output of ``render``.

    depth: (H, W) float32 Z-depth in metres, 0 = no surface.
    instance: (H, W) int32 index into the rendered meshes, NO_SURFACE or PLANE.
    face: (H, W) int32 index of the nearest face within its mesh, -1 where no mesh is seen.
    normal: (H, W, 3) float32 unit surface normals in the camera frame, turned towards the
    camera (0 where no surface).
    coverage: one Coverage per mesh, in order.
    """

    depth: np.ndarray
    instance: np.ndarray
    face: np.ndarray
    normal: np.ndarray
    coverage: list[Coverage]

    def visible_mask(self, index: int) -> np.ndarray:
        """(H, W) bool: the pixels where mesh ``index`` is the nearest surface."""
        return self.instance == index


def render(
    meshes: Sequence[PosedMesh],
    intrinsics: CameraIntrinsics,
    *,
    plane: Plane | None = None,
    near: float = 0.01,
) -> Rendering:
    """Render Z-depth, nearest-instance ids, normals and full silhouettes of posed meshes.

    Every vertex must lie at z >= near (no clipping is done); raises ValueError naming the mesh.
    """
    width, height = intrinsics.width, intrinsics.height
    n_pixels = width * height
    empty_key = np.iinfo(np.int64).max
    zkey = np.full(n_pixels, empty_key, dtype=np.int64)
    face_offsets = np.cumsum([0] + [len(m.faces) for m in meshes])
    if face_offsets[-1] >= 1 << 24:
        raise ValueError(f"at most {1 << 24} faces in total can be rendered, got {face_offsets[-1]}")
    # Pixels outside the image are kept only for the silhouettes.
    x0, y0, x1, y1 = -width, -height, 2 * width, 2 * height
    fragments_in_image: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    coverage: list[Coverage] = []
    normals_per_mesh: list[np.ndarray] = []
    for index, mesh in enumerate(meshes):
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        if len(vertices) and vertices[:, 2].min() < near:
            raise ValueError(
                f"mesh {index} has a vertex at z = {vertices[:, 2].min():.4f} m, in front of near = {near} m"
            )
        normals_per_mesh.append(_camera_facing_normals(vertices, faces))
        inv_z = 1.0 / vertices[:, 2] if len(vertices) else np.zeros(0)
        uv = np.stack(
            [intrinsics.fx * vertices[:, 0] * inv_z + intrinsics.cx,
             intrinsics.fy * vertices[:, 1] * inv_z + intrinsics.cy], axis=1
        ) if len(vertices) else np.zeros((0, 2))
        canvas = np.zeros((y1 - y0) * (x1 - x0), dtype=bool)
        xmin = ymin = np.iinfo(np.int64).max
        xmax = ymax = np.iinfo(np.int64).min
        for px, py, z, face in _fragments(uv, inv_z, faces, x0, y0, x1, y1):
            canvas[(py - y0) * (x1 - x0) + (px - x0)] = True
            xmin, xmax = min(xmin, int(px.min())), max(xmax, int(px.max()))
            ymin, ymax = min(ymin, int(py.min())), max(ymax, int(py.max()))
            inside = (px >= 0) & (px < width) & (py >= 0) & (py < height)
            pix = py[inside] * width + px[inside]
            gface = face[inside] + face_offsets[index]
            z_in = z[inside]
            key = (np.round(z_in / _KEY_DEPTH_QUANTUM_M).astype(np.int64) << 24) | (gface & 0xFFFFFF)
            np.minimum.at(zkey, pix, key)
            fragments_in_image.append((pix, key, z_in))
        canvas_2d = canvas.reshape(y1 - y0, x1 - x0)
        mask = canvas_2d[-y0:-y0 + height, -x0:-x0 + width].copy()
        count = int(canvas.sum())
        bbox = (xmin, ymin, xmax - xmin, ymax - ymin) if count else (-1, -1, -1, -1)
        coverage.append(Coverage(mask=mask, px_count_all=count, bbox=bbox))

    depth = np.zeros(n_pixels, dtype=np.float64)
    for pix, key, z in fragments_in_image:
        won = zkey[pix] == key
        depth[pix[won]] = z[won]
    hit = zkey != empty_key
    gface = np.where(hit, zkey & 0xFFFFFF, 0)
    instance = np.where(hit, np.searchsorted(face_offsets, gface, side="right") - 1, NO_SURFACE)
    face = np.where(hit, gface - face_offsets[np.maximum(instance, 0)], -1)
    all_normals = np.concatenate(normals_per_mesh) if normals_per_mesh else np.zeros((0, 3))
    normal = np.zeros((n_pixels, 3), dtype=np.float64)
    normal[hit] = all_normals[gface[hit]]

    if plane is not None:
        plane_depth = plane.depth(intrinsics, near).reshape(-1)
        use_plane = (plane_depth > 0) & (~hit | (plane_depth < depth))
        depth[use_plane] = plane_depth[use_plane]
        instance[use_plane] = PLANE
        face[use_plane] = -1
        n = np.asarray(plane.normal, dtype=np.float64)
        rays = intrinsics.pixel_rays().reshape(-1, 3)
        # Turn the plane normal towards the camera, per pixel (the camera may be on either side).
        sign = np.where(rays[use_plane] @ n > 0, -1.0, 1.0)
        normal[use_plane] = sign[:, None] * n

    return Rendering(
        depth=depth.reshape(height, width).astype(np.float32),
        instance=instance.reshape(height, width).astype(np.int32),
        face=face.reshape(height, width).astype(np.int32),
        normal=normal.reshape(height, width, 3).astype(np.float32),
        coverage=coverage,
    )


def _camera_facing_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit face normals, flipped to point towards the camera at the origin."""
    if len(faces) == 0:
        return np.zeros((0, 3))
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    facing_away = np.einsum("ij,ij->i", n, a) > 0
    n[facing_away] *= -1.0
    return n


def _fragments(
    uv: np.ndarray, inv_z: np.ndarray, faces: np.ndarray, x0: int, y0: int, x1: int, y1: int
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield (px, py, z, face) arrays of every pixel centre covered by a triangle.

    uv: (V, 2) projected vertices in px; inv_z: (V,) 1/z; faces: (F, 3). Only pixels with
    x0 <= px < x1 and y0 <= py < y1 are produced.
    """
    if len(faces) == 0:
        return
    tri = uv[faces]  # (F, 3, 2)
    lo = np.ceil(tri.min(axis=1))
    hi = np.floor(tri.max(axis=1))
    lo[:, 0] = np.maximum(lo[:, 0], x0)
    lo[:, 1] = np.maximum(lo[:, 1], y0)
    hi[:, 0] = np.minimum(hi[:, 0], x1 - 1)
    hi[:, 1] = np.minimum(hi[:, 1], y1 - 1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    size = (hi - lo + 1).astype(np.int64)
    live = np.nonzero((size[:, 0] > 0) & (size[:, 1] > 0) & (np.abs(area2) > 1e-12))[0]
    if len(live) == 0:
        return
    # Power-of-two box sizes per axis: every group is a regular (n, sy * sx) grid.
    bucket = np.ceil(np.log2(size[live])).astype(np.int64)
    bucket_key = bucket[:, 0] * 64 + bucket[:, 1]
    order = np.argsort(bucket_key, kind="stable")
    live, bucket_key = live[order], bucket_key[order]
    starts = np.flatnonzero(np.r_[True, bucket_key[1:] != bucket_key[:-1]])
    ends = np.r_[starts[1:], len(live)]
    for start, end in zip(starts, ends):
        sx = 1 << int(bucket_key[start] // 64)
        sy = 1 << int(bucket_key[start] % 64)
        dx = np.tile(np.arange(sx), sy)
        dy = np.repeat(np.arange(sy), sx)
        step = max(1, _CHUNK_FRAGMENTS // (sx * sy))
        for chunk_start in range(start, end, step):
            ids = live[chunk_start:min(end, chunk_start + step)]
            px = lo[ids, 0:1].astype(np.int64) + dx
            py = lo[ids, 1:2].astype(np.int64) + dy
            in_box = (px <= hi[ids, 0:1]) & (py <= hi[ids, 1:2])
            ta, tb, tc = a[ids], b[ids], c[ids]
            inv_area = 1.0 / area2[ids][:, None]
            # Barycentric weight of each vertex = signed area of the opposite sub-triangle.
            w0 = ((tb[:, 0:1] - px) * (tc[:, 1:2] - py) - (tb[:, 1:2] - py) * (tc[:, 0:1] - px)) * inv_area
            w1 = ((tc[:, 0:1] - px) * (ta[:, 1:2] - py) - (tc[:, 1:2] - py) * (ta[:, 0:1] - px)) * inv_area
            w2 = 1.0 - w0 - w1
            inside = in_box & (w0 >= -_INSIDE_TOL) & (w1 >= -_INSIDE_TOL) & (w2 >= -_INSIDE_TOL)
            rows, cols = np.nonzero(inside)
            if len(rows) == 0:
                continue
            f = faces[ids]
            iz = (w0[rows, cols] * inv_z[f[rows, 0]] + w1[rows, cols] * inv_z[f[rows, 1]]
                  + w2[rows, cols] * inv_z[f[rows, 2]])
            yield px[rows, cols], py[rows, cols], 1.0 / iz, ids[rows]
