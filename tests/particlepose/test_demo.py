"""``make demo`` and the tracking benchmark, end to end on the tiny model."""
from __future__ import annotations

import re

from particlepose import demo
from particlepose.bench import tracking as bench_tracking


def test_demo_prints_ranked_hypotheses_beside_the_true_pose_then_the_modes(checkpoint, objects_dir, capsys):
    code = demo.main(["--checkpoint", str(checkpoint), "--objects", str(objects_dir), "--particles", "5",
                      "--steps", "3", "--torch-threads", "1", "--device", "cpu"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "true     t = [" in out and "box (id 1)" in out
    hypotheses, modes = out.split("\nmode  support")
    row = re.compile(r"^\s+\d+\s+\S+\s+\S+\s+\S+")
    assert [int(line.split()[0]) for line in hypotheses.splitlines() if row.match(line)] == [1, 2, 3, 4, 5]
    assert "ADD mm" in out and "depth f" in out and "selected (rank 1): ADD" in out
    rows = [line.split() for line in modes.splitlines() if row.match(line)]
    assert [int(r[0]) for r in rows] == list(range(1, len(rows) + 1)) and sum(int(r[1]) for r in rows) == 5
    twins = {int(r[0]): r[4] for r in rows}  # "-" or the ranks, comma-separated
    (act,) = [line for line in modes.splitlines() if line.startswith("act on   mode")]
    chosen = act.split(":")[0].split("mode")[1].lstrip("s").replace(" ", "").split(",")
    assert chosen == ["1", *([] if twins[1] == "-" else twins[1].split(","))]


def test_demo_without_the_trained_model_says_what_it_needs(tmp_path, objects_dir, capsys, monkeypatch):
    monkeypatch.setattr(demo, "DEFAULT_CHECKPOINT", tmp_path / "default.safetensors")
    assert demo.main(["--objects", str(objects_dir)]) == 2
    err = capsys.readouterr().err
    assert "default.safetensors not found" in err and "train one or pass --checkpoint" in err


def test_bench_tracking_compares_per_frame_with_tracking(checkpoint, objects_dir, capsys):
    code = bench_tracking.main(["--checkpoint", str(checkpoint), "--objects", str(objects_dir), "--frames", "2",
                                "--rounds", "2", "--particles", "4", "--steps", "6", "--torch-threads", "1",
                                "--device", "cpu"])
    out = capsys.readouterr().out
    assert code == 0, out
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith(("per-frame", "tracking"))}
    assert "full 4" in rows["per-frame"]
    assert "initialised 2" in rows["tracking"]  # each round's stream starts a new track
    assert "warm start 1 steps from t = 0.15" in out
