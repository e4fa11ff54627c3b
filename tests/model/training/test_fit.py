"""``particlepose fit``: refusals that name the file and the fix, and a tiny fit end to end."""
import json
import shutil
from pathlib import Path

import pytest
import torch
import trimesh
from safetensors.torch import load_file

from model.network import bundle as bundle_module
from model.network.bundle import BundleError, bundled, load_bundle, resolve_bundle
from model.network.checkpoint import save_checkpoint
from model.inference import objects as object_store
from particlepose.commands import main as cli
from model.network.config import tiny
from model.data.objects import make_object, save_models
from model.training.fit import FitError, Progress, check_objects, plan, stage_seconds
from model.training.head_train import ship_tables
from model.inference.latent_cache import build_table
from model.network.score_model import ScoreModel


def write_objects(folder: Path, scale: float = 1.0) -> Path:
    box = trimesh.creation.box((0.06 * scale, 0.04 * scale, 0.03 * scale))
    cyl = trimesh.creation.cylinder(radius=0.02 * scale, height=0.05 * scale, sections=16)
    save_models(folder, [make_object(1, "box", box.vertices, box.faces), make_object(2, "cyl", cyl.vertices, cyl.faces)])
    return folder


def test_good_objects_pass(tmp_path):
    assert check_objects(write_objects(tmp_path)) == []


def test_missing_models_info_names_the_fix_and_can_be_written(tmp_path):
    folder = write_objects(tmp_path)
    info = json.loads((folder / "models_info.json").read_text())
    (folder / "models_info.json").unlink()
    with pytest.raises(FitError, match="models_info.json: missing; write one with .*--write-models-info"):
        check_objects(folder)
    check_objects(folder, write_info=True)
    written = json.loads((folder / "models_info.json").read_text())
    assert written["1"]["diameter"] == pytest.approx(info["1"]["diameter"], rel=1e-6)


def test_metre_meshes_are_refused(tmp_path):
    folder = write_objects(tmp_path, scale=0.001)  # written as if metres were mm
    with pytest.raises(FitError, match=r"obj_000001.ply: diameter .* looks like metres.*scale it by 1000"):
        check_objects(folder)


def test_a_repeated_id_and_an_empty_mesh_are_refused(tmp_path):
    folder = write_objects(tmp_path)
    text = (folder / "models_info.json").read_text()
    (folder / "models_info.json").write_text(text.rstrip()[:-1] + ', "1": {"diameter": 80.0}}')
    with pytest.raises(FitError, match=r"id\(s\) \[1\] appear more than once"):
        check_objects(folder)
    folder = write_objects(tmp_path / "b")
    (folder / "obj_000002.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\n"
                                           "property list uchar int vertex_indices\nend_header\n")
    with pytest.raises(FitError, match="obj_000002.ply: empty mesh"):
        check_objects(folder)


def test_an_open_mesh_is_a_warning(tmp_path):
    folder = write_objects(tmp_path)
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    save_models(folder, [make_object(1, "box", box.vertices, box.faces[:-2])])  # two triangles short
    warnings = check_objects(folder)
    assert any("obj_000001.ply: not watertight" in w for w in warnings)


def test_the_fit_eta_scales_the_stages_left_by_the_pace_of_those_done():
    estimates = stage_seconds(plan(1.0, 21, "cpu"), 21, "cpu")
    assert list(estimates) == ["render", "train", "tables", "evaluate"] and min(estimates.values()) > 0
    assert stage_seconds(plan(1.0, 21, "cuda"), 21, "cuda")["tables"] < estimates["tables"]
    progress = Progress({"render": 100.0, "train": 200.0, "tables": 50.0, "evaluate": 50.0})
    assert "stage 1/4 render" in progress.begin("render") and "ends in about 7 min" in progress.begin("render")
    progress.end("render", 200.0)  # twice as slow as estimated: the rest is taken to be too
    assert "stage 2/4 train: about 7 min; the fit ends in about 10 min" in progress.begin("train")


def test_the_budget_sets_images_and_steps():
    small, large = plan(0.5, 21, "cpu"), plan(4.0, 21, "cpu")
    assert small.images_per_object < large.images_per_object and small.steps < large.steps
    assert plan(1.0, 21, "cuda").steps > plan(1.0, 21, "cpu").steps
    assert plan(1.0, 21, "cpu", images_per_object=7, steps=9) == plan(0.1, 5, "cpu", 7, 9)


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("start")
    torch.manual_seed(0)
    save_checkpoint(ScoreModel(tiny()), folder / "model")
    write_objects(folder / "objects")
    (folder / "bundle.json").write_text(json.dumps({"name": "tiny", "checkpoint": "model", "objects": "objects"}))
    return folder


def test_a_tiny_fit_writes_a_servable_bundle_and_refuses_to_overwrite_another(tiny_bundle, tmp_path):
    objects = write_objects(tmp_path / "mine")
    out = tmp_path / "bundle"
    args = ["fit", "--objects", str(objects), "--out", str(out), "--from", str(tiny_bundle), "--images-per-object", "2",
            "--steps", "3", "--eval-limit", "2", "--no-compile"]
    assert cli(args) == 0
    bundle = load_bundle(out)
    assert bundle.name == "bundle" and bundle.checkpoint == (out / "model").resolve()
    assert (out / "model.latents").is_dir() and len(list((out / "model.latents").glob("*.safetensors"))) == 2
    assert "| synthetic test |" in bundle.report.read_text() and (out / "eval" / "synthetic test" / "recall.png").is_file()
    assert (out / "curves.png").stat().st_size > 10_000  # the held-out loss and the recall curves
    assert json.loads((out / "work" / "head" / "history.jsonl").read_text().splitlines()[-1])["step"] == 3
    # Resumed, every stage is skipped; a plain rerun is refused, as is another object set.
    assert cli([*args, "--resume"]) == 0
    assert cli(args) == 2
    other = write_objects(tmp_path / "other", scale=1.5)
    assert cli(["fit", "--objects", str(other), "--out", str(out), "--from", str(tiny_bundle), "--resume"]) == 2


