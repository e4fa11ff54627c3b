"""README's robot-stack example runs as printed, against a real server on a real socket."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from client import PoseClient
from service_helpers import BOX, INTRINSICS, render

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
