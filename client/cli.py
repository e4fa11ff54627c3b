"""``particlepose-client``: estimate poses from files through a running server.

    particlepose-client estimate --depth D.png --mask M.png --object 1 --intrinsics fx,fy,cx,cy [--show-modes]
    particlepose-client estimate --depth D.png --box X,Y,W,H --object 1 --intrinsics fx,fy,cx,cy [--return-mask M.png]
    particlepose-client stream --bop-scene DATASET/test/000001 --output results.csv --track [--boxes visib]
    particlepose-client objects | info
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from client.api import PoseClient, PoseServiceError, TlsConfig
from client.bop import BOX_FIELDS, SceneFrame, csv_rows, read_png, read_scene, write_csv
from client.convert import SELECTIONS, object_info_to_dict, result_to_dict
from client.overlay import draw_overlay
from client.types import Box, Frame, InferenceParams, Intrinsics, ObjectQuery, ObjectResult, TrackingOptions

TOKEN_ENV = "PARTICLEPOSE_AUTH_TOKEN"  # the variable the server reads too


def _add_params(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("inference (unset: the server's defaults)")
    group.add_argument("--particles", type=int, default=0)
    group.add_argument("--steps", type=int, default=0)
    group.add_argument("--render-interval", type=int, default=0, help="re-render every k-th step")
    group.add_argument("--selection", choices=tuple(SELECTIONS))
    group.add_argument("--hypotheses", type=int, help="hypotheses per object (0: all particles)")
    group.add_argument("--seed", type=int)
    group.add_argument("--modes", type=int, default=0,
                       help="modes per object: the poses the depth tells apart (0: the server's default)")


def _params(args: argparse.Namespace) -> InferenceParams:
    return InferenceParams(particles=args.particles, steps=args.steps, render_interval=args.render_interval,
                           selection=args.selection, num_hypotheses=args.hypotheses, seed=args.seed,
                           max_modes=args.modes)


def _box(text: str) -> Box:
    """``--box``'s value; argparse reports the reason of a bad one."""
    try:
        return Box.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="particlepose-client", description=__doc__.splitlines()[0])
    parser.add_argument("--target", default="127.0.0.1:50051", help="server host:port (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=120.0, help="deadline of a call in seconds")
    parser.add_argument("--tls-ca", type=Path, help="CA bundle that verifies the server (turns on TLS)")
    parser.add_argument("--tls-cert", type=Path, help="client certificate, for servers that ask for one")
    parser.add_argument("--tls-key", type=Path, help="the client certificate's key")
    parser.add_argument("--tls-server-name", help="name to check the server certificate against")
    parser.add_argument("--auth-token-file", type=Path,
                        help=f"file holding the server's bearer token (default: ${TOKEN_ENV}, if set)")
    sub = parser.add_subparsers(dest="command", required=True)

    est = sub.add_parser("estimate", help="one frame from files, results as JSON (or the modes to act on)")
    est.add_argument("--depth", type=Path, required=True, help="depth image: 16-bit PNG, or .npy (uint16 or float)")
    est.add_argument("--depth-unit", choices=("mm", "m"), default="mm", help="unit of depth × scale (default: mm)")
    est.add_argument("--depth-scale", type=float, default=1.0, help="BOP depth_scale (default: 1)")
    region = est.add_mutually_exclusive_group(required=True)
    region.add_argument("--mask", type=Path, action="append", help="visible mask PNG, one per --object")
    region.add_argument("--box", type=_box, action="append", metavar="X,Y,W,H",
                        help="a detector's box in pixels (top-left corner and size, BOP's bbox_visib), one per "
                             "--object, in place of --mask: the server segments it by depth (a corner left of or "
                             "above the image: --box=-5,0,40,30)")
    est.add_argument("--object", type=int, action="append", required=True, help="object id, one per --mask or --box")
    est.add_argument("--return-mask", type=Path, action="append", metavar="PATH",
                     help="PNG of the mask the server estimated from (after the box segmentation and the mask "
                          "cleaning), one per --object")
    est.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy in pixels")
    est.add_argument("--request-id", default="")
    est.add_argument("--output", type=Path, help="JSON file (default: stdout, without --show-modes)")
    est.add_argument("--overlay", type=Path, help="PNG of the selected poses drawn on the depth image")
    est.add_argument("--show-modes", action="store_true",
                     help="print each object's modes to act on, as text, instead of the JSON (--output still "
                          "writes it): the first mode and those the depth cannot tell from it")
    _add_params(est)

    stream = sub.add_parser("stream", help="stream a BOP scene's frames, results as a BOP CSV")
    stream.add_argument("--bop-scene", type=Path, required=True, help="a BOP scene folder (e.g. DATASET/test/000001)")
    stream.add_argument("--output", type=Path, required=True, help="BOP results CSV")
    stream.add_argument("--max-frames", type=int, help="stop after this many images")
    stream.add_argument("--track", action="store_true", help="warm-start each frame from the previous poses")
    stream.add_argument("--boxes", choices=tuple(BOX_FIELDS),
                        help="send each object's box from scene_gt_info.json (bbox_visib or bbox_obj) instead of "
                             "its mask")
    stream.add_argument("--start-time", type=float, default=0.0, help="warm start's diffusion time (0: server's)")
    stream.add_argument("--tracking-steps", type=int, default=0, help="warm start's steps (0: server's)")
    stream.add_argument("--lost-score-ratio", type=float, default=0.0, help="0: server's")
    stream.add_argument("--lost-fit-ratio", type=float, default=0.0, help="0: server's")
    _add_params(stream)

    sub.add_parser("objects", help="the server's objects and their near-symmetries, as JSON")
    sub.add_parser("info", help="the server's model, limits and defaults, as JSON")
    return parser


def _read_depth(path: Path) -> np.ndarray:
    if path.suffix == ".npy":
        return np.load(path)
    return read_png(path)


def _numbers(v: np.ndarray, decimals: int, sign: bool = False) -> str:
    """``v``'s numbers with ``decimals`` decimals, space-separated."""
    # Rounded first, and + 0.0, so that a value a hair below zero prints as 0.0 rather than -0.0.
    return " ".join(format(x, f"{'+' if sign else ''}.{decimals}f") for x in np.round(v, decimals) + 0.0)


def modes_text(obj: ObjectResult) -> list[str]:
    """The lines ``estimate --show-modes`` prints for one object: its first set
    (:attr:`ObjectResult.first_set`), each mode's pose (t in mm, R row by row), fit residual and
    support, and what max_modes left out of the set."""
    head = f"object {obj.object_id} instance {obj.instance}"
    if not obj.ok:
        return [f"{head}: {obj.code.name}: {obj.message}"]
    if not obj.modes:
        return [f"{head}: no modes (a server before protocol revision 5)"]
    chosen = obj.first_set
    lines = [f"{head}: act on {len(chosen)} of {len(obj.modes)} modes, which the depth cannot tell apart"
             if len(chosen) > 1 else f"{head}: act on mode 1 of {len(obj.modes)}"]
    for m in chosen:
        lines.append(f"  mode {m.rank}: support {m.support}, fit residual {m.fit_residual * 1000:.2f} mm, "
                     f"t = [{_numbers(m.t * 1000, 1)}] mm, R = [{'; '.join(_numbers(row, 4, True) for row in m.R)}]")
        if m.free_axis is not None:
            lines.append(f"    every turn about the axis along [{_numbers(m.free_axis.direction, 3, True)}] "
                         f"through [{_numbers(m.free_axis.point * 1000, 1)}] mm (object frame) fits as well")
    left_out = chosen[0].indistinguishable_left_out
    if left_out:
        lines.append(f"  {left_out} more indistinguishable mode{'s' if left_out > 1 else ''} left out by max_modes")
    return lines


def _estimate(client: PoseClient, args: argparse.Namespace) -> int:
    regions = args.box or args.mask
    if len(regions) != len(args.object):
        raise SystemExit(f"particlepose-client: give one {'--box' if args.box else '--mask'} per --object")
    if args.return_mask and len(args.return_mask) != len(args.object):
        raise SystemExit("particlepose-client: give one --return-mask per --object")
    depth = _read_depth(args.depth)
    if depth.ndim != 2:
        raise SystemExit(f"particlepose-client: {args.depth} is not a single-channel depth image")
    intrinsics = Intrinsics.parse(args.intrinsics, width=depth.shape[1], height=depth.shape[0])
    counts: dict[int, int] = {}
    queries = []
    for obj_id, region in zip(args.object, regions):
        where = {"box": region} if args.box else {"mask": read_png(region)}
        queries.append(ObjectQuery(object_id=obj_id, instance=counts.get(obj_id, 0),
                                   return_mask=bool(args.return_mask), **where))
        counts[obj_id] = counts.get(obj_id, 0) + 1
    frame = Frame(depth=depth, depth_unit=args.depth_unit, depth_scale=args.depth_scale, intrinsics=intrinsics,
                  objects=queries, params=_params(args), request_id=args.request_id)
    result = client.estimate(frame)
    text = json.dumps(result_to_dict(result), indent=2)
    if args.output:
        args.output.write_text(text + "\n")
    if args.show_modes:
        print("\n".join(line for o in result.objects for line in modes_text(o)))
    elif not args.output:
        print(text)
    for obj, path in zip(result.objects, args.return_mask or []):
        if obj.mask is None:
            print(f"particlepose-client: object {obj.object_id} instance {obj.instance}: no mask came back "
                  f"({obj.code.name}); {path} not written", file=sys.stderr)
        else:
            Image.fromarray(obj.mask.astype(np.uint8) * 255).save(path)
    if args.overlay:
        infos = {o.object_id: o for o in client.list_objects()}
        poses = [(infos[o.object_id], o.best) for o in result.objects if o.best is not None]
        metres = depth.astype(np.float64) * args.depth_scale * (1e-3 if args.depth_unit == "mm" else 1.0)
        draw_overlay(metres, intrinsics, poses).save(args.overlay)
    return 0 if all(o.ok for o in result.objects) else 3


def _stream(client: PoseClient, args: argparse.Namespace) -> int:
    tracking = TrackingOptions(warm_start=True, start_time=args.start_time, steps=args.tracking_steps,
                               lost_score_ratio=args.lost_score_ratio, lost_fit_ratio=args.lost_fit_ratio) \
        if args.track else None
    pending: deque[SceneFrame] = deque()  # sent, not yet answered: answers come in order

    def frames() -> Iterator[Frame]:
        for scene in read_scene(args.bop_scene, _params(args), args.max_frames, args.boxes):
            pending.append(scene)
            yield scene.frame

    rows, images, failed = [], 0, 0
    for result in client.stream(frames(), tracking):
        scene = pending.popleft()
        images += 1
        if not result.ok:
            print(f"image {scene.im_id}: {result.code.name}: {result.message}", file=sys.stderr)
            failed += 1
            continue
        for obj in result.objects:
            if not obj.ok:
                print(f"image {scene.im_id} object {obj.object_id}: {obj.code.name}: {obj.message}", file=sys.stderr)
        rows.extend(csv_rows(scene, result, result.timing.total_ms / 1e3))
    write_csv(args.output, rows)
    print(f"{len(rows)} estimates from {images} images written to {args.output}", file=sys.stderr)
    return 0 if failed == 0 else 3


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tls = None
    if args.tls_ca or args.tls_cert:
        tls = TlsConfig(ca=args.tls_ca, cert=args.tls_cert, key=args.tls_key, server_name=args.tls_server_name)
    token = os.environ.get(TOKEN_ENV) or None
    if args.auth_token_file:
        try:
            token = args.auth_token_file.read_text().strip()
        except OSError as e:
            raise SystemExit(f"particlepose-client: --auth-token-file: cannot read {args.auth_token_file} "
                             f"({e.strerror})") from None
    try:
        with PoseClient(args.target, tls=tls, timeout=args.timeout, token=token) as client:
            if args.command == "estimate":
                return _estimate(client, args)
            if args.command == "stream":
                return _stream(client, args)
            if args.command == "objects":
                objects = client.list_objects()
                print(json.dumps([object_info_to_dict(o) for o in objects], indent=2))
                return 0
            info = client.server_info()
            print(json.dumps({"server_version": info.server_version, "model": info.model_name,
                              "model_version": info.model_version, "device": info.device,
                              "limits": info.limits.__dict__, "defaults": info.defaults.__dict__,
                              # null where a lost ratio is infinite (that rule never calls a track
                              # lost): JSON has no infinity
                              "tracking_defaults": {k: None if v == math.inf else v
                                                    for k, v in info.tracking_defaults.__dict__.items()},
                              "protocol_revision": info.protocol_revision,
                              "mode_tolerances": info.mode_tolerances.__dict__ if info.mode_tolerances else None,
                              "objects": [o.name for o in info.objects]}, indent=2))
            return 0
    except PoseServiceError as e:
        print(f"particlepose-client: {e}", file=sys.stderr)
        for v in e.violations:
            print(f"  {v.field}: {v.description}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
