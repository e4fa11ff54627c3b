"""tools/memory_estimate.py, whose table deploy/README.md's GPU memory figures come from: it must count
real allocations, and see at least the tensors that are certainly alive at once."""
from __future__ import annotations

import importlib.util

import pytest
import torch

from deploy_helpers import REPO
from model.network.config import tiny
from model.inference.estimator import PoseEstimator
from model.network.score_model import ScoreModel

MIB = 1024 * 1024


def load_tool():
    spec = importlib.util.spec_from_file_location("memory_estimate", REPO / "tools" / "memory_estimate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_peak_counts_the_largest_live_set_not_the_total():
    tool = load_tool()

    def work():
        a = torch.ones(8 * MIB, dtype=torch.uint8)
        del a  # freed before b: the peak is a alone, not a + b
        b = torch.ones(4 * MIB, dtype=torch.uint8)
        return b

    peak = tool.peak_allocated_bytes(work)
    assert 8 * MIB <= peak < 9 * MIB


@pytest.fixture
def one_thread():
    # Memory does not depend on the thread count; one thread keeps this test from stalling on a
    # machine whose cores are busy (torch's thread pool waits on preempted threads).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_batch_peak_covers_one_encoder_chunk_and_grows_with_particles(one_thread):
    tool = load_tool()
    config = tiny()
    model = ScoreModel(config)
    estimator = PoseEstimator(model, device="cpu", encoder_batch=4)
    obj = tool.sphere_object(points=512)
    tool.batch_peak(estimator, 2, obj)  # the object's one-off distance field stays out, as in the tool's table
    small, large = tool.batch_peak(estimator, 1, obj), tool.batch_peak(estimator, 32, obj)
    # The stem on one chunk (VNLinearReLU.mean_over_neighbours) holds its input edge features,
    # (chunk, N, k, 3, 3), while each neighbour's d·x' and |d|², (chunk, N, k, 2 stem), make its
    # coefficients: float32, alive at once.
    e = config.encoder
    chunk = torch.randn(estimator.encoder_batch, config.cloud.points, 3)
    stem = chunk.shape[0] * config.cloud.points * e.knn * (3 * 3 + 2 * e.stem_channels) * 4
    with torch.inference_mode():
        encoded = tool.peak_allocated_bytes(lambda: model.encode(chunk))
    assert encoded >= stem
    # 32 particles' renders are encoded 4 clouds a call: the batch holds one chunk's encoding at least.
    assert large >= encoded
    # 32 renders of (N, 3) against 1, and their latents: more particles, more memory.
    assert large > small
