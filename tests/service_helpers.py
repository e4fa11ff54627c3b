"""Constants and helpers shared by the service tests (fixtures live in conftest.py)."""
from __future__ import annotations

import datetime
import threading
import time
import urllib.request
import ipaddress
from pathlib import Path

import grpc
import numpy as np
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from prometheus_client.parser import text_string_to_metric_families

from client import Frame, InferenceParams, Intrinsics, ObjectQuery
from client.convert import frame_to_proto
from client.stubs import pose_estimator_pb2_grpc as pb_grpc
from model.data.depth_render import PosedMesh
from model.data.depth_render import render as render_meshes
from model.data.pointcloud import CameraIntrinsics
from particlepose.bench.frames import View, render_view

CAMERA = CameraIntrinsics(fx=150.0, fy=150.0, cx=80.0, cy=60.0, width=160, height=120)
INTRINSICS = Intrinsics(CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, CAMERA.width, CAMERA.height)
BOX, CYLINDER = 1, 2


def raw_stub(server) -> pb_grpc.PoseEstimatorStub:
    """A plain generated stub, for what the typed client does not expose (futures, cancel)."""
    return pb_grpc.PoseEstimatorStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))


def box_pose(shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    angle = np.radians(30.0)
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    R = R @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.5), -np.sin(0.5)], [0.0, np.sin(0.5), np.cos(0.5)]])
    return R, np.array([shift, 0.0, 0.35])


def render(server_or_objects, obj_id: int = BOX, shift: float = 0.0) -> View:
    objects = server_or_objects.objects if hasattr(server_or_objects, "objects") else server_or_objects
    return render_view(objects[obj_id].model, *box_pose(shift), CAMERA)


def frame_of(view: View, obj_id: int = BOX, params: InferenceParams = InferenceParams(seed=1),
             request_id: str = "r", **kwargs) -> Frame:
    return Frame(depth=view.depth_mm, depth_unit="mm", intrinsics=INTRINSICS,
                 objects=[ObjectQuery(obj_id, view.mask)], params=params, request_id=request_id, **kwargs)


def two_objects(server) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Depth (uint16 mm) of the box and the cylinder side by side, and each one's visible mask."""
    R, _ = box_pose()
    placed = [(BOX, np.array([-0.035, 0.0, 0.35])), (CYLINDER, np.array([0.035, 0.0, 0.35]))]
    meshes = [PosedMesh.from_pose(server.objects[i].model.vertices, server.objects[i].model.faces, R, t)
              for i, t in placed]
    rendering = render_meshes(meshes, CAMERA)
    depth = np.round(rendering.depth.astype(np.float64) * 1000).astype(np.uint16)
    return depth, {obj_id: rendering.visible_mask(k) for k, (obj_id, _) in enumerate(placed)}


def _certificate(subject: str, key, issuer_key, issuer_name, ca: bool, ip: str | None = None) -> x509.Certificate:
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
               .issuer_name(issuer_name or x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=1)).not_valid_after(now + datetime.timedelta(days=1))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if ip:
        builder = builder.add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(ip))]),
                                        critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def make_pki(folder: Path) -> dict[str, Path]:
    """PEM files: a CA (``ca``) with a server certificate for 127.0.0.1 (``server``,
    ``server_key``) and a client certificate (``client``, ``client_key``); and a second, unrelated
    CA (``rogue_ca``) with a client certificate of its own (``rogue_client``, ``rogue_client_key``)."""
    paths: dict[str, Path] = {}

    def write(name: str, cert: x509.Certificate, key=None) -> None:
        paths[name] = folder / f"{name}.pem"
        paths[name].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        if key is not None:
            paths[f"{name}_key"] = folder / f"{name}.key"
            paths[f"{name}_key"].write_bytes(key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))

    for prefix, leaves in (("", (("server", "127.0.0.1"), ("client", None))), ("rogue_", (("client", None),))):
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca = _certificate(f"{prefix}test CA", ca_key, ca_key, None, ca=True)
        write(f"{prefix}ca", ca)
        for name, ip in leaves:
            key = ec.generate_private_key(ec.SECP256R1())
            write(f"{prefix}{name}", _certificate(f"{prefix}{name}", key, ca_key, ca.subject, ca=False, ip=ip), key)
    return paths


def scrape(server) -> dict[tuple[str, tuple], float]:
    """Every sample of the server's /metrics, keyed by (name, sorted labels)."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics", timeout=10).read().decode()
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


class Gate:
    """Holds the server's model inside each batch until released; counts the requests it ran."""

    def __init__(self, server, fail_once: bool = False):
        self.release = threading.Event()
        self.entered = threading.Event()
        self.ran: list[int] = []
        self.fail_once = fail_once
        self._original = server.estimator.estimate_batch
        server.estimator.estimate_batch = self

    def __call__(self, requests):
        self.entered.set()
        self.release.wait(30)
        self.ran.append(len(requests))
        if self.fail_once:
            self.fail_once = False
            raise RuntimeError("device lost")
        return self._original(requests)


def hold_model(server):
    """Start one call and hold the model inside its batch: ``(gate, stub, request, held call)``."""
    gate = Gate(server)
    stub = raw_stub(server)
    request = frame_to_proto(frame_of(render(server)))
    running = stub.EstimatePose.future(request, timeout=30)
    assert gate.entered.wait(10)
    return gate, stub, request, running


def wait_for(condition, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)
