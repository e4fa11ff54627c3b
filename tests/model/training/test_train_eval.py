"""Training and evaluation end to end on a tiny BOP dataset written by make-dataset."""
import json
import os
import socket
import subprocess
import sys
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from model.network.checkpoint import load_checkpoint, save_checkpoint
from particlepose.commands import main as cli
from model.network.config import tiny
from model.data.bop import iter_targets
from model.data.objects import load_models
from model.evaluation.records import load_records, read_csv, write_csv
from model.evaluation.report import summarise
from model.evaluation.pose_errors import ACC_THRESHOLD, pose_error, recall
from model.network.score_model import ScoreModel
from model.training.train import TrainConfig, Trainer, fit, make_batch
from model.training.train_data import BopScenes
from model.inference.verify import VerifyConfig

ROOT = Path(__file__).resolve().parents[3]


def test_training_steps_reduce_the_loss_on_a_fixed_batch(dataset):
    torch.manual_seed(0)
    source = BopScenes(dataset, "train", progress=False)
    model = ScoreModel(tiny())
    from model.data.objects import object_cloud

    objects = {k: object_cloud(o, model.config.cloud.object_points) for k, o in source.objects.items()}
    trainer = Trainer(model, objects, TrainConfig(steps=40, lr=3e-3, warmup_steps=1, scenes_per_step=4))
    rng = np.random.default_rng(0)
    batch = make_batch([source.sample(rng) for _ in range(4)], model.config.cloud.points, model.config.cloud.unit_m, rng)
    before = trainer.validate([batch])
    for step in range(40):
        trainer.train_step(batch, torch.Generator().manual_seed(step))
    after = trainer.validate([batch])
    assert after["trans"] + after["rot"] < 0.8 * (before["trans"] + before["rot"])


