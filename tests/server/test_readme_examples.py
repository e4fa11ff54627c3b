"""README's robot-stack example runs as printed, against a real server on a real socket."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from client import InferenceParams, PoseClient
from client.types import Mode, ObjectResult
from service_helpers import BOX, INTRINSICS, frame_of, render

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_function(name: str) -> str:
    """The source of README's ``def name(...)``, up to the first line back at column 0 after it."""
    (block,) = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), re.S) if f"def {name}(" in b]
    lines, body = block.split("\n"), []
    for i, line in enumerate(lines):
        if i > 0 and line and not line[0].isspace() and not line.startswith(("def ", "from ", "import ")):
            break
        body.append(line)
    return "\n".join(body)


def test_the_robot_stack_example_turns_a_frame_into_4x4_transforms(server):
    scope: dict = {}
    exec(readme_function("estimate_poses"), scope)  # noqa: S102 - the project's own README
    view = render(server)
    K = np.array([[INTRINSICS.fx, 0, INTRINSICS.cx], [0, INTRINSICS.fy, INTRINSICS.cy], [0, 0, 1]])
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        poses = scope["estimate_poses"](client, view.depth_mm, K, {BOX: view.mask, 99: view.mask})
    assert set(poses) == {BOX}  # the unknown object 99 fails alone and is left out
    T = poses[BOX]
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert 0.0 < T[2, 3] < 2.0  # metres in front of the camera


def _mode(rank: int, R: np.ndarray, t: np.ndarray, twins: tuple[int, ...]) -> Mode:
    return Mode(R=R, t=t, rank=rank, rank_key=float(rank), hypothesis_rank=rank, support=1, fit_residual=0.002,
                free_space_violation=0.0, indistinguishable_from=twins)


def _with_modes(modes: list[Mode]) -> ObjectResult:
    from client.types import Hypothesis
    import grpc

    first = modes[0]
    best = Hypothesis(R=first.R, t=first.t, score_norm=1.0, latent_distance=0.01, rank=1)
    return ObjectResult(BOX, 0, grpc.StatusCode.OK, "", [best], modes=modes)


def test_the_modes_example_chooses_among_indistinguishable_modes_and_finds_a_grasp_for_all():
    scope: dict = {}
    exec(readme_function("choose_pose"), scope)  # noqa: S102 - the project's own README
    t = np.array([0.0, 0.0, 0.5])
    turn = np.diag([-1.0, -1.0, 1.0])  # half a turn about the object's z axis
    far = np.diag([1.0, -1.0, -1.0])  # a third mode, not indistinguishable from the first
    o = _with_modes([_mode(1, np.eye(3), t, (2,)), _mode(2, turn, t, (1,)), _mode(3, far, t, ())])
    np.testing.assert_array_equal(scope["choose_pose"](o), o.best.matrix)  # no colour: the first mode
    likes_turned = lambda R, t: -np.abs(R - turn).sum()  # noqa: E731 - a stand-in for a colour check
    chosen = scope["choose_pose"](o, likes_turned)
    np.testing.assert_array_equal(chosen[:3, :3], turn)  # never the third mode: the depth ruled it out
    corner, centre = np.eye(4), np.eye(4)
    corner[:3, 3] = [0.04, 0.02, 0.0]  # moves 9 cm under the half turn
    centre[:3, 3] = [0.0, 0.0, 0.03]  # on the turn's axis: the same whichever mode is true
    np.testing.assert_array_equal(scope["grasp_for_all"](o, [corner, centre]), o.best.matrix @ centre)
    assert scope["grasp_for_all"](o, [corner]) is None


def test_the_modes_example_runs_on_a_real_response(server):
    scope: dict = {}
    exec(readme_function("choose_pose"), scope)  # noqa: S102 - the project's own README
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        o = client.estimate(frame_of(render(server), params=InferenceParams(particles=8, steps=4, seed=0))).objects[0]
    np.testing.assert_array_equal(scope["choose_pose"](o), o.best.matrix)
    H = scope["choose_pose"](o, lambda R, t: float(t[2]))
    assert any(np.array_equal(H[:3, 3], m.t) for m in o.modes)


def test_the_grasp_example_holds_for_every_turn_about_a_free_axis():
    from client.types import Axis

    scope: dict = {}
    exec(readme_function("choose_pose"), scope)  # noqa: S102 - the project's own README
    can = Mode(R=np.eye(3), t=np.array([0.0, 0.0, 0.5]), rank=1, rank_key=1.0, hypothesis_rank=1, support=1,
               fit_residual=0.002, free_space_violation=0.0, indistinguishable_from=(),
               free_axis=Axis(np.array([0.0, 0.0, 1.0]), np.array([0.01, 0.0, 0.0])))
    o = _with_modes([can])
    on_axis, off_axis = np.eye(4), np.eye(4)
    on_axis[:3, 3] = [0.01, 0.0, 0.04]  # on the axis: the same point whichever turn is true
    off_axis[:3, 3] = [0.03, 0.0, 0.04]  # 2 cm off it: swept round a circle by the turns
    assert scope["grasp_for_all"](o, [off_axis]) is None
    np.testing.assert_array_equal(scope["grasp_for_all"](o, [off_axis, on_axis]), o.best.matrix @ on_axis)
