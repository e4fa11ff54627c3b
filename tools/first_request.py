"""Whether an object's first request costs more than its later ones: a real server on a socket,
one single-object frame of each object of a BOP split, sent in ``--passes`` passes over the
objects; prints each pass's mean, median and largest time a request as the client sees it.

    python tools/first_request.py --data ../shared/data/ycbv_real_dev --model ycbv [--runtime torch]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from client import InferenceParams, PoseClient
from model.inference.estimator import RUNTIMES
from particlepose.bench.service import single_object_frames
from server.app import PoseServer
from server.settings import ServerConfig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--model", default="default", help="a model bundle")
    p.add_argument("--runtime", choices=RUNTIMES, default="auto")
    p.add_argument("--passes", type=int, default=3)
    args = p.parse_args(argv)
    first_frame: dict[int, object] = {}
    for frame in single_object_frames(args.data, args.split, 10_000, InferenceParams(seed=0)):
        first_frame.setdefault(frame.objects[0].object_id, frame)
    server = PoseServer(ServerConfig(port=0, metrics_port=-1, model=args.model, runtime=args.runtime,
                                     log_level="WARNING"))
    server.start()
    try:
        with PoseClient(f"127.0.0.1:{server.port}", timeout=600) as client:
            client.wait_until_serving(timeout=1800)
            print("| pass | objects | mean ms | median ms | max ms |\n|---|---|---|---|---|")
            for n in range(1, args.passes + 1):
                ms = []
                for frame in first_frame.values():
                    start = time.perf_counter()
                    result = client.estimate(frame)
                    ms.append((time.perf_counter() - start) * 1e3)
                    if not result.objects[0].ok:
                        raise RuntimeError(f"object {frame.objects[0].object_id}: {result.objects[0].message}")
                label = "1 (each object's first request)" if n == 1 else str(n)
                print(f"| {label} | {len(ms)} | {statistics.mean(ms):.1f} | {statistics.median(ms):.1f} | {max(ms):.1f} |",
                      flush=True)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