def test_fit_checkpoints_and_resumes(dataset, tmp_path):
    source = BopScenes(dataset, "train", progress=False)
    config = TrainConfig(steps=4, scenes_per_step=2, noise_levels=2, val_every=2, val_batches=1, latent_weight=0.5)
    fit(ScoreModel(tiny()), source, config, tmp_path, progress=False)
    _, meta = load_checkpoint(tmp_path / "last")
    assert meta["step"] == 4 and "rot_ratio" in meta["val"] and "trans_ratio" in meta["val"]
    assert any(k.startswith("rot_ratio_t") for k in meta["val"])  # per noise band
    history = [json.loads(line) for line in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert [h["step"] for h in history] == [2, 4]
    resumed = fit(ScoreModel(tiny()), source, TrainConfig(**{**config.__dict__, "steps": 6}), tmp_path,
                  resume=True, progress=False)
    assert resumed.steps == 6 and [h["step"] for h in resumed.history] == [6]


def test_evaluate_writes_a_csv_whose_rows_recompute_the_summary(dataset, tmp_path):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    out = tmp_path / "eval"
    assert cli(["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--out", str(out),
                "--particles", "4", "--steps", "5", "--cache-directions", "64"]) == 0
    rows = read_csv(out / "results.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert len(rows) == summary["targets"] > 0
    assert (out / "recall.png").stat().st_size > 1000
    models = load_models(dataset / "models")
    truth = {(t.scene_id, t.im_id, t.obj_id): t for t in iter_targets(dataset / "test", min_visib_fract=0.1)}
    errors = {}
    for r in rows:
        gt = truth[(r["scene_id"], r["im_id"], r["obj_id"])]
        m = models[r["obj_id"]]
        e = pose_error(r["R"], r["t"] / 1000.0, gt.R, gt.t, m.vertices[:: max(1, len(m.vertices) // 4000)], m.symmetric)
        errors.setdefault(r["obj_id"], []).append(e / m.diameter)
        assert r["time"] > 0 and np.allclose(r["R"] @ r["R"].T, np.eye(3), atol=1e-5)
    score_rule = summary["rules"]["score"]
    for obj_id, errs in errors.items():
        assert score_rule["per_object"][str(obj_id)]["acc"] == pytest.approx(recall(np.array(errs), ACC_THRESHOLD))
    assert score_rule["mean"]["acc"] == pytest.approx(np.mean([recall(np.array(e), ACC_THRESHOLD) for e in errors.values()]))
    # The oracle is the best particle, so no rule beats it; its ranking is the true one.
    for rule in ("score", "latent", "joint", "single"):
        assert summary["rules"][rule]["mean"]["auc"] <= summary["rules"]["oracle"]["mean"]["auc"] + 1e-12
    assert summary["rules"]["oracle"]["spearman"] == pytest.approx(1.0)
    # Up to the shape's symmetries no pick is worse than as scored (the identity is among them);
    # the duck has none, so its figure is the same.
    for rule, v in summary["rules"].items():
        assert v["shape"]["mean"]["acc"] >= v["mean"]["acc"] - 1e-12
        assert v["shape"]["per_object"]["1"] == pytest.approx(v["per_object"]["1"]["acc"])
    assert summary["settings"]["latent_cache_directions"] == 64  # the cache is the default
    assert summary["settings"]["verify"] == asdict(VerifyConfig())  # and so is the depth check
    # BOP19's AR of the same CSV; make-dataset writes no test_targets_bop19.json, so the targets
    # are bop_toolkit's rule for it, which is evaluate's: every instance at least 10% visible.
    bop = summary["bop19"]
    assert bop["targets_source"].startswith("instances with visib_fract >= 0.1")
    assert bop["instances"] == len(truth) and bop["estimates"] == len(rows)
    assert 0.0 <= bop["ar"] <= 1.0
    assert bop["ar"] == pytest.approx((bop["ar_vsd"] + bop["ar_mssd"] + bop["ar_mspd"]) / 3)
    assert set(bop["per_object"]) == {str(o) for o in errors}


def test_an_interrupted_evaluation_resumes_where_it_stopped_with_the_same_results(dataset, tmp_path, monkeypatch):
    from model.inference.estimator import PoseEstimator

    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    args = ["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--particles", "3", "--steps",
            "3", "--cache-directions", "64"]
    assert cli([*args, "--out", str(tmp_path / "whole")]) == 0
    whole = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert whole["targets"] >= 3
    estimated = []
    real = PoseEstimator.estimate_batch

    def counting(self, requests):
        estimated.extend(requests)
        return real(self, requests)

    monkeypatch.setattr(PoseEstimator, "estimate_batch", counting)
    assert cli([*args, "--out", str(tmp_path / "part"), "--limit", "2"]) == 0  # a run stopped part way
    kept = sum(len(load_records(f)) for f in (tmp_path / "part" / "targets").glob("*.npz"))
    assert kept == 2
    before = len(estimated)
    assert cli([*args, "--out", str(tmp_path / "part"), "--resume"]) == 0
    resumed = json.loads((tmp_path / "part" / "summary.json").read_text())
    assert len(estimated) - before == whole["targets"] - kept  # the kept images were read, not estimated
    assert resumed["rules"] == whole["rules"] and resumed["targets"] == whole["targets"]
    assert resumed["second_look"] == whole["second_look"]  # kept in the records with the rest
    poses = [[r[k] for k in ("scene_id", "im_id", "obj_id")] + list(r["R"].ravel()) + list(r["t"]) for r in
             read_csv(tmp_path / "part" / "results.csv")]
    assert poses == [[r[k] for k in ("scene_id", "im_id", "obj_id")] + list(r["R"].ravel()) + list(r["t"]) for r in
                     read_csv(tmp_path / "whole" / "results.csv")]


def test_a_resume_with_other_settings_is_refused_naming_them(dataset, tmp_path, capsys):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    args = ["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--particles", "2",
            "--cache-directions", "64", "--limit", "2", "--out", str(tmp_path / "eval")]
    assert cli([*args, "--steps", "2"]) == 0
    assert cli([*args, "--steps", "3", "--resume"]) == 2
    assert "steps" in capsys.readouterr().err
    # A new run (no --resume) into the same folder starts afresh.
    assert cli([*args, "--steps", "3"]) == 0
    assert json.loads((tmp_path / "eval" / "summary.json").read_text())["settings"]["steps"] == 3


def test_evaluate_one_target_a_request_in_eager_torch_records_how_it_ran(dataset, tmp_path):
    """``--one-at-a-time --runtime torch``: each target its own request, timed alone, every stage in
    eager torch; the settings say so, and the same targets are answered as by the default run."""
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    runs = {}
    for name, flags in (("eager", ["--one-at-a-time", "--runtime", "torch"]), ("graphs", [])):
        out = tmp_path / name
        assert cli(["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--out", str(out),
                    "--particles", "4", "--steps", "3", "--cache-directions", "64", "--limit", "2", "--no-bop19",
                    "--icp", "flips=0,polish=0,twins=0", *flags]) == 0
        runs[name] = (read_csv(out / "results.csv"), json.loads((out / "summary.json").read_text())["settings"])
    (eager, settings), (graphs, default) = runs["eager"], runs["graphs"]
    assert settings["one_at_a_time"] is True and settings["runtime"] == "torch"
    assert default["one_at_a_time"] is False and default["runtime"] == "auto"
    assert len(eager) == len(graphs) == 2
    for a, b in zip(eager, graphs):
        assert (a["scene_id"], a["im_id"], a["obj_id"]) == (b["scene_id"], b["im_id"], b["obj_id"])
        assert a["time"] > 0 and b["time"] > 0


def test_evaluate_renders_the_object_without_the_cache(dataset, tmp_path):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    out = tmp_path / "eval"
    assert cli(["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--out", str(out),
                "--particles", "2", "--steps", "3", "--render-interval", "2", "--no-latent-cache", "--limit", "2",
                "--sampler", "noise_scale=0.01,rank_units=score", "--no-verify"]) == 0
    settings = json.loads((out / "summary.json").read_text())["settings"]
    assert settings["latent_cache_directions"] is None and settings["render_interval"] == 2
    assert settings["verify"] is None
    assert settings["sampler"]["noise_scale"] == 0.01 and settings["sampler"]["rank_units"] == "score"


def test_evaluate_with_the_paper_preset_runs_the_papers_method(dataset, tmp_path):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    out = tmp_path / "eval"
    assert cli(["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--out", str(out),
                "--particles", "2", "--steps", "3", "--limit", "2", "--cache-directions", "16",
                "--cache-dir", str(tmp_path / "cache"), "--preset", "paper"]) == 0
    settings = json.loads((out / "summary.json").read_text())["settings"]
    assert settings["preset"] == "paper" and settings["refine"] is None and settings["verify"] is None
    assert settings["steps"] == 3  # given; unset, the preset's (100 for paper)
    sampler = settings["sampler"]
    assert (sampler["step_rule"], sampler["step_scale"], sampler["noise_scale"]) == ("particle_norm", 2.0, 0.01)
    assert (sampler["init_rotation"], sampler["rank_units"]) == ("wrapped_normal", "score")


@pytest.mark.parametrize("text, named", [("noise_scal=0.1", "noise_scal"), ("rank_units=radians", "rank_units"),
                                          ("rank_draws=two", "rank_draws")])
def test_evaluate_refuses_a_bad_sampler_setting_naming_it(dataset, tmp_path, capsys, text, named):
    with pytest.raises(SystemExit) as exit_info:
        cli(["evaluate", "--data", str(dataset), "--out", str(tmp_path / "eval"), "--sampler", text])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--sampler" in err and named in err
    assert not (tmp_path / "eval").exists()


def test_data_parallel_training_with_two_cpu_processes(dataset, tmp_path):
    """torchrun with gloo: two ranks draw different scenes, average gradients, and stay in sync."""
    script = tmp_path / "ddp.py"
    script.write_text(f"""
import torch, torch.distributed as dist
from model.network.config import tiny
from model.network.score_model import ScoreModel
from model.training.train import TrainConfig, fit
from model.training.train_data import BopScenes
torch.manual_seed(dist_rank := int(__import__('os').environ['RANK']))  # different init per rank
model = ScoreModel(tiny())
fit(model, BopScenes({str(dataset)!r}, 'train', progress=False),
    TrainConfig(steps=3, scenes_per_step=2, noise_levels=2, val_every=3, val_batches=1),
    {str(tmp_path / 'out')!r}, progress=False)
flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
gathered = [torch.zeros_like(flat) for _ in range(2)]
dist.all_gather(gathered, flat)
assert torch.equal(gathered[0], gathered[1]), 'ranks diverged'
open({str(tmp_path)!r} + f'/rank{{dist_rank}}.ok', 'w').write('in sync')
dist.barrier()
dist.destroy_process_group()
# gloo's threads sometimes abort in interpreter teardown ('terminate called without an active
# exception') after all the work is done and checked; leave without running the C++ destructors.
__import__('os')._exit(0)
""")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    with socket.socket() as s:  # a free port for the rendezvous (torchrun's port 0 does not work)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
         f"--master_port={port}", str(script)],
        capture_output=True, text=True, timeout=300, env=env, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "rank0.ok").is_file() and (tmp_path / "rank1.ok").is_file()
    assert (tmp_path / "out" / "last.safetensors").is_file()


def test_bench_compares_modes_and_drives_the_server(dataset, tmp_path):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    out = tmp_path / "bench"
    # No second look: the untrained model's poses leave clouds unexplained, and a second estimate
    # would add its encodes to the counts checked below.
    assert cli(["bench", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--out", str(out),
                "--limit", "2", "--particles", "3", "--steps", "12", "--clients", "1", "3", "--requests", "2",
                "--cache-directions", "16", "--cache-dir", str(tmp_path / "cache"), "--threads", "1",
                "--no-second-look"]) == 0
    report = json.loads((out / "bench.json").read_text())
    modes = {r["mode"]: r for r in report["modes"] if r["preset"] == "default"}
    assert set(modes) == {"k1", "k10", "cache"}
    # The paper's pipeline beside it, with the cache: no ICP, so no time in it.
    (paper,) = [r for r in report["modes"] if r["preset"] == "paper"]
    assert paper["mode"] == "cache" and paper["stage_seconds_per_pose"]["icp"] == 0.0
    for r in report["modes"]:
        stages = r["stage_seconds_per_pose"]
        assert set(stages) == {"encode", "steps", "icp", "ranking", "check"} and stages["steps"] > 0
        assert sum(stages.values()) <= r["seconds_per_pose"]
    assert modes["cache"]["stage_seconds_per_pose"]["icp"] > 0
    # Object encodes per pose: ⌊L/k⌋ + 1 when rendering, the refined poses once more, and at k = 1
    # the ranking's 6 draws; none with the cache.
    assert modes["k1"]["encodes_per_pose"] == 13 + 1 + 6 and modes["k10"]["encodes_per_pose"] == 2 + 1
    assert modes["cache"]["encodes_per_pose"] == 0 and modes["cache"]["table_build_s_per_object"] > 0
    assert all(r["targets"] == 2 and 0 <= r["acc_score"] <= r["acc_oracle"] <= 1 for r in modes.values())
    assert report["cache_speedup_vs_k1"] == pytest.approx(
        modes["k1"]["seconds_per_pose"] / modes["cache"]["seconds_per_pose"])
    assert [(r["clients"], r["requests"]) for r in report["server"]] == [(1, 2), (3, 6)]
    for r in report["server"]:
        assert 0 < r["p50_ms"] <= r["p99_ms"] and r["poses_per_s"] > 0 and 1 <= r["mean_batch_requests"] <= r["clients"]
        # The server's own stages are inside what the client waited for.
        assert r["inference_ms"] > 0 and r["preprocess_ms"] > 0 and r["queue_ms"] >= 0 and r["outside_ms"] >= 0
        assert r["preprocess_ms"] + r["queue_ms"] + r["inference_ms"] <= r["p99_ms"]
    # The overhead is the single client's latency beyond the engine's time, the rate the engine's alone.
    alone, busiest = report["server"]
    assert report["server_overhead"] == pytest.approx(alone["mean_ms"] / alone["inference_ms"] - 1) and report["server_overhead"] > 0
    assert report["throughput_vs_engine"] == pytest.approx(busiest["poses_per_s"] * alone["inference_ms"] / 1e3)
    # One table per object, built in part 1 and loaded by the server in part 2.
    assert len(list((tmp_path / "cache").glob("*.safetensors"))) == len(load_models(dataset / "models"))


@pytest.mark.parametrize("text, named", [("blur=3", "kind"), ("dilate=-2", "≥ 0"), ("dilate", "KIND=PX")])
def test_evaluate_refuses_bad_mask_noise_naming_the_flag(dataset, tmp_path, capsys, text, named):
    with pytest.raises(SystemExit) as exit_info:
        cli(["evaluate", "--data", str(dataset), "--out", str(tmp_path / "eval"), "--mask-noise", text])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--mask-noise" in err and named in err


@pytest.fixture
def seen_masks(monkeypatch) -> list[np.ndarray]:
    """The masks evaluate gives the mask cleaning, in order, as it runs."""
    import model.evaluation.run as evaluate

    seen = []
    real = evaluate.clean_mask

    def spy(depth, mask, intrinsics, diameter, clean):
        seen.append(mask.copy())
        return real(depth, mask, intrinsics, diameter, clean)

    monkeypatch.setattr(evaluate, "clean_mask", spy)
    return seen


def test_evaluate_with_mask_noise_corrupts_each_target_alike_on_every_run(dataset, tmp_path, seen_masks):
    seen = seen_masks
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    args = ["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--particles", "2", "--steps",
            "2", "--cache-directions", "64", "--limit", "3", "--no-verify", "--no-refine"]
    for run, noise in (("a", "dilate=3"), ("b", "dilate=3"), ("clean", None)):
        assert cli([*args, "--out", str(tmp_path / run), *(["--mask-noise", noise] if noise else [])]) == 0
    a, b, truth = seen[:3], seen[3:6], seen[6:9]
    assert all((x == y).all() for x, y in zip(a, b))
    assert all(x.sum() > y.sum() and (y & ~x).sum() == 0 for x, y in zip(a, truth))
    settings = json.loads((tmp_path / "a" / "summary.json").read_text())["settings"]
    assert settings["mask_noise"] == {"kind": "dilate", "px": 3, "share": 0.0} and settings["clean"] is not None


def test_evaluate_with_boxes_segments_each_target_s_box_from_scene_gt_info(dataset, tmp_path, seen_masks):
    from model.data.bop import iter_targets
    from model.inference.boxes import Box

    seen = seen_masks
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    args = ["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--particles", "2", "--steps",
            "2", "--cache-directions", "64", "--limit", "2", "--no-verify", "--no-refine", "--no-bop19"]
    assert cli([*args, "--out", str(tmp_path / "box"), "--boxes", "visib"]) == 0
    targets = [t for t in iter_targets(dataset / "test") if (t.mask & (t.depth > 0)).any()][:2]
    for mask, target in zip(seen, targets):
        box = Box(*target.bbox_visib).clipped(target.depth.shape[1], target.depth.shape[0]).mask(target.depth.shape)
        truth = target.mask & (target.depth > 0)
        # The box segmented, not sent as it is: within it, most of the object, little of the rest.
        assert not (mask & ~box).any() and mask.sum() < (box & (target.depth > 0)).sum()
        assert (mask & truth).sum() > 0.8 * truth.sum() and (mask & ~truth).sum() < 0.2 * mask.sum()
    assert cli([*args, "--out", str(tmp_path / "noisy"), "--boxes", "visib", "--box-noise", "scale=0.2,shift=0.1"]) == 0
    noisy = seen[2:4]
    assert any((a != b).any() for a, b in zip(noisy, seen[:2]))
    settings = json.loads((tmp_path / "noisy" / "summary.json").read_text())["settings"]
    assert settings["boxes"] == "visib" and settings["box_noise"] == {"scale": 0.2, "shift": 0.1}


@pytest.mark.parametrize("flags, named", [(["--box-noise", "scale=0.1"], "needs --boxes"),
                                          (["--boxes", "visib", "--mask-noise", "dilate=2"], "one of them")])
def test_evaluate_refuses_box_noise_without_boxes_and_boxes_with_mask_noise(dataset, tmp_path, capsys, flags, named):
    assert cli(["evaluate", "--data", str(dataset), "--out", str(tmp_path / "eval"), *flags]) == 2
    assert named in capsys.readouterr().err


def test_a_target_whose_mask_the_cleaning_empties_counts_as_failed(dataset, tmp_path, monkeypatch):
    import model.evaluation.run as evaluate
    from model.inference.estimator import PoseEstimator
    from model.inference.types import InferenceParams

    calls = []
    real = evaluate.clean_mask

    def empty_first(depth, mask, intrinsics, diameter, clean):
        calls.append(1)
        cleaned = real(depth, mask, intrinsics, diameter, clean)
        if len(calls) == 1:
            cleaned.mask = np.zeros_like(cleaned.mask)
        return cleaned

    monkeypatch.setattr(evaluate, "clean_mask", empty_first)
    estimator = PoseEstimator(ScoreModel(tiny()), refine=None, verify=None)
    results = evaluate.run_evaluation(estimator, dataset, "test", InferenceParams(particles=2, steps=2), limit=3,
                                      progress=False)
    assert len(results) == 3 and np.isinf(results[0].errors).all() and results[0].failed
    assert not results[1].failed
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NaN from ranking what was never estimated
        summary = summarise(results)
        for rule in ("score", "latent", "joint"):
            write_csv(tmp_path / f"{rule}.csv", results, rule)
            # BOP's results file: the failed target scores 0, not NaN.
            assert float(read_csv(tmp_path / f"{rule}.csv")[0]["score"]) == 0.0
    assert summary["targets"] == 3


def test_evaluate_refuses_a_bad_icp_setting_naming_it(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli(["evaluate", "--data", str(dataset), "--out", str(tmp_path / "eval"), "--icp", "iterations=zero"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--icp" in err and "iterations" in err


def test_evaluate_takes_mask_cleaning_settings_and_refuses_a_bad_one(dataset, tmp_path, capsys):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "m")
    args = ["evaluate", "--data", str(dataset), "--checkpoint", str(tmp_path / "m"), "--particles", "2", "--steps",
            "2", "--cache-directions", "64", "--limit", "1", "--out", str(tmp_path / "eval")]
    assert cli([*args, "--clean-settings", "rim_ratio=0,plane_ring_px=2:9"]) == 0
    clean = json.loads((tmp_path / "eval" / "summary.json").read_text())["settings"]["clean"]
    assert clean["rim_ratio"] == 0.0 and clean["plane_ring_px"] == [2, 9]
    assert all(type(px) is int for px in clean["plane_ring_px"])  # typed as the default's items
    with pytest.raises(SystemExit) as exit_info:
        cli([*args, "--clean-settings", "rim_ratio=-1"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--clean-settings" in err and "rim_ratio" in err
