"""Fixtures for the tests of the service, its client and its benchmarks: a tiny random model,
two small objects, a running server on 127.0.0.1, and rendered frames of the objects.

Everything is small (tiny model, 4 particles × 5 steps, 160×120 images) so that the whole
suite runs in well under two minutes on two shared cores.
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from client import PoseClient
from model.network.checkpoint import save_checkpoint
from model.network.config import tiny
from model.data.objects import ContinuousSymmetry, make_object, save_models
from model.network.score_model import ScoreModel
from server.app import PoseServer
from server.settings import ServerConfig

from service_helpers import BOX, CYLINDER, make_pki

# Several threads per torch operator fight over two shared cores and run many times slower.
torch.set_num_threads(1)




@pytest.fixture(autouse=True)
def _restore_logging():
    """The commands under test configure the root logger; put it back after each test."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(ScoreModel(tiny()), tmp_path_factory.mktemp("model") / "tiny", {"step": 0})


@pytest.fixture(scope="session")
def objects_dir(tmp_path_factory) -> Path:
    """A BOP models folder: a 6×4×3 cm box (id 1) and a cylinder (id 2, symmetric about z)."""
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    cyl = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=24)
    folder = tmp_path_factory.mktemp("objects")
    save_models(folder, [
        make_object(BOX, "box", box.vertices, box.faces),
        make_object(CYLINDER, "cylinder", cyl.vertices, cyl.faces,
                    symmetries_continuous=(ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3)),)),
    ])
    return folder


@pytest.fixture(scope="session")
def pki(tmp_path_factory) -> dict[str, Path]:
    """Certificates for TLS and mutual TLS, see :func:`service_helpers.make_pki`."""
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="session")
def base_config(checkpoint, objects_dir) -> ServerConfig:
    return ServerConfig(
        port=0, metrics_port=0, checkpoint=str(checkpoint), objects=str(objects_dir), device="cpu",
        torch_threads=1, default_particles=4, default_steps=5, max_queue_delay_ms=1.0, grace_s=2.0,
        min_scene_points=8, log_level="WARNING", latent_cache=False,
        # The untrained test model's poses leave most clouds partly unexplained, so a second look
        # would run a second estimate at random and the encode counts checked here would vary.
        second_look=False,
    )


@pytest.fixture
def make_server(base_config) -> Iterator:
    """``make_server(start=True, **config overrides)``; every server made is stopped afterwards."""
    made: list[PoseServer] = []

    def make(start: bool = True, **overrides) -> PoseServer:
        server = PoseServer(dataclasses.replace(base_config, **overrides))
        made.append(server)
        if start:
            server.start()
            assert server.ready.wait(30), "the server did not warm up"
        return server

    yield make
    for server in made:
        server.stop(grace=0)


@pytest.fixture(scope="module")
def server(base_config) -> Iterator[PoseServer]:
    """One shared server for tests that do not change its state."""
    s = PoseServer(base_config)
    s.start()
    assert s.ready.wait(30)
    yield s
    s.stop(grace=0)


@pytest.fixture
def client(server) -> Iterator[PoseClient]:
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as c:
        yield c
