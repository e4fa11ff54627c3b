"""The scene-encoder stage: a scene encoder of the model's own, trained with the head and the object side frozen."""
import json

import numpy as np
import pytest
import torch

from model.network.checkpoint import load_checkpoint, save_checkpoint
from particlepose.commands import main as cli
from model.network.config import ModelConfig, tiny
from model.inference.estimator import PoseEstimator
from model.inference.types import EstimationRequest, InferenceParams
from model.inference.latent_cache import LatentCacheConfig, encoder_digest
from model.network.score_model import ScoreModel
from model.training.scene_adapt import SceneAdaptConfig, adapt_scene_encoder, with_scene_encoder
from model.training.train_data import BopScenes

CACHE = LatentCacheConfig(directions=64)


def small_config(**changes) -> SceneAdaptConfig:
    base = dict(steps=40, scenes=4, poses_per_scene=16, lr=3e-3, warmup_steps=1, val_every=20, log_every=10)
    return SceneAdaptConfig(**{**base, **changes})


def test_a_copied_scene_encoder_estimates_as_the_model_does_until_it_changes(tiny_model, box_object, box_scene):
    adapted = with_scene_encoder(tiny_model)
    assert adapted.config.scene_encoder and tiny_model.scene_encoder is None
    assert encoder_digest(adapted) == encoder_digest(tiny_model)  # the object side's tables stay valid
    params = InferenceParams(particles=4, steps=6, seed=2)
    before = PoseEstimator(tiny_model).estimate(EstimationRequest(box_scene, box_object, params))
    same = PoseEstimator(adapted).estimate(EstimationRequest(box_scene, box_object, params))
    for a, b in zip(before.hypotheses, same.hypotheses):
        np.testing.assert_array_equal(a.R, b.R)
        assert a.score_key == b.score_key
    with torch.no_grad():
        for p in adapted.scene_encoder.parameters():
            p.mul_(1.5)
    estimator = PoseEstimator(adapted)
    clouds = torch.randn(3, 64, 3) * 0.1
    # Renders still go through the object encoder; scene clouds now through their own.
    torch.testing.assert_close(estimator.encode(clouds), tiny_model.encode(clouds))
    assert not torch.allclose(estimator.encode(clouds, scene=True), tiny_model.encode(clouds))
    changed = estimator.estimate(EstimationRequest(box_scene, box_object, params))
    assert [h.latent_distance for h in changed.hypotheses] != [h.latent_distance for h in before.hypotheses]


def test_a_scene_encoder_survives_a_checkpoint_and_old_configs_have_none(tmp_path, tiny_model):
    adapted = with_scene_encoder(tiny_model)
    with torch.no_grad():
        next(adapted.scene_encoder.parameters()).add_(0.1)
    loaded, _ = load_checkpoint(save_checkpoint(adapted, tmp_path / "m"))
    assert loaded.config.scene_encoder
    cloud = torch.randn(2, 64, 3)
    with torch.no_grad():
        torch.testing.assert_close(loaded.encode_scene(cloud), adapted.encode_scene(cloud))
    data = tiny().to_dict()
    del data["scene_encoder"]  # a config written before 2026-12-18
    assert ModelConfig.from_dict(data).scene_encoder is False
    with pytest.raises(ValueError, match="scene_encoder"):
        ModelConfig.from_dict({**data, "scene_encoder": "yes"})


def test_adaptation_lowers_the_loss_and_changes_only_the_scene_encoder(dataset, tmp_path):
    train = BopScenes(dataset, "train", progress=False)
    val = BopScenes(dataset, "test", progress=False)
    torch.manual_seed(0)
    model = ScoreModel(tiny())
    frozen = {k: v.clone() for k, v in model.state_dict().items()}
    history = adapt_scene_encoder(model, train.scenes, val.scenes, train.objects, small_config(), tmp_path,
                                  cache=CACHE, progress=False)
    assert [h["step"] for h in history] == [0, 20, 40]
    assert history[-1]["latent"] < history[0]["latent"]
    saved, meta = load_checkpoint(tmp_path / "last")
    assert meta["step"] == 40 and meta["encoder_digest"] == encoder_digest(model)
    state = saved.state_dict()
    assert all(torch.equal(state[k], v) for k, v in frozen.items())  # the encoder and the head
    assert any(not torch.equal(state[f"scene_encoder.{k}"], v) for k, v in model.encoder.state_dict().items())


