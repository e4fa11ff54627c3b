import json
import pickle

import pytest
import torch

from model.network.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from model.network.config import ModelConfig, cpu, load_config, paper, tiny


def outputs(model):
    torch.manual_seed(1)
    D = model.config.encoder.latent_vectors
    args = (torch.randn(2, D, 3), torch.randn(2, D, 3), torch.eye(3).expand(2, 3, 3), torch.randn(2, 3), torch.rand(2))
    with torch.no_grad():
        return model.eval().score(*args), model.encode(torch.randn(2, 64, 3))


def test_round_trip_restores_weights_config_and_metadata(tmp_path, tiny_model):
    path = save_checkpoint(tiny_model, tmp_path / "model", {"step": 12, "losses": {"rotation": 0.5}})
    assert path.name == "model.safetensors" and (tmp_path / "model.json").is_file()
    loaded, meta = load_checkpoint(tmp_path / "model.json")
    assert loaded.config == tiny_model.config
    assert meta == {"step": 12, "losses": {"rotation": 0.5}}
    for a, b in zip(outputs(tiny_model), outputs(loaded)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".ckpt"])
def test_pickle_files_are_refused_without_being_opened(tmp_path, suffix):
    bad = tmp_path / f"model{suffix}"

    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('pickle was executed')",))

    bad.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(CheckpointError, match="pickle"):
        load_checkpoint(bad)


def test_a_pickle_disguised_as_safetensors_is_refused(tmp_path, tiny_model):
    save_checkpoint(tiny_model, tmp_path / "m")
    torch.save(tiny_model.state_dict(), tmp_path / "m.safetensors")  # a zip/pickle file
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(tmp_path / "m")


def test_config_and_weights_mismatch_names_the_tensors(tmp_path, tiny_model):
    save_checkpoint(tiny_model, tmp_path / "m")
    doc = json.loads((tmp_path / "m.json").read_text())
    doc["config"]["encoder"]["hidden"] = 32
    (tmp_path / "m.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"shape mismatch encoder\."):
        load_checkpoint(tmp_path / "m")


def test_missing_files_and_bad_config_are_clear(tmp_path, tiny_model):
    with pytest.raises(CheckpointError, match="file not found"):
        load_checkpoint(tmp_path / "nothing")
    save_checkpoint(tiny_model, tmp_path / "m")
    doc = json.loads((tmp_path / "m.json").read_text())
    doc["config"]["encoder"]["hiden"] = 32
    (tmp_path / "m.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="hiden"):
        load_checkpoint(tmp_path / "m")


@pytest.mark.parametrize("factory", [paper, cpu, tiny])
def test_config_presets_round_trip_through_json(tmp_path, factory):
    cfg = factory()
    (tmp_path / "c.json").write_text(json.dumps(cfg.to_dict()))
    assert load_config(str(tmp_path / "c.json")) == cfg
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_unknown_preset_is_rejected():
    with pytest.raises(ValueError, match="unknown model config"):
        load_config("huge")