def test_a_generalist_fit_serves_objects_it_never_trained_on(tiny_bundle, tmp_path, monkeypatch):
    shapes = write_objects(tmp_path / "shapes", scale=1.4)
    served = write_objects(tmp_path / "served")
    start = tmp_path / "start"
    shutil.copytree(tiny_bundle, start)
    ship_tables(start / "model", start / "objects", compile=False)  # the starting bundle's tables
    built = []
    monkeypatch.setattr(object_store, "build_table", lambda *a, **k: built.append(1) or build_table(*a, **k))
    val = tmp_path / "val"
    assert cli(["make-dataset", "--objects", str(served), "--out", str(val), "--split", "test",
                "--images-per-object", "1", "--seed", "3"]) == 0
    out = tmp_path / "generalist"
    assert cli(["fit", "--objects", str(shapes), "--bundle-objects", str(served), "--out", str(out),
                "--from", str(start), "--images-per-object", "2", "--steps", "2", "--eval-limit", "2",
                "--table-directions", "64", "--val-data", str(val), "--no-compile"]) == 0
    bundle = load_bundle(out)
    assert json.loads((bundle.objects / "models_info.json").read_text()) == json.loads(
        (served / "models_info.json").read_text())
    # Only what training needs is rendered, and the training shapes' tables are the small ones.
    assert sorted(p.name for p in (out / "data").iterdir()) == ["train", "val"]
    assert {load_file(p)["latents"].shape[0] for p in (out / "work" / "tables").glob("*.safetensors")} == {64}
    # The served objects' tables were copied from the starting bundle: only the shapes' were built.
    assert len(list((out / "model.latents").glob("*.safetensors"))) == 2 and len(built) == 2
    report = bundle.report.read_text()
    assert "| val |" in report and "synthetic test" not in report and "training shapes" in report


def test_bundles_resolve_by_name_or_folder_and_bad_ones_name_the_file(tmp_path, tiny_bundle):
    assert resolve_bundle("default").objects.name == "objects"
    assert resolve_bundle(tiny_bundle).name == "tiny"
    with pytest.raises(BundleError, match="neither a bundled model"):
        resolve_bundle(tmp_path / "nothing")
    broken = tmp_path / "broken"
    shutil.copytree(tiny_bundle, broken)
    (broken / "model.safetensors").unlink()
    with pytest.raises(BundleError, match=r"bundle.json: checkpoint .*model.safetensors does not exist"):
        load_bundle(broken)


def test_models_shows_one_block_per_bundle_with_its_figures_and_report(capsys, monkeypatch):
    root = Path(__file__).resolve().parents[3]
    monkeypatch.chdir(root)
    assert cli(["models"]) == 0
    blocks = capsys.readouterr().out.strip().split("\n\n")
    bundles = bundled()
    assert [block.split(":")[0] for block in blocks] == [b.name for b in bundles]
    for block, bundle in zip(blocks, bundles):
        assert f"  report: {bundle.report.relative_to(root)}\n" in block + "\n"
        assert "BOP19 AR on held-out real YCB-V frames" in block
        for label, value in bundle.figures.items():
            assert f"    {label}: {value}\n" in block + "\n"
        assert len(block.splitlines()) < 15  # today's figures, not their history
    assert "objects: 10 (1 duck, 2 teddy," in blocks[0]
    # The shapes' near-symmetries, read from the JSON shipped beside each bundle's tables: the
    # YCB-V cracker box's three half turns, the tomato soup can's axis and its flip end over end.
    ycbv = blocks[[b.name for b in bundles].index("ycbv")]
    assert "near-symmetries within 2 mm: 18 objects (turns: 1:1 2:3 3:3 4:1" in ycbv
    assert "free axes: 1 4 6 13 18)" in ycbv
    assert cli(["models", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [b["name"] for b in listed] == [b.name for b in bundles] and all(b["report"] for b in listed)
    near = {b["name"]: b["near_symmetries"] for b in listed}
    assert len(near["ycbv"]["2"]["turns"]) == 3 and near["ycbv"]["4"]["free_axis"] is not None
    assert near["default"]["1"]["turns"] == [] and near["default"]["1"]["free_axis"] is None  # the duck


def test_models_takes_a_bundle_with_no_figures_or_report(capsys, monkeypatch, tiny_bundle, tmp_path):
    shutil.copytree(tiny_bundle, tmp_path / "tiny")
    monkeypatch.setattr(bundle_module, "BUNDLES", tmp_path)
    assert cli(["models"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "tiny" and lines[1].startswith("  objects: 2 (1 box, 2 cyl) in")
    assert lines[-3:] == ["  training data: not recorded", "  figures: none recorded", "  report: none"]
    # Its box's half turns, and the cylinder's axis with its flip, found from the meshes (none shipped).
    assert "  near-symmetries within 2 mm: 2 objects (turns: 1:3 2:1; free axes: 2)" in lines


def test_the_report_leads_with_the_rule_the_bundle_is_served_with():
    from model.training.fit import SERVED_RULE
    from model.inference.pipeline import PRESETS

    assert SERVED_RULE == PRESETS["default"].selection
