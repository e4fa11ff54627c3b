"""Bounded load on loopback: every frame gets exactly one answer (a result, RESOURCE_EXHAUSTED or
DEADLINE_EXCEEDED), results under load equal those without, and memory stays bounded."""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

import numpy as np

from client import Frame, InferenceParams, Intrinsics, ObjectQuery
from client.convert import frame_to_proto
from client.stubs import pose_estimator_pb2 as pb
from particlepose.bench import loadtest
from particlepose.bench.loadtest import rss_kib, run_load
from service_helpers import BOX, INTRINSICS, render
from service_helpers import scrape

MIB = 1024


def settled_rss_kib() -> int:
    """This process's RSS once garbage is collected and glibc has handed its free heap pages back
    (malloc_trim), so that it counts live memory, not the allocator's high-water mark: the 8
    client threads' and the server's transient buffers otherwise leave tens of MiB resident."""
    gc.collect()
    libc = ctypes.util.find_library("c")
    if libc:
        trim = getattr(ctypes.CDLL(libc), "malloc_trim", None)
        if trim is not None:
            trim(0)
    return rss_kib()


def vga_template(server) -> pb.EstimatePoseRequest:
    """The test view inside a 640 × 480 frame: 0.6 MB of depth per request, so that a server
    that kept anything of each request would show it in its memory."""
    view = render(server)
    depth = np.zeros((480, 640), np.uint16)
    mask = np.zeros((480, 640), bool)
    depth[180:300, 240:400], mask[180:300, 240:400] = view.depth_mm, view.mask
    k = INTRINSICS
    frame = Frame(depth, "mm", Intrinsics(k.fx, k.fy, k.cx + 240, k.cy + 180, 640, 480), [ObjectQuery(BOX, mask)],
                  InferenceParams(particles=4, steps=3))
    return frame_to_proto(frame)


def test_under_load_every_request_gets_exactly_one_answer_equal_to_its_unloaded_result(make_server):
    # A queue of 2 frames against 8 eager clients: refusals are part of the load, not a failure.
    # Without ICP, the depth check or the second look: ICP's nearest-neighbour matches, the check's
    # pixel of a projected point and the second look's explained points can flip on a batch's float32
    # rounding; from the untrained test model's far-off poses that ends somewhere else (or in another
    # order), so results would not compare at 1e-5.
    server = make_server(max_queue_size=2, max_queue_delay_ms=2.0, max_batch_particles=16, max_particles=4,
                         refine=False, verify=False, second_look=False)
    template = vga_template(server)
    target = f"127.0.0.1:{server.port}"
    # The same shape of load first: per-thread allocator arenas and gRPC buffers grow once.
    run_load(target, template, clients=8, requests=4, stream_clients=2)
    report = run_load(target, template, clients=8, requests=12, stream_clients=2, short_deadline_every=4,
                      rss=settled_rss_kib)
    assert report.lost == [] and report.duplicated == [] and report.unexpected == []
    assert report.mismatched == []
    assert sum(report.answers.values()) == report.tried == 96
    assert set(report.answers) == {"OK", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED"}, report.lines()
    # A server that kept each request's frame (0.6 MB as sent, 1.2 MB decoded) would grow by > 50 MiB.
    assert report.rss_after_kib - report.rss_before_kib < 32 * MIB, report.lines()
    metrics = scrape(server)
    assert metrics[("particlepose_queue_depth", ())] == 0 and metrics[("particlepose_active_streams", ())] == 0
    assert server.batcher.queued == 0


def test_the_load_command_prints_its_figures(make_server, objects_dir, capsys):
    # Without ICP and the depth check, for the reason given in the test above: its check that every
    # result equals the unloaded one holds only without them.
    server = make_server(max_queue_size=2, refine=False, verify=False)
    code = loadtest.main(["--target", f"127.0.0.1:{server.port}", "--server-pid", str(os.getpid()),
                          "--objects", str(objects_dir), "--clients", "3", "--requests", "3", "--stream-clients", "1",
                          "--particles", "4", "--steps", "2", "--seeds", "2", "--short-deadline-every", "3",
                          "--rounds", "1"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "requests tried: 9 in" in out and "lost: 0, duplicated: 0" in out and "server RSS: before" in out
    assert "results unlike the unloaded result of their seed: 0" in out
