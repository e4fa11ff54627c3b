"""``particlepose bench-tracking --data``: BOP videos streamed per frame and as tracking, on the tiny model."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from particlepose.commands import main as cli
from particlepose.bench import tracking as bench_tracking


@pytest.fixture(scope="module")
def videos(tmp_path_factory, objects_dir) -> Path:
    """A BOP test split of the service's two objects: 2 scenes (one per target) of 2 images,
    each image the target and one other object, at a quarter of a Linemod camera."""
    out = tmp_path_factory.mktemp("videos")
    camera = ["--fx", "143.1", "--fy", "143.4", "--cx", "81.3", "--cy", "60.5", "--width", "160", "--height", "120"]
    assert cli(["make-dataset", "--objects", str(objects_dir), "--out", str(out), "--split", "test",
                "--images-per-object", "2", "--seed", "2", "--obj-ids", "1", "2", "--clutter", "1",
                "--distance", "0.5", "0.6", *camera]) == 0
    return out


def test_bench_tracking_streams_bop_videos_in_both_modes(checkpoint, videos, tmp_path, capsys):
    code = bench_tracking.main(["--checkpoint", str(checkpoint), "--data", str(videos), "--scenes", "1", "2",
                                "--max-frames", "2", "--particles", "4", "--steps", "6", "--torch-threads", "1",
                                "--device", "cpu", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0, out
    table = {line.split()[0]: line for line in out.splitlines() if line.startswith(("per-frame", "tracking"))}
    assert set(table) == {"per-frame", "tracking"}
    report = json.loads((tmp_path / "bench_tracking.json").read_text())
    # Every object with a visible mask in every image of the two scenes, scored once per mode.
    truth = {(s, i, o) for s in (1, 2) for i, o in objects_in(videos / "test" / f"{s:06d}")}
    assert len(truth) == 8
    rows = {r["mode"]: r for r in report["rows"]}
    assert set(rows) == {"per-frame", "tracking"}
    for mode, row in rows.items():
        assert row["frames"] == 4 and row["objects"] == 8
        assert sum(row["states"].values()) == 8
        assert {(o["scene_id"], o["im_id"], o["obj_id"]) for o in report["objects"] if o["mode"] == mode} == truth
        for key in ("inference_ms_per_object", "total_ms_per_object", "client_ms_per_object"):
            assert row[key] > 0
        assert row["inference_ms_per_object"] <= row["total_ms_per_object"]
        assert 0.0 <= row["accuracy"] <= row["accuracy_up_to_shape"] <= 1.0
        # A right first pose is in the first set; the set may hold the truth where the first is a twin.
        assert row["accuracy"] <= row["set_accuracy"] <= 1.0
        assert all(o["set_correct"] for o in report["objects"] if o["mode"] == mode and o["correct"])
        assert 0 <= row["lost_right_again"] <= row["lost"]
    assert set(rows["per-frame"]["states"]) <= {"full", "failed"}
    # Each scene's stream starts its tracks afresh; its later frames warm-start (or recover).
    assert rows["tracking"]["states"].get("initialised", 0) >= 2
    assert rows["tracking"]["states"].get("tracked", 0) + rows["tracking"]["states"].get("recovered", 0) >= 1
    assert {(s["scene_id"], s["mode"]) for s in report["scenes"]} == {(s, m) for s in (1, 2) for m in rows}


def objects_in(scene: Path) -> list[tuple[int, int]]:
    """(image id, object id) of every ground-truth instance with a non-empty visible mask."""
    from model.data.bop import read_mask, read_scene_gt

    return [(im_id, g.obj_id) for im_id, gts in read_scene_gt(scene / "scene_gt.json").items()
            for k, g in enumerate(gts) if read_mask(scene / "mask_visib" / f"{im_id:06d}_{k:06d}.png").any()]
