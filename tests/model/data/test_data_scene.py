"""Scene sampling: where the camera, the target, the clutter and the occluders go."""
import math
from pathlib import Path

import numpy as np
import pytest

from model.data.objects import load_models
from model.data.scene import SceneConfig, look_at, sample_scene

ASSETS = Path(__file__).resolve().parents[3] / "assets" / "objects"


@pytest.fixture(scope="module")
def models():
    return load_models(ASSETS)


def test_look_at_is_an_opencv_camera():
    R, t = look_at(np.array([0.0, -1.0, 0.5]), np.zeros(3))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ np.zeros(3) + t, [0.0, 0.0, math.hypot(1.0, 0.5)], atol=1e-12)
    assert (R @ [0.0, 0.0, 1.0])[1] < 0  # world up appears towards the image top (-y)


def test_hemisphere_scene_stands_objects_on_the_table(models):
    config = SceneConfig(distance_m=(0.7, 0.9), elevation_deg=(20.0, 60.0), clutter=3, occluders=2)
    target, others = models[1], [m for i, m in models.items() if i != 1]
    for seed in range(5):
        scene = sample_scene(target, others, config, np.random.default_rng(seed))
        assert scene.placements[0].obj_id == 1 and scene.plane is not None
        camera_in_world = -scene.R_w2c.T @ scene.t_w2c
        assert camera_in_world[2] > 0
        ids = [p.obj_id for p in scene.placements]
        clutter = [i for i in ids[1:] if i is not None]
        assert len(set(clutter)) == len(clutter) and 1 not in clutter
        for placement in scene.placements:
            # Back to the table frame: every mesh rests on z = 0 and stands upright.
            R_world = scene.R_w2c.T @ placement.R
            t_world = scene.R_w2c.T @ (placement.t - scene.t_w2c)
            z = placement.vertices @ R_world[2] + t_world[2]
            assert z.min() == pytest.approx(0.0, abs=1e-7)
            np.testing.assert_allclose(R_world[:, 2], [0, 0, 1], atol=1e-9)
        offset = camera_in_world - np.array([0.0, 0.0, target.bbox_size[2] / 2])  # from the target centre
        assert 0.7 - 1e-9 <= np.linalg.norm(offset) <= 0.9 + 1e-9
        elevation = math.degrees(math.asin(offset[2] / np.linalg.norm(offset)))
        assert 20.0 - 1e-6 <= elevation <= 60.0 + 1e-6


def test_sphere_scene_has_no_table_and_keeps_meshes_in_front(models):
    config = SceneConfig(views="sphere", clutter=4, occluders=2)
    scene = sample_scene(models[2], list(models.values())[2:], config, np.random.default_rng(0), near=0.1)
    assert scene.plane is None and scene.R_w2c is None
    assert any(p.obj_id is None for p in scene.placements)
    for placement in scene.placements:
        assert (placement.vertices @ placement.R[2] + placement.t[2]).min() >= 0.1


def test_scene_config_names_the_bad_field():
    with pytest.raises(ValueError, match="views"):
        SceneConfig(views="cube")
    with pytest.raises(ValueError, match="distance_m"):
        SceneConfig(distance_m=(1.0, 0.5))
    with pytest.raises(ValueError, match="clutter"):
        SceneConfig(clutter=-1)


def test_backdrops_add_walls_that_are_never_annotated(models):
    target, others = models[1], [m for i, m in models.items() if i != 1]
    counts = {}
    for backdrop in ("table", "bin", "wall", "none"):
        config = SceneConfig(clutter=0, occluders=0, backdrop=backdrop, distance_m=(0.8, 0.9))
        scene = sample_scene(target, others, config, np.random.default_rng(4))
        walls = [p for p in scene.placements if p.obj_id is None]
        counts[backdrop] = len(walls)
        assert (scene.plane is None) == (backdrop == "none")
        for wall in walls:  # standing on the table (z >= 0 in the table frame)
            world = (wall.vertices @ wall.R.T + wall.t - scene.t_w2c) @ scene.R_w2c
            assert world[:, 2].min() > -1e-9
    assert counts == {"table": 0, "bin": 4, "wall": 1, "none": 0}
    with pytest.raises(ValueError, match="backdrop"):
        SceneConfig(backdrop="shelf")
