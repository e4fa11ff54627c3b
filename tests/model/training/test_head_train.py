"""Stage 3: the score head trained alone on frozen encoder latents and latent-table object latents."""
import json

import pytest

import torch

from model.network.checkpoint import load_checkpoint
from particlepose.commands import main as cli
from model.network.config import tiny
from model.training.head_train import HeadTrainConfig, LatentSet, fit_head, latent_set_key
from model.inference.latent_cache import LatentCacheConfig, encoder_digest
from model.network.score_model import ScoreModel
from model.training.train_data import BopScenes

CACHE = LatentCacheConfig(directions=64)


def small_config(**changes) -> HeadTrainConfig:
    base = dict(steps=60, batch=64, samples_per_target=2, lr=3e-3, warmup_steps=1, val_every=30, val_poses=256,
                log_every=10)
    return HeadTrainConfig(**{**base, **changes})


def test_head_training_lowers_the_held_out_loss_and_leaves_the_encoder_alone(dataset, tmp_path):
    train, val = BopScenes(dataset, "train", progress=False), BopScenes(dataset, "test", progress=False)
    torch.manual_seed(0)
    model = ScoreModel(tiny())
    encoder_before = {k: v.clone() for k, v in model.encoder.state_dict().items()}
    head_before = {k: v.clone() for k, v in model.score_net.state_dict().items()}
    history = fit_head(model, train.scenes, val.scenes, train.objects, small_config(), tmp_path,
                       cache=CACHE, progress=False)
    assert [h["step"] for h in history] == [0, 30, 60]
    first, last = history[0], history[-1]
    assert last["trans_ratio"] + last["rot_ratio"] < 0.8 * (first["trans_ratio"] + first["rot_ratio"])
    assert all(torch.equal(v, encoder_before[k]) for k, v in model.encoder.state_dict().items())
    assert any(not torch.equal(v, head_before[k]) for k, v in model.score_net.state_dict().items())
    saved, meta = load_checkpoint(tmp_path / "best")  # a whole model, loadable like any checkpoint
    assert meta["encoder_digest"] == encoder_digest(model) == encoder_digest(saved)
    assert "rot_ratio_t0-0.1" in meta["val"]


def test_head_training_resumes_and_reuses_the_encoded_scenes(dataset, tmp_path):
    train, val = BopScenes(dataset, "train", progress=False), BopScenes(dataset, "test", progress=False)
    torch.manual_seed(0)
    fit_head(ScoreModel(tiny()), train.scenes, val.scenes, train.objects, small_config(steps=20, val_every=10),
             tmp_path, cache=CACHE, progress=False)
    (latents,) = tmp_path.glob("latents_train_*.safetensors")
    stamp = latents.stat().st_mtime_ns
    model, meta = load_checkpoint(tmp_path / "last")
    assert meta["step"] == 20
    history = fit_head(model, train.scenes, val.scenes, train.objects, small_config(steps=30, val_every=10),
                       tmp_path, resume=True, cache=CACHE, progress=False)
    assert [h["step"] for h in history] == [30]
    assert latents.stat().st_mtime_ns == stamp
    assert load_checkpoint(tmp_path / "last")[1]["step"] == 30
    lines = [json.loads(x) for x in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [0, 10, 20, 30]


def test_encoded_scenes_are_keyed_by_encoder_and_scenes(dataset, tmp_path):
    train = BopScenes(dataset, "train", progress=False)
    torch.manual_seed(0)
    model = ScoreModel(tiny())
    fit_head(model, train.scenes, train.scenes, train.objects, small_config(steps=1, val_every=1), tmp_path,
             cache=CACHE, progress=False)
    (path,) = tmp_path.glob("latents_train_*.safetensors")
    config = small_config()
    key = latent_set_key(encoder_digest(model), train.scenes, config.samples_per_target, config.seed + 1)
    assert LatentSet.load(path, key) is not None
    assert latent_set_key(encoder_digest(model), train.scenes[1:], 2, config.seed + 1) != key
    with torch.no_grad():
        next(model.encoder.parameters()).add_(0.01)
    assert latent_set_key(encoder_digest(model), train.scenes, 2, config.seed + 1) != key
    assert LatentSet.load(path, latent_set_key(encoder_digest(model), train.scenes, 2, config.seed + 1)) is None


def test_train_head_command_writes_a_checkpoint(dataset, tmp_path):
    from model.network.checkpoint import save_checkpoint

    save_checkpoint(ScoreModel(tiny()), tmp_path / "start")
    out = tmp_path / "run"
    assert cli(["train-head", "--checkpoint", str(tmp_path / "start"), "--data", str(dataset), "--val-data",
                str(dataset), "--out", str(out), "--steps", "2", "--batch", "16", "--samples-per-target", "1",
                "--val-every", "1", "--cache-directions", "64", "--cache-dir", str(tmp_path / "cache")]) == 0
    assert load_checkpoint(out / "last")[1]["step"] == 2
    assert list((tmp_path / "cache").glob("*.safetensors"))  # the tables went to the given cache


def test_a_new_head_keeps_the_encoder_and_changes_only_the_named_settings():
    from model.training.head_train import with_new_head

    torch.manual_seed(0)
    model = ScoreModel(tiny())
    wider = with_new_head(model, {"feature_dim": 48})
    assert wider.config.score_net.feature_dim == 48
    assert wider.config.score_net.frame == model.config.score_net.frame
    assert encoder_digest(wider) == encoder_digest(model)
    with pytest.raises(ValueError, match="feature_dims"):
        with_new_head(model, {"feature_dims": 48})


@pytest.mark.parametrize("value, reason", [("[512]", "expected a JSON object"), ("{feature_dim: 5", "not JSON")])
def test_a_malformed_new_head_is_refused_naming_the_flag(value, reason, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli(["train-head", "--data", "d", "--val-data", "v", "--out", "o", "--new-head", value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--new-head" in err and reason in err
