"""The shipped models still work: every bundled model bundle, on a fixed small rendered set of its
own objects, with the default pipeline, reaches the accuracy floor measured for it.

A broken checkpoint, a stale latent table or a pipeline change that costs accuracy fails here."""
from pathlib import Path

import pytest

from model.network.bundle import bundled
from particlepose.commands import main as cli
from model.inference.estimator import PoseEstimator
from model.inference.types import InferenceParams
from model.evaluation.report import summarise
from model.evaluation.run import run_evaluation
from model.inference.latent_cache import LatentCacheConfig
from model.inference.refine import RefineConfig
from model.inference.verify import VerifyConfig

# Half-resolution Linemod camera: rendering stays cheap, the objects keep 1-4 thousand pixels.
CAMERA = ["--fx", "286.2057", "--fy", "286.785215", "--cx", "162.63055", "--cy", "121.024495",
          "--width", "320", "--height", "240"]
# ACC-0.1 by score on the set below, measured on 2026-12-15 (default: 95%, ycbv: 75%) and on
# 2026-12-17 (generalist: 95%; default 90% and ycbv 70% that day), less a margin of 3 of the 20
# targets: an untrained or mismatched model scores near 0.
FLOORS = {"default": 0.75, "generalist": 0.8, "ycbv": 0.6}
TARGETS = 20


@pytest.mark.parametrize("bundle", bundled(), ids=lambda b: b.name)
def test_shipped_bundle_reaches_its_floor(bundle, tmp_path):
    ids = sorted(int(p.stem.split("_")[1]) for p in Path(bundle.objects).glob("obj_*.ply"))
    per_object = max(1, -(-TARGETS // len(ids)))
    assert cli(["make-dataset", "--objects", str(bundle.objects), "--out", str(tmp_path), "--split", "test",
                "--images-per-object", str(per_object), "--seed", "4321", "--clutter", "0", *CAMERA]) == 0
    estimator = PoseEstimator.from_checkpoint(bundle.checkpoint, refine=RefineConfig(), verify=VerifyConfig(),
                                              latent_cache=LatentCacheConfig(cache_dir=tmp_path / "tables"))
    results = run_evaluation(estimator, tmp_path, "test", InferenceParams(seed=0), limit=TARGETS, progress=False)
    acc = summarise(results)["rules"]["score"]["pooled"]["acc"]
    assert len(results) == TARGETS
    assert acc >= FLOORS[bundle.name], f"{bundle.name}: ACC-0.1 by score {acc:.2f} < floor {FLOORS[bundle.name]}"
    # The shipped tables were used: nothing was built into the empty cache folder.
    assert not any((tmp_path / "tables").glob("*.safetensors"))
