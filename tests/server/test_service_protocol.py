"""The protocol's stubs match the .proto, and the client stands alone (no torch, no model/ or
server/ imports)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from client.convert import pose_from_proto, pose_to_proto
from client.stubs import pose_estimator_pb2 as pb

REPO = Path(__file__).resolve().parents[2]


def test_committed_stubs_match_the_proto(tmp_path):
    subprocess.run([sys.executable, str(REPO / "proto" / "generate.py"), "--out", str(tmp_path)], check=True,
                   capture_output=True)
    committed = REPO / "client" / "stubs"
    generated = sorted(p.name for p in tmp_path.iterdir())
    assert generated == ["pose_estimator_pb2.py", "pose_estimator_pb2.pyi", "pose_estimator_pb2_grpc.py"]
    for name in generated:
        assert (tmp_path / name).read_bytes() == (committed / name).read_bytes(), (
            f"client/stubs/{name} differs from what proto/particlepose/v1/pose_estimator.proto generates; "
            "run: python proto/generate.py"
        )


def test_the_service_has_the_four_rpcs_with_their_streaming_shapes():
    service = pb.DESCRIPTOR.services_by_name["PoseEstimator"]
    assert service.full_name == "particlepose.v1.PoseEstimator"
    shapes = {m.name: (m.client_streaming, m.server_streaming) for m in service.methods}
    assert shapes == {"EstimatePose": (False, False), "StreamEstimatePose": (True, True),
                      "ListObjects": (False, False), "GetServerInfo": (False, False)}


def test_client_imports_without_torch_model_or_server():
    code = (
        "import sys\n"
        "for name in ('torch', 'model', 'server'):\n"
        "    sys.modules[name] = None  # any import of these now raises ImportError\n"
        "import numpy as np\n"
        "import client, client.cli, client.overlay, client.bop\n"
        "from client.convert import frame_to_proto\n"
        "f = client.Frame(np.zeros((4, 5), np.uint16), 'mm', client.Intrinsics(1, 1, 2, 2, 5, 4),\n"
        "                 [client.ObjectQuery(1, np.ones((4, 5), bool))])\n"
        "msg = frame_to_proto(f)\n"
        "assert len(msg.depth.data) == 40 and msg.objects[0].mask.png\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_pose_round_trips_row_major():
    R = np.arange(9, dtype=np.float64).reshape(3, 3)
    msg = pose_to_proto(R, np.array([1.0, 2.0, 3.0]))
    assert list(msg.rotation[:3]) == [0.0, 1.0, 2.0]  # first row first
    R2, t2 = pose_from_proto(msg)
    np.testing.assert_array_equal(R2, R)
    np.testing.assert_array_equal(t2, [1.0, 2.0, 3.0])