def test_adaptation_resumes_where_it_stopped(dataset, tmp_path):
    train = BopScenes(dataset, "train", progress=False)
    torch.manual_seed(0)
    adapt_scene_encoder(ScoreModel(tiny()), train.scenes, train.scenes, train.objects,
                        small_config(steps=10, val_every=5), tmp_path, cache=CACHE, progress=False)
    model, meta = load_checkpoint(tmp_path / "last")
    assert meta["step"] == 10
    history = adapt_scene_encoder(model, train.scenes, train.scenes, train.objects,
                                  small_config(steps=15, val_every=5), tmp_path, resume=True, cache=CACHE,
                                  progress=False)
    assert [h["step"] for h in history] == [15]
    lines = [json.loads(x) for x in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [0, 5, 10, 15]


def test_the_adapt_encoder_command_writes_a_servable_checkpoint(dataset, tmp_path):
    save_checkpoint(ScoreModel(tiny()), tmp_path / "start")
    out = tmp_path / "run"
    assert cli(["adapt-encoder", "--checkpoint", str(tmp_path / "start"), "--data", str(dataset), "--val-data",
                str(dataset), "--out", str(out), "--steps", "2", "--scenes", "2", "--poses-per-scene", "4",
                "--mask-draws", "1", "--val-every", "1", "--cache-directions", "64",
                "--cache-dir", str(tmp_path / "cache")]) == 0
    estimator = PoseEstimator.from_checkpoint(out / "last")
    assert estimator.model.scene_encoder is not None
    assert load_checkpoint(out / "last")[1]["started_from"]["checkpoint"] == str(tmp_path / "start")


def test_nonsense_settings_are_refused():
    with pytest.raises(ValueError, match="poses_per_scene"):
        SceneAdaptConfig(poses_per_scene=0)
    with pytest.raises(ValueError, match="latent_weight"):
        SceneAdaptConfig(latent_weight=-1.0)


def test_scene_latents_are_keyed_by_the_scene_encoder_and_tables_by_the_object_one(tiny_model):
    from model.training.head_train import with_new_head

    adapted = with_scene_encoder(tiny_model)
    assert encoder_digest(adapted, scene=True) == encoder_digest(tiny_model, scene=True)
    with torch.no_grad():
        next(adapted.scene_encoder.parameters()).add_(0.01)
    # Encoded training scenes made before the change are not reused; the tables still are.
    assert encoder_digest(adapted, scene=True) != encoder_digest(tiny_model, scene=True)
    assert encoder_digest(adapted) == encoder_digest(tiny_model)
    # A fresh head (fit --new-head) keeps both encoders.
    wider = with_new_head(adapted, {"feature_dim": 48})
    assert encoder_digest(wider, scene=True) == encoder_digest(adapted, scene=True)


def test_a_scene_encoder_grafts_onto_a_head_of_the_same_object_encoder_only(tmp_path, tiny_model):
    adapted = with_scene_encoder(tiny_model)
    with torch.no_grad():
        next(adapted.scene_encoder.parameters()).add_(0.1)
    refit = ScoreModel(tiny())  # another head on the same object encoder, as fit makes
    refit.encoder.load_state_dict(tiny_model.encoder.state_dict())
    save_checkpoint(adapted, tmp_path / "adapted")
    save_checkpoint(refit, tmp_path / "refit", {"step": 7})
    assert cli(["adapt-encoder", "--checkpoint", str(tmp_path / "refit"), "--graft-from", str(tmp_path / "adapted"),
                "--out", str(tmp_path / "out")]) == 0
    grafted, meta = load_checkpoint(tmp_path / "out" / "model")
    assert meta["step"] == 7
    assert encoder_digest(grafted, scene=True) == encoder_digest(adapted, scene=True)
    assert encoder_digest(grafted) == encoder_digest(refit)
    for a, b in zip(grafted.score_net.state_dict().values(), refit.score_net.state_dict().values()):
        assert torch.equal(a, b)
    other = ScoreModel(tiny())  # a different object encoder
    save_checkpoint(other, tmp_path / "other")
    with pytest.raises(SystemExit, match="different object encoders"):
        cli(["adapt-encoder", "--checkpoint", str(tmp_path / "other"), "--graft-from", str(tmp_path / "adapted"),
             "--out", str(tmp_path / "out2")])


@pytest.mark.parametrize("extra, reason", [([], "--data and --val-data"),
                                           (["--data", "D", "--val-data", "D", "--mask-draws", "0"], "--mask-draws")])
def test_the_adapt_encoder_command_names_a_missing_or_bad_flag(tmp_path, extra, reason):
    with pytest.raises(SystemExit, match=reason):
        cli(["adapt-encoder", "--out", str(tmp_path / "out"), *extra])
